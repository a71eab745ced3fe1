"""Read an exported model's weights back into a training checkpoint, to fine-tune it or export it again.

    python -m onnx_export.checkpoint_from_onnx --out bundled.pt [--model MODEL.onnx]

The bundled model ships as ONNX alone (onnx_export/models/branch_completion.onnx, the default); this gives
the checkpoint that ``training.train --init`` fine-tunes on a user's own data and ``onnx_export.export``
exports again with other ``--model-setting`` values.

The graph holds every weight as an initializer, but the TorchScript exporter renames most of them (a
Linear's weight becomes a transposed ``onnx::MatMul_N``) and reshapes some (a GroupNorm's scale becomes
(C, 1, 1)). So the model the file's metadata describes (its ``training_config``) is traced again with a
distinct probe value in every tensor; each probe initializer is found among the tensors by its values (as
they are, reshaped or transposed), and the file's initializer of the same name gives that tensor's weights.
The result is then traced once more, and its operators and initializers must equal the file's bit for
bit: a file this cannot read back (exported by another torch, whose exporter names initializers otherwise,
or edited) is refused, with the initializers it could not place where that is why.

The checkpoint holds the exported config (with the model settings it was exported with), the original's
stage and epoch, the weights, and where they came from; no optimiser state and no discriminator, so it
serves ``--init`` (a new run) and export, not ``--resume``.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import sys
from pathlib import Path

import numpy as np
import torch

from onnx_export.runtime import META, default_model_path
from real2sim.atomic import atomic_write_bytes

PROBE_SEED = 20260101


class RecoveryError(ValueError):
    """An ONNX file whose weights cannot be read back; the message names the file and the reason."""


def _probe_values(weights: dict[str, torch.Tensor], seed: int = PROBE_SEED) -> dict[str, torch.Tensor]:
    """The same tensors, each floating one filled with distinct uniform values in [0.5, 1.5) (positive, as a
    batch norm's running variance must be); integer buffers as they are."""
    generator = torch.Generator().manual_seed(seed)
    return {name: (torch.rand(t.shape, generator=generator, dtype=torch.float64).to(t.dtype) + 0.5
                   if t.is_floating_point() else t.clone()) for name, t in weights.items()}


def _initializers(proto) -> dict[str, np.ndarray]:
    from onnx import numpy_helper

    return {init.name: numpy_helper.to_array(init) for init in proto.graph.initializer}


def _placement(probe_graph: dict[str, np.ndarray], probe: dict[str, torch.Tensor]) -> dict[str, tuple[str, bool]]:
    """{initializer name: (tensor name, transposed)} of every probe initializer equal to one probe tensor's values
    (as they are or reshaped; a 2-D tensor also transposed). An initializer equal to none is left out."""
    by_size: dict[int, list[str]] = {}
    for name, tensor in probe.items():
        if tensor.is_floating_point():
            by_size.setdefault(tensor.numel(), []).append(name)
    placement = {}
    for init_name, values in probe_graph.items():
        for name in by_size.get(values.size, []):
            tensor = probe[name].numpy()
            if np.array_equal(tensor.reshape(-1), values.reshape(-1)):
                placement[init_name] = (name, False)
                break
            if tensor.ndim == 2 and values.shape == tensor.T.shape and np.array_equal(tensor.T, values):
                placement[init_name] = (name, True)
                break
    return placement


def _opset(proto) -> int:
    return next(entry.version for entry in proto.opset_import if entry.domain in ("", "ai.onnx"))


def _operators(proto) -> list[bytes]:
    """The graph's nodes, serialised: the operators and their attributes (constants included), in order."""
    return [node.SerializeToString() for node in proto.graph.node]


def _mismatch(expected: dict[str, np.ndarray], got: dict[str, np.ndarray]) -> list[str]:
    """Names of the initializers that differ between two graphs (missing from either, or other values)."""
    names = sorted(set(expected) | set(got))
    return [n for n in names if n not in expected or n not in got or expected[n].shape != got[n].shape
            or not np.array_equal(expected[n], got[n])]


def _listed(names: list[str], limit: int = 8) -> str:
    return ", ".join(names[:limit]) + (f" and {len(names) - limit} more" if len(names) > limit else "")


def checkpoint_from_onnx(model_path: str | Path) -> dict:
    """The training checkpoint (a dict training.train.read_checkpoint accepts) of an ONNX file onnx_export.export
    wrote: its config and weights, checked by tracing them again; RecoveryError naming the file otherwise."""
    import onnx

    from onnx_export.export import trace_graph
    from training.config import config_from_checkpoint
    from training.model import BranchCompletionModel
    from training.train import CHECKPOINT_FORMAT

    path = Path(model_path)
    try:
        proto = onnx.load(str(path))
    except FileNotFoundError:
        raise RecoveryError(f"{path}: no such file") from None
    except Exception as error:  # protobuf's decode errors come in several types; all mean "not an ONNX model"
        raise RecoveryError(f"{path}: not an ONNX model ({error})") from None
    metadata = {entry.key: entry.value for entry in proto.metadata_props}
    missing = [key for key in ("training_config", "checkpoint") if META[key] not in metadata]
    if missing:
        raise RecoveryError(f"{path}: no {', '.join(META[k] for k in missing)} metadata; only a model written by "
                            "onnx_export.export can be read back")
    try:
        saved_config = json.loads(metadata[META["training_config"]])
        origin = json.loads(metadata[META["checkpoint"]])
        config = config_from_checkpoint(saved_config, str(path))
    except ValueError as error:  # JSON's decode errors and ConfigError alike
        raise RecoveryError(f"{path}: its metadata does not describe a model this version builds ({error})") from None
    model = BranchCompletionModel(config.model).eval()
    fresh = model.state_dict()
    probe = _probe_values(fresh)
    model.load_state_dict(probe)
    opset = _opset(proto)
    probe_graph = _initializers(trace_graph(config, model, opset))
    graph = _initializers(proto)
    if set(probe_graph) != set(graph):
        strange = sorted(set(graph) ^ set(probe_graph))
        raise RecoveryError(f"{path}: its initializers are not named as this torch {torch.__version__} exports the "
                            f"model its metadata describes ({_listed(strange)}): another torch exported it, or two "
                            "of its weights are equal (an untrained model's norms), which the exporter stores once")
    placement = _placement(probe_graph, probe)
    unplaced = sorted(set(k for k, t in probe.items() if t.is_floating_point()) - {n for n, _ in placement.values()})
    if unplaced:
        raise RecoveryError(f"{path}: the graph holds no initializer of {_listed(unplaced)}, so their weights "
                            "cannot be read back")
    weights = dict(fresh)
    for init_name, (name, transposed) in placement.items():
        values = graph[init_name].T if transposed else graph[init_name]
        weights[name] = torch.from_numpy(np.array(values)).reshape(fresh[name].shape).to(fresh[name].dtype)
    model.load_state_dict(weights)
    traced = trace_graph(config, model, opset)
    differing = _mismatch(graph, _initializers(traced))
    if differing or _operators(traced) != _operators(proto):
        what = f"other initializers ({_listed(differing)})" if differing else "other operators"
        raise RecoveryError(f"{path}: traced again, the read-back weights give {what}; the file does not come "
                            "from the model its metadata describes")
    return {
        "format": CHECKPOINT_FORMAT, "config": saved_config, "stage": origin.get("stage"),
        "epoch": origin.get("epoch"), "model": weights,
        "from_onnx": {"file": path.name, "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
                      "checkpoint": origin},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m onnx_export.checkpoint_from_onnx",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--model", type=Path, default=None,
                        help="an ONNX file onnx_export.export wrote (default: the bundled model)")
    parser.add_argument("--out", type=Path, required=True, help="the checkpoint to write (e.g. bundled.pt)")
    args = parser.parse_args(argv)
    model = args.model or default_model_path()
    try:
        state = checkpoint_from_onnx(model)
    except RecoveryError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    buffer = io.BytesIO()
    torch.save(state, buffer)
    atomic_write_bytes(args.out, buffer.getvalue())
    print(f"{args.out}: the weights of {model} (stage {state['stage']}, epoch {state['epoch']}), checked by tracing "
          f"them again; fine-tune with training.train --init {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
