"""Export a training checkpoint to ONNX for onnx_export.runtime (Blender) and any onnxruntime.

    python -m onnx_export.export --checkpoint RUN/best.pt --out model.onnx [--opset 17] [--data DIR]
                                 [--model-setting KEY=VALUE ...]

--model-setting replaces a [model] value of the checkpoint's config (a TOML value), for the settings that
add no weights: ``--model-setting skeleton_scan_circle=true`` reads a checkpoint trained without the
scan circles with them. A setting that changes the weights is refused by the strict load.

The graph: input ``partial`` (batch, input_points, 3) float32 in normalised units (DESIGN 4.3;
real2sim.normalization) and, for a model whose radii are the scan's circles, ``scan`` (batch,
scan_points, 3), the cloud the circles are fitted to, normalised the same way, any number of points
(the runtime passes the scan at full resolution); outputs ``coarse`` (batch, Q, 3), ``dense`` (batch,
dense_points, 3) and, with the skeleton branch, ``skeleton`` (batch, K, 3) and ``skeleton_radii``
(batch, K), all normalised, and where the radii are the scan's circles ``skeleton_radius_reach``
(batch, K) int64 (which reach fitted each, 0: the radius head's); the batch and scan_points dimensions
are dynamic. Only standard ONNX operators (the default domain), opset >= 17. The checkpoint is loaded strictly
(training.train.load_weights) and in eval mode.

Farthest point sampling stays inside the graph: torch's TorchScript exporter unrolls its Python
loop into one small block of operators per sampled point (about 20k nodes for 1024 samples), which
measured as fast as torch eager on CPU (paper sizes, 2 threads: 26 ms vs 27 ms per cloud) with
indices identical to torch's; no Loop operator and no custom op, so every onnxruntime runs it.

metadata_props (keys in onnx_export.runtime.META): format version, real2sim version, normalisation
method, point counts, output names, variant, the whole training config (JSON), the training-data
fingerprint (sha256 of the dataset's manifest.json, from --data or the checkpoint; else "unknown")
and the checkpoint's name, sha256, stage and epoch. The file is written atomically.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import sys
import time
import tomllib
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

import real2sim
from onnx_export.runtime import FORMAT_VERSION, INPUT_NAME, META, OUTPUT_NAMES, RADIUS_REACH_OUTPUT, SCAN_INPUT_NAME
from real2sim.atomic import atomic_write_bytes
from real2sim.normalization import Normalization

MIN_OPSET = 17
DEFAULT_OPSET = 17
TRACE_BATCH = 2  # traced with 2 clouds so nothing specialises to a batch of 1
TRACE_SCAN_POINTS = 3000  # not the partial's count, so nothing ties the scan's length to it


class ExportError(ValueError):
    """A checkpoint or dataset that cannot be exported as asked; the message says why."""


class _Outputs(nn.Module):
    """The model's eval forward as a tuple of the exported outputs (skeleton_weights left out)."""

    def __init__(self, model: nn.Module, names: tuple[str, ...]):
        super().__init__()
        self.model, self.names = model, names

    def forward(self, partial: torch.Tensor, scan: torch.Tensor | None = None):
        out = self.model(partial, scan=scan)
        return tuple(out[name] for name in self.names)


@dataclass(frozen=True)
class ExportResult:
    path: Path
    seconds: float
    nodes: int
    opset: int
    outputs: tuple[str, ...]
    metadata: dict[str, str]


def training_data_fingerprint(data: Path | None) -> str:
    """sha256 (hex) of DATA/manifest.json; "unknown" when data is None. ExportError when the file is missing."""
    if data is None:
        return "unknown"
    from real2sim.dataset import MANIFEST_FILE

    manifest = Path(data) / MANIFEST_FILE
    if not manifest.is_file():
        raise ExportError(f"{manifest}: no dataset manifest to fingerprint the training data with")
    return hashlib.sha256(manifest.read_bytes()).hexdigest()


def _data_folder(state: dict, data: Path | None) -> Path | None:
    """--data, else a data folder the checkpoint records (state["data"] or config["data"]), else None."""
    if data is not None:
        return Path(data)
    for holder in (state, state.get("config", {})):
        value = holder.get("data") if isinstance(holder, dict) else None
        if isinstance(value, str) and (Path(value) / "manifest.json").is_file():
            return Path(value)
    return None


def parse_model_setting(text: str) -> tuple[str, object]:
    """(key, value) of a KEY=VALUE model setting, VALUE read as TOML; ExportError when it is not that."""
    key, equals, value = text.partition("=")
    if not equals or not key.strip():
        raise ExportError(f"model setting {text!r}: expected KEY=VALUE, e.g. skeleton_scan_circle=true")
    try:
        return key.strip(), tomllib.loads(f"value = {value.strip()}")["value"]
    except tomllib.TOMLDecodeError:
        raise ExportError(f"model setting {text!r}: {value.strip()!r} is not a TOML value "
                          "(true, 0.06, 2, \"text\")") from None


def load_model(checkpoint: Path, model_settings: dict | None = None):
    """(TrainingConfig, BranchCompletionModel in eval mode, checkpoint state) from a checkpoint, loaded strictly.

    model_settings replace [model] values of the checkpoint's config (the state keeps the saved config).
    """
    from training.config import config_from_checkpoint
    from training.model import BranchCompletionModel
    from training.train import read_checkpoint, load_weights

    state = read_checkpoint(Path(checkpoint))
    saved = state.get("config")
    if not isinstance(saved, dict):
        raise ExportError(f"{checkpoint}: the checkpoint holds no training config")
    if model_settings:
        saved = {**saved, "model": {**saved.get("model", {}), **model_settings}}
    config = config_from_checkpoint(saved, str(checkpoint))
    model = BranchCompletionModel(config.model)
    load_weights(model, state["model"], str(checkpoint))
    return config, model.eval(), state


def _metadata(config, state: dict, checkpoint: Path, outputs: tuple[str, ...], fingerprint: str,
              model_settings: dict) -> dict[str, str]:
    m = config.model
    checkpoint_info = {"file": Path(checkpoint).name, "sha256": hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest(),
                       "stage": state.get("stage"), "epoch": state.get("epoch")}
    if model_settings:  # training_config is the config exported; these say where it differs from the checkpoint's
        checkpoint_info["model_settings"] = model_settings
    if "from_onnx" in state:  # weights read back from an earlier export (onnx_export.checkpoint_from_onnx)
        checkpoint_info["from_onnx"] = state["from_onnx"]
    values = {
        "format_version": str(FORMAT_VERSION),
        "model_version": real2sim.__version__,
        "normalization": Normalization(np.zeros(3), 1.0).to_dict()["method"],
        "input_points": str(m.input_points),
        "coarse_points": str(m.queries),
        "dense_points": str(m.dense_points),
        "skeleton_points": str(m.skeleton_points if m.skeleton else 0),
        "outputs": json.dumps(list(outputs)),
        "variant": config.variant,
        "training_config": json.dumps(config.to_dict(), sort_keys=True),
        "training_data_sha256": fingerprint,
        "checkpoint": json.dumps(checkpoint_info, sort_keys=True),
    }
    return {META[k]: v for k, v in values.items()}


def _static_output_shapes(proto, model_config) -> None:
    """Declare the outputs' shapes (batch, count[, 3]): the tracer leaves some point dimensions symbolic."""
    m = model_config
    shapes = {"coarse": (m.queries, 3), "dense": (m.dense_points, 3), "skeleton": (m.skeleton_points, 3),
              "skeleton_radii": (m.skeleton_points,), RADIUS_REACH_OUTPUT: (m.skeleton_points,)}
    for output in proto.graph.output:
        dims = output.type.tensor_type.shape.dim
        tail = shapes[output.name]
        if len(dims) != 1 + len(tail):
            raise ExportError(f"output {output.name} has rank {len(dims)}, expected {1 + len(tail)}")
        dims[0].Clear()
        dims[0].dim_param = "batch"
        for dim, size in zip(dims[1:], tail):
            dim.Clear()
            dim.dim_value = size


def _unit_ball_points(count: int, generator: torch.Generator) -> torch.Tensor:
    """(TRACE_BATCH, count, 3) random points scaled so that each cloud's farthest lies on the unit sphere."""
    points = torch.rand(TRACE_BATCH, count, 3, generator=generator) * 2 - 1
    return points / points.norm(dim=-1, keepdim=True).amax(dim=1, keepdim=True)


def export_checkpoint(checkpoint: Path, out: Path, opset: int = DEFAULT_OPSET, data: Path | None = None,
                      model_settings: dict | None = None) -> ExportResult:
    """Export a checkpoint to an ONNX file (see the module docstring; model_settings: as load_model's)."""
    import onnx

    if opset < MIN_OPSET:
        raise ExportError(f"opset {opset} is below {MIN_OPSET}, the lowest the model's operators need")
    start = time.perf_counter()
    config, model, state = load_model(checkpoint, model_settings)
    fingerprint = training_data_fingerprint(_data_folder(state, data))
    proto = trace_graph(config, model, opset)
    _static_output_shapes(proto, config.model)
    outputs = tuple(o.name for o in proto.graph.output)
    metadata = _metadata(config, state, Path(checkpoint), outputs, fingerprint, dict(model_settings or {}))
    del proto.metadata_props[:]
    for key, value in metadata.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.producer_name, proto.producer_version = "real2sim onnx_export", real2sim.__version__
    proto.doc_string = f"real2sim branch completion ({config.size}, {config.variant})"
    onnx.checker.check_model(proto)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, proto.SerializeToString())
    return ExportResult(out, time.perf_counter() - start, len(proto.graph.node), opset, outputs, metadata)


def trace_graph(config, model: nn.Module, opset: int = DEFAULT_OPSET):
    """The onnx.ModelProto of a BranchCompletionModel in eval mode, traced with its config's inputs and outputs.

    No metadata and no declared output shapes (export_checkpoint adds both); the weights are initializers.
    ExportError when the graph needs an operator outside the standard domain.
    """
    import onnx

    outputs = OUTPUT_NAMES if config.model.skeleton else OUTPUT_NAMES[:2]
    inputs = (INPUT_NAME,)
    if config.model.skeleton and config.model.skeleton_scan_circle:
        outputs = (*outputs, RADIUS_REACH_OUTPUT)  # so a reading can tell the circles' radii from the head's
        inputs = (INPUT_NAME, SCAN_INPUT_NAME)
    wrapper = _Outputs(model, outputs).eval()
    # Any cloud will do for tracing (the eval forward has no data-dependent control flow):
    # points in the unit ball, as normalised partials are.
    generator = torch.Generator().manual_seed(0)
    examples = tuple(_unit_ball_points(count, generator)
                     for count in (config.model.input_points, TRACE_SCAN_POINTS)[:len(inputs)])
    dynamic_axes = {n: {0: "batch"} for n in (*inputs, *outputs)}
    if SCAN_INPUT_NAME in inputs:
        dynamic_axes[SCAN_INPUT_NAME] = {0: "batch", 1: "scan_points"}
    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # TracerWarnings come from the shape checks of training.ops (Python asserts on static shapes);
        # the DeprecationWarning is torch's note that the TorchScript exporter is the legacy one.
        warnings.simplefilter("ignore")
        torch.onnx.export(wrapper, examples, buffer, dynamo=False, opset_version=opset, input_names=list(inputs),
                          output_names=list(outputs), dynamic_axes=dynamic_axes, do_constant_folding=True)
    proto = onnx.load_model_from_string(buffer.getvalue())
    foreign = sorted({n.domain for n in proto.graph.node if n.domain not in ("", "ai.onnx")})
    if foreign:
        raise ExportError(f"the exported graph uses non-standard operator domains {foreign}")
    return proto


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m onnx_export.export", description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True, help="a training checkpoint (RUN/best.pt)")
    parser.add_argument("--out", type=Path, required=True, help="the .onnx file to write")
    parser.add_argument("--opset", type=int, default=DEFAULT_OPSET, help=f"ONNX opset, >= {MIN_OPSET} (default {DEFAULT_OPSET})")
    parser.add_argument("--data", type=Path, help="the training dataset folder, to fingerprint its manifest.json")
    parser.add_argument("--model-setting", action="append", default=[], metavar="KEY=VALUE",
                        help="replace a [model] value of the checkpoint's config that adds no weights "
                             "(repeatable), e.g. skeleton_scan_circle=true")
    args = parser.parse_args(argv)
    from training.config import ConfigError
    from training.train import CheckpointError

    try:
        settings = dict(parse_model_setting(text) for text in args.model_setting)
        result = export_checkpoint(args.checkpoint, args.out, args.opset, args.data, settings)
    except (ExportError, CheckpointError, ConfigError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"{result.path}: opset {result.opset}, {result.nodes} nodes, outputs {', '.join(result.outputs)}, "
          f"training data {result.metadata[META['training_data_sha256']]}, {result.seconds:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
