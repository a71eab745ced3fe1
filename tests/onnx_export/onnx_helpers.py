"""Helpers of the onnx_export tests: random-weight models exported as training.train saves them, test clouds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPOSITORY_ROOT = Path(__file__).resolve().parents[2]


def export_random_model(folder: Path, size: str = "tiny", variant: str | None = None, seed: int = 0) -> tuple[Path, Path]:
    """(checkpoint, onnx) of a freshly initialised model of a config (built-in name or TOML path), via build_run."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from onnx_export.export import export_checkpoint
    from training.config import load_config
    from training.train import build_run, save_checkpoint

    torch.manual_seed(seed)
    run = build_run(load_config(size, variant), 1, torch.device("cpu"))
    name = f"{Path(size).stem}-{variant or 'default'}"
    checkpoint = folder / f"{name}.pt"
    save_checkpoint(run, checkpoint)
    model = folder / f"{name}.onnx"
    export_checkpoint(checkpoint, model)
    return checkpoint, model



def branch_cloud(n: int = 600, seed: int = 0, offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A one-sided scan-like tube (N, 3) in metres: 40 cm long, 1 cm radius, tilted, at offset."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(0.0, 0.4, n)
    angle = rng.uniform(-0.5 * np.pi, 0.5 * np.pi, n)
    r = 0.01 * (1 - 0.5 * t / 0.4)
    points = np.column_stack([t * 0.8, r * np.cos(angle), t * 0.6 + r * np.sin(angle)])
    return points + np.asarray(offset, dtype=np.float64)
