"""onnx_export.export and onnx_export.runtime against torch eager, on random-weight models."""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
torch = pytest.importorskip("torch")

from onnx_export.export import ExportError, export_checkpoint, load_model, main, training_data_fingerprint  # noqa: E402
from onnx_export.runtime import (FORMAT_VERSION, INPUT_NAME, META, MIN_POINTS, MIRRORS,  # noqa: E402
                                 RADIUS_REACH_OUTPUT, SCAN_INPUT_NAME, BranchCompleter, InvalidPointsError,
                                 ModelCompatibilityError)
from real2sim.normalization import NORMALIZATION_METHOD, normalization_from_partial  # noqa: E402
from real2sim.sampling import resample_indices  # noqa: E402
from onnx_helpers import branch_cloud, export_random_model  # noqa: E402

PARITY = 1e-4


def normalised_inputs(points: int, batch: int, seed: int = 0) -> np.ndarray:
    """(batch, points, 3) float32 partials normalised as the runtime does."""
    out = []
    for b in range(batch):
        cloud = branch_cloud(900, seed=seed + b)
        cloud = cloud[resample_indices(len(cloud), points, np.random.default_rng(b))]
        out.append(normalization_from_partial(cloud).apply(cloud))
    return np.stack(out).astype(np.float32)


def matched_difference(onnx_out: dict, eager: dict, per_query: int) -> float:
    """Max abs difference of every output, with the coarse queries matched first.

    With random weights the ranking scores of several candidates can differ by one float32 ulp, so
    top-k may order them differently in onnxruntime and torch: the same set of queries in another
    order (the skeleton, a weighted sum over the set, is unaffected). Each onnxruntime coarse point is
    matched to its nearest torch one; the match must be a permutation, and dense follows it.
    """
    worst = 0.0
    for b in range(len(eager["coarse"])):
        a, e = onnx_out["coarse"][b], eager["coarse"][b]
        order = np.argmin(((a[:, None] - e[None]) ** 2).sum(-1), axis=1)
        assert len(set(order.tolist())) == len(order), "onnxruntime and torch kept different coarse points"
        worst = max(worst, float(np.abs(a - e[order]).max()))
        generated = len(a) * per_query  # any dense points after these are the kept input, in order
        dense_a = onnx_out["dense"][b][:generated].reshape(len(a), per_query, 3)
        dense_e = eager["dense"][b][:generated].reshape(len(e), per_query, 3)[order]
        worst = max(worst, float(np.abs(dense_a - dense_e).max()),
                    float(np.abs(onnx_out["dense"][b][generated:] - eager["dense"][b][generated:]).max(initial=0)))
        for name in ("skeleton", "skeleton_radii"):
            if name in eager:
                worst = max(worst, float(np.abs(onnx_out[name][b] - eager[name][b]).max()))
    return worst


def parity(checkpoint: Path, model_path: Path, batch: int) -> tuple[float, float]:
    """(plain max abs difference, matched max abs difference) of onnxruntime vs torch eager."""
    config, model, _ = load_model(checkpoint)
    x = normalised_inputs(config.model.input_points, batch)
    with torch.no_grad():
        eager = {k: v.numpy() for k, v in model(torch.from_numpy(x)).items()}
    completer = BranchCompleter(model_path, threads=2)
    got = completer.run_normalised(x)
    plain = max(float(np.abs(got[k] - eager[k]).max()) for k in got)
    return plain, matched_difference(got, eager, config.model.dense_per_query)


# ----------------------------------------------------------------------------- export


def test_checker_and_standard_ops(tiny_export):
    _, path = tiny_export
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto, full_check=True)
    assert {n.domain for n in proto.graph.node} <= {"", "ai.onnx"}
    assert [o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")][0] >= 17
    assert [i.name for i in proto.graph.input] == ["partial"]
    assert [o.name for o in proto.graph.output] == ["coarse", "dense", "skeleton", "skeleton_radii"]
    assert not any(n.op_type == "Loop" for n in proto.graph.node)  # FPS is unrolled


@pytest.mark.parametrize("batch", [1, 3])
def test_parity_tiny_and_dynamic_batch(tiny_export, batch):
    plain, matched = parity(*tiny_export, batch)
    assert matched < PARITY, (plain, matched)


def test_parity_small(tmp_path):
    start = time.perf_counter()
    checkpoint, path = export_random_model(tmp_path, "small")
    assert time.perf_counter() - start < 120
    plain, matched = parity(checkpoint, path, 2)
    assert matched < PARITY, (plain, matched)


def _tiny_with(tmp_path: Path, option: str, **more) -> Path:
    """A tiny config file with one boolean model option switched on (and any more model options set)."""
    from training.config import load_config

    config = tmp_path / f"tiny_{option}.toml"
    lines = "".join(f"{name} = {str(value).lower()}\n" for name, value in {option: True, **more}.items())
    config.write_text(f'extends = "tiny"\n[model]\n{lines}')
    model = load_config(config).model
    assert getattr(model, option) and all(getattr(model, name) == value for name, value in more.items())
    return config


@pytest.mark.parametrize("option", ["coarse_from_proxies", "dense_folding", "dense_outside_skeleton"])
def test_parity_with_a_model_option(tmp_path, option):
    checkpoint, path = export_random_model(tmp_path, str(_tiny_with(tmp_path, option)))
    plain, matched = parity(checkpoint, path, 2)
    assert matched < PARITY, (plain, matched)


def _exported_with_a_learned_head(tmp_path: Path, config: Path, head: str) -> tuple[Path, Path]:
    """(checkpoint, ONNX path) of a random model whose zero-initialised head `head` was given weights."""
    checkpoint, path = export_random_model(tmp_path, str(config))
    state = torch.load(checkpoint, weights_only=True)
    weights = sorted(k for k in state["model"] if k.startswith(f"skeleton_head.{head}.") and k.endswith(".weight"))
    last = state["model"][max(weights, key=lambda k: int(k.split(".")[2]))]
    assert not last.any()  # a fresh head changes nothing; give it a correction to export
    last.normal_(0.0, 0.5, generator=torch.Generator().manual_seed(0))
    torch.save(state, checkpoint)
    export_checkpoint(checkpoint, path)
    return checkpoint, path


def _with_and_without_head(checkpoint: Path, head: str, output: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The checkpoint's `output` on two normalised inputs, with its skeleton head's `head` and without it."""
    _, model, _ = load_model(checkpoint)
    inputs = torch.from_numpy(normalised_inputs(model.config.input_points, 2))
    with torch.no_grad():
        with_head = model(inputs)[output]
        setattr(model.skeleton_head, head, None)
        return with_head, model(inputs)[output]


@pytest.mark.parametrize("scan_input", [{}, {"skeleton_radius_scan_neighbours": 8},
                                        {"skeleton_radius_scan_spread": 16}])
def test_parity_with_a_skeleton_radius_head_that_has_learned(tmp_path, scan_input):
    config = _tiny_with(tmp_path, "skeleton_radius_head", **scan_input)
    checkpoint, path = _exported_with_a_learned_head(tmp_path, config, "radius_scale")
    radii, published = _with_and_without_head(checkpoint, "radius_scale", "skeleton_radii")
    assert not torch.allclose(radii, published, rtol=0.05)  # the correction is in the exported radii
    plain, matched = parity(checkpoint, path, 2)
    assert matched < PARITY, (plain, matched)


def test_parity_with_centres_moved_onto_scan_circles(tmp_path):
    config = _tiny_with(tmp_path, "skeleton_radius_head", skeleton_scan_circle=True,
                        skeleton_scan_circle_half_length=0.1, skeleton_scan_circle_reach=0.3)
    checkpoint, path = _exported_with_a_learned_head(tmp_path, config, "radius_scale")
    _peak_skeleton_weights(checkpoint)
    export_checkpoint(checkpoint, path)
    centres, published = _with_and_without_circle(checkpoint)
    assert (centres - published).abs().amax() > 0.01  # the circles moved the exported centres
    plain, matched = parity(checkpoint, path, 2)
    assert matched < PARITY, (plain, matched)
    # Which radii are the circles': the graph says so exactly as torch does, and the completion carries it.
    _, model, _ = load_model(checkpoint)
    x = normalised_inputs(model.config.input_points, 2)
    with torch.no_grad():
        eager_reach = model(torch.from_numpy(x))[RADIUS_REACH_OUTPUT].numpy()
    completer = BranchCompleter(path)
    assert completer.has_radius_reach
    np.testing.assert_array_equal(completer.run_normalised(x)[RADIUS_REACH_OUTPUT], eager_reach)
    assert (eager_reach == 1).any() and set(np.unique(eager_reach)) <= {0, 1}  # one reach: fitted or the head's
    reach = completer.complete(branch_cloud()).skeleton_radius_reach
    assert reach.dtype == np.int64 and reach.shape == (completer.skeleton_points,)


def test_parity_with_scan_circles_across_the_scans_own_axes(tmp_path):
    window = dict(skeleton_scan_circle=True, skeleton_scan_circle_half_length=0.1, skeleton_scan_circle_reach=0.3)
    config = _tiny_with(tmp_path, "skeleton_radius_head", **window, skeleton_scan_circle_axis_radius=0.4)
    checkpoint, path = _exported_with_a_learned_head(tmp_path, config, "radius_scale")
    _peak_skeleton_weights(checkpoint)
    export_checkpoint(checkpoint, path)
    plain, matched = parity(checkpoint, path, 2)
    assert matched < PARITY, (plain, matched)
    _, model, _ = load_model(checkpoint)
    inputs = torch.from_numpy(normalised_inputs(model.config.input_points, 2))
    with torch.no_grad():
        along_scan = model(inputs)["skeleton"]
        model.skeleton_head.scan_circle_axis_radius = 0.0
        along_skeleton = model(inputs)["skeleton"]
    assert (along_scan - along_skeleton).abs().amax() > 1e-3  # the exported centres are the scan axes' circles'


def _older_format(path: Path, folder: Path, format_version: str, reach: bool) -> Path:
    """A copy of an exported scan-circle model as format format_version says, whose circles are fitted to its
    partial (the scan input rewired to it, as before format 3), with its reach output or without it."""
    proto = onnx.load(str(path))
    for node in proto.graph.node:
        for position, name in enumerate(node.input):
            if name == SCAN_INPUT_NAME:
                node.input[position] = INPUT_NAME
    kept_inputs = [i for i in proto.graph.input if i.name != SCAN_INPUT_NAME]
    del proto.graph.input[:]
    proto.graph.input.extend(kept_inputs)
    kept = [o for o in proto.graph.output if reach or o.name != RADIUS_REACH_OUTPUT]
    del proto.graph.output[:]
    proto.graph.output.extend(kept)
    values = {p.key: p.value for p in proto.metadata_props}
    values[META["outputs"]] = json.dumps([o.name for o in kept])
    values[META["format_version"]] = format_version
    del proto.metadata_props[:]
    onnx.helper.set_model_props(proto, values)
    out = folder / f"format-{format_version}-{'with' if reach else 'without'}-reach.onnx"
    onnx.save(proto, str(out))
    return out


def test_older_formats_with_scan_circles_read_as_they_were_made(tmp_path):
    config = _tiny_with(tmp_path, "skeleton_radius_head", skeleton_scan_circle=True,
                        skeleton_scan_circle_half_length=0.1, skeleton_scan_circle_reach=0.3)
    _, path = _exported_with_a_learned_head(tmp_path, config, "radius_scale")
    current = BranchCompleter(path)
    assert current.takes_scan
    first = BranchCompleter(_older_format(path, tmp_path, "1", reach=False))
    assert first.skeleton_radii_from_scan and not first.has_radius_reach and not first.takes_scan
    completion = first.complete(branch_cloud())
    assert completion.skeleton_radius_reach is None and completion.skeleton_radii.shape == (first.skeleton_points,)
    # Format 2: the reach, and circles fitted to the partial, as a format 3 model fits them without a scan.
    second = BranchCompleter(_older_format(path, tmp_path, "2", reach=True))
    assert second.has_radius_reach and not second.takes_scan
    x = normalised_inputs(second.input_points, 2)
    got, expected = second.run_normalised(x), current.run_normalised(x)
    for name in (RADIUS_REACH_OUTPUT, "skeleton_radii", "skeleton"):
        np.testing.assert_array_equal(got[name], expected[name])
    with pytest.raises(ValueError, match="takes no scan input"):
        second.run_normalised(x, x)
    with pytest.raises(ModelCompatibilityError, match=f"lack '{RADIUS_REACH_OUTPUT}'"):
        BranchCompleter(_older_format(path, tmp_path, "2", reach=False))
    with pytest.raises(ModelCompatibilityError, match="graph inputs \\['partial'\\], expected"):
        BranchCompleter(_older_format(path, tmp_path, "3", reach=True))


def test_scan_circles_are_fitted_to_the_whole_scan_alone_or_in_a_batch(tmp_path, monkeypatch):
    config = _tiny_with(tmp_path, "skeleton_radius_head", skeleton_scan_circle=True,
                        skeleton_scan_circle_half_length=0.02, skeleton_scan_circle_reach=0.3)
    checkpoint, path = _exported_with_a_learned_head(tmp_path, config, "radius_scale")
    _peak_skeleton_weights(checkpoint)
    export_checkpoint(checkpoint, path)
    completer = BranchCompleter(path, threads=2)
    cloud = branch_cloud(3000)  # many more points than the model's 256 input points
    x, norm = completer.prepare(cloud)
    scan = completer.prepare_scan(cloud, norm)
    np.testing.assert_allclose(norm.invert(scan.astype(np.float64)), cloud, atol=1e-6)  # every point, in order
    _, model, _ = load_model(checkpoint)
    with torch.no_grad():
        on_scan = model(torch.from_numpy(x[None]), scan=torch.from_numpy(scan[None]))
        on_partial = model(torch.from_numpy(x[None]))
    # More of the thin slabs hold enough points to fit on the whole scan than on its resample.
    assert (on_scan[RADIUS_REACH_OUTPUT] > 0).sum() > (on_partial[RADIUS_REACH_OUTPUT] > 0).sum()
    completion = completer.complete(cloud)
    np.testing.assert_array_equal(completion.skeleton_radius_reach, on_scan[RADIUS_REACH_OUTPUT][0].numpy())
    expected_radii = norm.invert_radii(on_scan["skeleton_radii"][0].numpy().astype(np.float64))
    assert np.abs(completion.skeleton_radii - expected_radii).max() < PARITY * norm.scale_m
    # Beside a shorter scan, padded to this one's length, each cloud reads as it does alone.
    clouds = [branch_cloud(3000), branch_cloud(500, seed=1, offset=(1.0, 0.0, 0.0))]
    for single, batched in zip([completer.complete(c) for c in clouds], completer.complete_many(clouds)):
        np.testing.assert_array_equal(batched.skeleton_radius_reach, single.skeleton_radius_reach)
        assert np.abs(batched.skeleton_radii - single.skeleton_radii).max() < 1e-6
    # A scan of more than MAX_SCAN_POINTS is a reproducible random subset of its points.
    monkeypatch.setattr("onnx_export.runtime.MAX_SCAN_POINTS", 1000)
    subset = completer.prepare_scan(cloud, norm)
    assert subset.shape == (1000, 3) and np.array_equal(subset, completer.prepare_scan(cloud, norm))
    assert np.isin(subset.view("f4,f4,f4"), scan.view("f4,f4,f4")).all()


def _peak_skeleton_weights(checkpoint: Path) -> None:
    """Scale the last layer of the checkpoint's skeleton weight net by 50, in place.

    Random weights put all centres within 1e-4 of each other, where each centre's local axis
    (toward its nearest other centre) is rounding noise in either runtime.
    """
    state = torch.load(checkpoint, weights_only=True)
    last = max((k for k in state["model"] if k.startswith("skeleton_head.net.") and k.endswith(".weight")),
               key=lambda k: int(k.split(".")[2]))
    state["model"][last].mul_(50.0)
    torch.save(state, checkpoint)


def test_model_setting_reads_a_checkpoint_with_scan_circles(tmp_path):
    checkpoint, plain_path = _exported_with_a_learned_head(tmp_path, _tiny_with(tmp_path, "skeleton_radius_head"),
                                                           "radius_scale")
    _peak_skeleton_weights(checkpoint)
    export_checkpoint(checkpoint, plain_path)
    circles_path = tmp_path / "circles.onnx"
    settings = ["skeleton_scan_circle=true", "skeleton_scan_circle_half_length=0.1",
                "skeleton_scan_circle_reach = 0.3", "skeleton_scan_circle_wider_reaches=[0.5]"]
    expected = {"skeleton_scan_circle": True, "skeleton_scan_circle_half_length": 0.1,
                "skeleton_scan_circle_reach": 0.3, "skeleton_scan_circle_wider_reaches": [0.5]}
    assert main(["--checkpoint", str(checkpoint), "--out", str(circles_path),
                 *(f"--model-setting={text}" for text in settings)]) == 0
    props = {p.key: p.value for p in onnx.load(str(circles_path)).metadata_props}
    exported = json.loads(props[META["training_config"]])["model"]
    assert exported["skeleton_scan_circle"] is True and exported["skeleton_scan_circle_reach"] == 0.3
    assert json.loads(props[META["checkpoint"]])["model_settings"] == expected
    assert not torch.load(checkpoint, weights_only=True)["config"]["model"].get("skeleton_scan_circle", False)
    _, model, _ = load_model(checkpoint, expected)
    x = normalised_inputs(model.config.input_points, 2)
    plain_completer, circles_completer = BranchCompleter(plain_path, threads=2), BranchCompleter(circles_path, threads=2)
    # Only the circles' radii read a diameter (CompletionReading.diameter_from_skeleton).
    assert circles_completer.skeleton_radii_from_scan and not plain_completer.skeleton_radii_from_scan
    plain = plain_completer.run_normalised(x)["skeleton"]
    circles = circles_completer.run_normalised(x)["skeleton"]
    with torch.no_grad():
        eager = model(torch.from_numpy(x))["skeleton"].numpy()
    assert np.abs(circles - plain).max() > 0.01  # the circles moved the centres of the same weights
    assert np.abs(circles - eager).max() < PARITY


@pytest.mark.parametrize("setting, problem", [
    ("skeleton_scan_circle", "expected KEY=VALUE"),
    ("skeleton_scan_circle=yes", "not a TOML value"),
    ("no_such_setting=1", "unknown key"),
    ("skeleton_centre_offset=true", "missing"),  # adds weights the checkpoint lacks
    ("skeleton_scan_circle_axis_radius=-0.1", "must be >= 0"),
])
def test_model_setting_is_refused_with_its_problem(tiny_export, tmp_path, capsys, setting, problem):
    checkpoint, _ = tiny_export
    assert main(["--checkpoint", str(checkpoint), "--out", str(tmp_path / "x.onnx"),
                 "--model-setting", setting]) == 1
    assert problem in capsys.readouterr().err
    assert not (tmp_path / "x.onnx").exists()


def _with_and_without_circle(checkpoint: Path) -> tuple[torch.Tensor, torch.Tensor]:
    """The checkpoint's skeleton on two normalised inputs, with its centres moved onto scan circles and not."""
    _, model, _ = load_model(checkpoint)
    inputs = torch.from_numpy(normalised_inputs(model.config.input_points, 2))
    with torch.no_grad():
        moved = model(inputs)["skeleton"]
        model.skeleton_head.scan_circle = False
        model.skeleton_head.radius_scale = None
        return moved, model(inputs)["skeleton"]


def test_parity_with_a_skeleton_centre_offset_that_has_learned(tmp_path):
    config = _tiny_with(tmp_path, "skeleton_centre_offset")
    checkpoint, path = _exported_with_a_learned_head(tmp_path, config, "centre_offset")
    centres, published = _with_and_without_head(checkpoint, "centre_offset", "skeleton")
    assert (centres - published).abs().amax() > 0.01  # the offset is in the exported centres
    plain, matched = parity(checkpoint, path, 2)
    assert matched < PARITY, (plain, matched)


def test_adapointr_variant_has_no_skeleton_outputs(tmp_path):
    _, path = export_random_model(tmp_path, "tiny", "adapointr")
    completer = BranchCompleter(path)
    assert not completer.has_skeleton and completer.skeleton_points == 0
    result = completer.complete(branch_cloud())
    assert result.skeleton is None and result.skeleton_radii is None and result.dense.shape == (512, 3)


def test_metadata_round_trip(tiny_export):
    checkpoint, path = tiny_export
    config, _, state = load_model(checkpoint)
    props = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    completer = BranchCompleter(path)
    assert completer.metadata == props
    assert props[META["normalization"]] == NORMALIZATION_METHOD
    assert props[META["format_version"]] == str(FORMAT_VERSION) == "3"
    assert json.loads(props[META["training_config"]]) == json.loads(json.dumps(config.to_dict()))
    assert completer.training_config == state["config"] | {"source": state["config"]["source"]}
    assert props[META["variant"]] == "joint-gsv" == completer.variant
    assert (completer.input_points, completer.coarse_points, completer.dense_points, completer.skeleton_points) == (
        256, 32, 512, 16)
    assert props[META["training_data_sha256"]] == "unknown"
    info = json.loads(props[META["checkpoint"]])
    assert info["sha256"] == hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    import real2sim

    assert props[META["model_version"]] == real2sim.__version__


def test_cli_with_data_fingerprint(tiny_export, tmp_path, capsys):
    checkpoint, _ = tiny_export
    data = tmp_path / "data"
    data.mkdir()
    (data / "manifest.json").write_text('{"views": 2}')
    out = tmp_path / "cli.onnx"
    assert main(["--checkpoint", str(checkpoint), "--out", str(out), "--opset", "18", "--data", str(data)]) == 0
    props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert props[META["training_data_sha256"]] == hashlib.sha256(b'{"views": 2}').hexdigest()
    assert training_data_fingerprint(None) == "unknown"
    assert [o.version for o in onnx.load(str(out)).opset_import if o.domain in ("", "ai.onnx")][0] == 18
    assert not list(tmp_path.glob("*.tmp-*"))  # written atomically
    with pytest.raises(ExportError, match="manifest"):
        training_data_fingerprint(tmp_path / "nowhere")
    assert main(["--checkpoint", str(tmp_path / "missing.pt"), "--out", str(out)]) == 1
    assert "no such checkpoint" in capsys.readouterr().err
    with pytest.raises(ExportError, match="opset"):
        export_checkpoint(checkpoint, out, opset=13)


def test_mismatched_checkpoint_is_refused(tiny_export, tmp_path):
    checkpoint, _ = tiny_export
    state = torch.load(checkpoint, weights_only=True)
    state["model"].pop(next(iter(state["model"])))
    broken = tmp_path / "broken.pt"
    torch.save(state, broken)
    with pytest.raises(ValueError, match="missing"):
        export_checkpoint(broken, tmp_path / "x.onnx")


# ----------------------------------------------------------------------------- runtime


def edited_copy(path: Path, folder: Path, changes: dict[str, str | None]) -> Path:
    """A copy of an exported model with metadata values replaced (None: removed), via the onnx helpers."""
    proto = onnx.load(str(path))
    values = {p.key: p.value for p in proto.metadata_props}
    for key, value in changes.items():
        if value is None:
            values.pop(META[key])
        else:
            values[META[key]] = value
    del proto.metadata_props[:]
    onnx.helper.set_model_props(proto, values)
    out = folder / f"edited-{len(list(folder.glob('edited-*')))}.onnx"
    onnx.save(proto, str(out))
    return out


@pytest.mark.parametrize("changes, reason", [
    ({"format_version": str(FORMAT_VERSION + 1)}, f"format version {FORMAT_VERSION + 1} is not supported"),
    ({"input_points": "2048"}, "2048 input points but the graph's input shape"),
    ({"normalization": "centroid_unit_sphere"}, "normalisation 'centroid_unit_sphere'"),
    ({"dense_points": "16384"}, "output dense has shape"),
    ({"training_config": None}, "metadata missing real2sim.training_config"),
])
def test_incompatible_models_are_refused(tiny_export, tmp_path, changes, reason):
    with pytest.raises(ModelCompatibilityError, match=reason.replace("(", r"\(")):
        BranchCompleter(edited_copy(tiny_export[1], tmp_path, changes))


def test_wrong_graph_input_size_is_refused(tiny_export, tmp_path):
    """A graph whose input is not the metadata's point count (metadata left alone)."""
    proto = onnx.load(str(tiny_export[1]))
    proto.graph.input[0].type.tensor_type.shape.dim[1].dim_value = 1024
    out = tmp_path / "resized.onnx"
    onnx.save(proto, str(out))
    with pytest.raises(ModelCompatibilityError, match="256 input points but the graph's input shape"):
        BranchCompleter(out)


def test_not_an_onnx_file_is_refused(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(ModelCompatibilityError, match="cannot load"):
        BranchCompleter(bad)
    with pytest.raises(FileNotFoundError):
        BranchCompleter(tmp_path / "absent.onnx")


def test_bad_clouds_are_refused(tiny_export):
    completer = BranchCompleter(tiny_export[1])
    cloud = branch_cloud(100)
    cloud[5, 1] = np.nan
    with pytest.raises(InvalidPointsError, match="NaN or inf"):
        completer.complete(cloud)
    cloud[5, 1] = np.inf
    with pytest.raises(InvalidPointsError, match="NaN or inf"):
        completer.complete(cloud)
    with pytest.raises(InvalidPointsError, match=f"at least {MIN_POINTS}"):
        completer.complete(branch_cloud(MIN_POINTS - 1))
    completer.complete(branch_cloud(MIN_POINTS))
    with pytest.raises(InvalidPointsError, match=r"shape \(N, 3\)"):
        completer.complete(np.zeros((100, 2)))
    with pytest.raises(InvalidPointsError, match="cloud 1:"):
        completer.complete_many([branch_cloud(100), branch_cloud(3)])


def test_outputs_are_metres_in_the_input_frame(tiny_export):
    completer = BranchCompleter(tiny_export[1], threads=1)
    cloud = branch_cloud(700)
    base = completer.complete(cloud)
    moved = completer.complete(cloud + [100.0, -100.0, 100.0])
    for name in ("dense", "coarse", "skeleton"):
        assert np.abs(getattr(moved, name) - getattr(base, name) - [100.0, -100.0, 100.0]).max() < 1e-5
    assert np.abs(moved.skeleton_radii - base.skeleton_radii).max() < 1e-7
    doubled = completer.complete(cloud * 2.0)  # metres scale with the input, radii too
    assert np.abs(doubled.dense - 2 * base.dense).max() < 1e-5
    assert np.abs(doubled.skeleton_radii - 2 * base.skeleton_radii).max() < 1e-6
    # the same as normalising by hand and inverting the raw graph's output
    x, norm = completer.prepare(cloud)
    raw = completer.run_normalised(x[None])
    assert np.allclose(norm.invert(raw["dense"][0].astype(np.float64)), base.dense, atol=1e-9)
    assert np.allclose(norm.invert_radii(raw["skeleton_radii"][0].astype(np.float64)), base.skeleton_radii)
    assert base.dense.dtype == np.float64 and base.dense.shape == (512, 3) and base.skeleton.shape == (16, 3)
    assert base.normalization.to_dict()["center_m"] == norm.to_dict()["center_m"]


def test_resampling_is_training_rule_and_reproducible(tiny_export):
    completer = BranchCompleter(tiny_export[1])
    cloud = branch_cloud(1000)  # more than the 256 input points: a subset
    x, norm = completer.prepare(cloud)
    expected = cloud[resample_indices(1000, 256, np.random.default_rng(0))]
    assert np.array_equal(x, normalization_from_partial(expected).apply(expected).astype(np.float32))
    small = branch_cloud(40)  # fewer: every point once plus repeats
    xs, ns = completer.prepare(small)
    back = ns.invert(xs.astype(np.float64))
    assert len(np.unique(np.round(back, 6), axis=0)) == 40
    a, b = completer.complete(cloud), completer.complete(cloud)
    assert np.array_equal(a.dense, b.dense)
    assert not np.array_equal(completer.prepare(cloud, seed=1)[0], x)


def test_complete_many_batches_like_single_calls(tiny_export):
    completer = BranchCompleter(tiny_export[1], threads=2)
    clouds = [branch_cloud(300 + 200 * i, seed=i, offset=(i, 2.0 * i, 0.5)) for i in range(5)]
    many = completer.complete_many(clouds, batch_size=2)
    assert len(many) == 5
    for cloud, result in zip(clouds, many):
        single = completer.complete(cloud)
        assert np.abs(result.dense - single.dense).max() < 1e-5
        assert np.abs(result.skeleton_radii - single.skeleton_radii).max() < 1e-6
    assert completer.complete_many([]) == []


def test_a_mirrored_completion_is_the_mirrored_cloud_completed_and_mirrored_back(tiny_export):
    completer = BranchCompleter(tiny_export[1], threads=1)
    cloud = branch_cloud(700, offset=(3.0, -2.0, 1.0))  # away from the origin: the mirror is the cloud's own
    identity, *others = completer.complete_mirrored(cloud)
    assert np.array_equal(identity.dense, completer.complete(cloud).dense)
    for (sx, sy), result in zip(MIRRORS[1:], others):
        signs = np.array([sx, sy, 1.0])
        by_hand = completer.complete(cloud * signs)
        assert np.abs(result.dense - by_hand.dense * signs).max() < 1e-5
        assert np.abs(result.skeleton - by_hand.skeleton * signs).max() < 1e-5
        assert np.abs(result.skeleton_radii - by_hand.skeleton_radii).max() < 1e-7
        # in the input's frame, around the same cloud, yet not the identity's completion: the
        # network is not mirror-symmetric, which is what makes the four worth a median
        assert np.abs(result.dense.mean(axis=0) - identity.dense.mean(axis=0)).max() < 0.1
        assert np.abs(result.dense - identity.dense).max() > 1e-3
    many = completer.complete_many([cloud, cloud + 1.0], mirror=MIRRORS[3])
    assert np.abs(many[0].dense - others[2].dense).max() < 1e-5
    with pytest.raises(ValueError, match="mirror must be one of"):
        completer.complete(cloud, mirror=(1, 0))


def test_a_copied_model_loads(tiny_export, tmp_path):
    copy = tmp_path / "copy.onnx"
    shutil.copy(tiny_export[1], copy)
    assert BranchCompleter(copy).input_points == 256
