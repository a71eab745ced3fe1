"""onnx_export.checkpoint_from_onnx: an exported model's weights read back into a checkpoint, bit for bit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from onnx_export.checkpoint_from_onnx import RecoveryError, checkpoint_from_onnx, main  # noqa: E402
from onnx_export.export import export_checkpoint  # noqa: E402
from onnx_export.runtime import BranchCompleter, default_model_path  # noqa: E402
from onnx_helpers import branch_cloud, export_random_model  # noqa: E402
from training.train import read_checkpoint  # noqa: E402


def _trained_looking(checkpoint: Path) -> None:
    """Give every floating tensor of a fresh checkpoint other values, as training would: a fresh model's norms
    hold the same ones and zeros, which the exporter stores once (not read back: see the untrained test)."""
    state = read_checkpoint(checkpoint)
    generator = torch.Generator().manual_seed(3)
    state["model"] = {k: (v + 0.1 * torch.randn(v.shape, generator=generator, dtype=v.dtype)).abs()
                      if v.is_floating_point() else v for k, v in state["model"].items()}
    torch.save(state, checkpoint)


def _exported_trained_model(tmp_path: Path) -> tuple[Path, Path]:
    """(checkpoint, onnx) of a tiny model with scan circles and trained-looking weights."""
    config = tmp_path / "tiny_circle.toml"
    config.write_text('extends = "tiny"\n[model]\nskeleton_radius_head = true\nskeleton_scan_circle = true\n'
                      "skeleton_scan_circle_half_length = 0.1\nskeleton_scan_circle_reach = 0.3\n"
                      "skeleton_scan_circle_axis_radius = 0.2\n")
    checkpoint, model_path = export_random_model(tmp_path, str(config))
    _trained_looking(checkpoint)
    export_checkpoint(checkpoint, model_path)
    return checkpoint, model_path


def test_the_weights_read_back_are_the_checkpoints_exactly(tmp_path):
    checkpoint, model_path = _exported_trained_model(tmp_path)
    original = read_checkpoint(checkpoint)
    recovered = checkpoint_from_onnx(model_path)
    assert recovered["format"] == original["format"]
    assert (recovered["stage"], recovered["epoch"]) == (original["stage"], original["epoch"])
    assert recovered["config"] == original["config"]
    assert recovered["from_onnx"]["file"] == model_path.name
    assert set(recovered["model"]) == set(original["model"])
    for name, tensor in original["model"].items():
        assert recovered["model"][name].dtype == tensor.dtype, name
        assert torch.equal(recovered["model"][name], tensor), name


def test_the_cli_writes_a_checkpoint_that_exports_the_same_graph_and_completes_the_same(tmp_path, capsys):
    checkpoint, model_path = _exported_trained_model(tmp_path)
    out = tmp_path / "back.pt"
    assert main(["--model", str(model_path), "--out", str(out)]) == 0
    assert str(out) in capsys.readouterr().out
    read_checkpoint(out)  # loads with weights_only=True, as --init and export read it
    again = tmp_path / "again.onnx"
    export_checkpoint(out, again)
    assert onnx.load(str(again)).graph.SerializeToString() == onnx.load(str(model_path)).graph.SerializeToString()
    # The new export says where its weights came from: the file read back and that file's own checkpoint.
    import json

    from onnx_export.runtime import META

    recorded = json.loads({e.key: e.value for e in onnx.load(str(again)).metadata_props}[META["checkpoint"]])
    assert recorded["file"] == "back.pt" and recorded["from_onnx"]["file"] == model_path.name
    assert recorded["from_onnx"]["checkpoint"]["file"] == checkpoint.name
    cloud = branch_cloud()
    first, second = BranchCompleter(model_path).complete(cloud), BranchCompleter(again).complete(cloud)
    np.testing.assert_array_equal(first.dense, second.dense)
    np.testing.assert_array_equal(first.skeleton_radii, second.skeleton_radii)


def test_the_bundled_model_reads_back_to_its_own_graph(tmp_path):
    bundled = default_model_path()
    if not bundled.is_file():
        pytest.skip("no bundled model in this checkout")
    recovered = checkpoint_from_onnx(bundled)
    assert recovered["stage"] == 2 and recovered["config"]["model"]["skeleton_scan_circle"]
    path = tmp_path / "bundled.pt"
    torch.save(recovered, path)
    again = tmp_path / "bundled_again.onnx"
    export_checkpoint(path, again)
    assert onnx.load(str(again)).graph.SerializeToString() == onnx.load(str(bundled)).graph.SerializeToString()


def test_an_untrained_model_whose_equal_weights_the_exporter_stored_once_is_refused(tiny_export):
    _, model_path = tiny_export  # freshly initialised: its layer norms' weights are all ones
    with pytest.raises(RecoveryError, match="tiny-default.onnx: its initializers are not named .* stores once"):
        checkpoint_from_onnx(model_path)


def test_a_file_without_the_exports_metadata_is_refused(tiny_export, tmp_path):
    _, model_path = tiny_export
    proto = onnx.load(str(model_path))
    del proto.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(proto, str(bare))
    with pytest.raises(RecoveryError, match="bare.onnx: no real2sim.training_config, real2sim.checkpoint metadata"):
        checkpoint_from_onnx(bare)
    with pytest.raises(RecoveryError, match="missing.onnx: no such file"):
        checkpoint_from_onnx(tmp_path / "missing.onnx")
    from onnx_export.runtime import META

    proto = onnx.load(str(model_path))
    next(e for e in proto.metadata_props if e.key == META["training_config"]).value = '{"model": {"depth": -1'
    broken = tmp_path / "broken.onnx"
    onnx.save(proto, str(broken))
    with pytest.raises(RecoveryError, match="broken.onnx: its metadata does not describe a model this version builds"):
        checkpoint_from_onnx(broken)
    text = tmp_path / "text.onnx"
    text.write_text("not a model")
    with pytest.raises(RecoveryError, match="text.onnx: not an ONNX model"):
        checkpoint_from_onnx(text)


def test_a_renamed_initializer_or_other_metadata_is_refused(tmp_path, capsys):
    _, model_path = _exported_trained_model(tmp_path)
    proto = onnx.load(str(model_path))
    renamed = proto.graph.initializer[0].name
    for node in proto.graph.node:
        node.input[:] = ["renamed_weight" if name == renamed else name for name in node.input]
    proto.graph.initializer[0].name = "renamed_weight"
    path = tmp_path / "renamed.onnx"
    onnx.save(proto, str(path))
    with pytest.raises(RecoveryError, match="renamed.onnx: its initializers are not named .*renamed_weight"):
        checkpoint_from_onnx(path)

    # Metadata that describes another model than the graph's: the reach is a constant of the graph, not a weight.
    import json

    from onnx_export.runtime import META

    proto = onnx.load(str(model_path))
    entry = next(e for e in proto.metadata_props if e.key == META["training_config"])
    described = json.loads(entry.value)
    described["model"]["skeleton_scan_circle_reach"] = 0.25
    entry.value = json.dumps(described)
    path = tmp_path / "edited.onnx"
    onnx.save(proto, str(path))
    assert main(["--model", str(path), "--out", str(tmp_path / "edited.pt")]) == 2
    assert "edited.onnx: traced again, the read-back weights give other operators" in capsys.readouterr().err
    assert not (tmp_path / "edited.pt").exists()
