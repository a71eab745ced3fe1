"""A small branch dataset written through real2sim.dataset: tapered tubes seen from one side."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from real2sim.dataset import DatasetLayout, merge, sample_id, write_plan, write_sample, write_samples_record


def tapered_branch(rng: np.random.Generator, length_m: float, base_radius_m: float, tilt: float):
    """Complete surface (16384, 3), skeleton (100, 3), radii (100,), directions (100, 3) of a straight tapered tube."""
    direction = np.array([np.cos(tilt), 0.0, np.sin(tilt)])
    side = np.array([-np.sin(tilt), 0.0, np.cos(tilt)])
    other = np.cross(direction, side)
    s = np.linspace(0.0, length_m, 100)
    radii = base_radius_m * (1 - 0.6 * s / length_m)
    t = rng.uniform(0, length_m, 16384)
    angle = rng.uniform(0, 2 * np.pi, 16384)
    r = np.interp(t, s, radii)
    complete = t[:, None] * direction + r[:, None] * (np.cos(angle)[:, None] * side + np.sin(angle)[:, None] * other)
    return complete, s[:, None] * direction, radii, np.repeat(direction[None], 100, axis=0)


def one_sided_views(rng: np.random.Generator, complete: np.ndarray, views: int, count: int = 1500):
    """Partial views: the half of the surface facing a random horizontal direction, subsampled."""
    out = []
    for _ in range(views):
        look = rng.normal(size=3) * [1, 1, 0]
        visible = np.flatnonzero(complete @ look > np.median(complete @ look))
        points = complete[rng.choice(visible, count, replace=False)]
        labels = {"branch_id": np.ones(count, np.int32), "station_id": np.zeros(count, np.uint8),
                  "ghost": np.zeros(count, np.uint8)}
        out.append((points, labels))
    return out


def write_branch_dataset(root: Path, trees: int = 3, branches: int = 2, views: int = 2, seed: int = 0) -> Path:
    """A valid dataset of `trees` x `branches` tapered tubes with one-sided partial views; returns its root."""
    rng = np.random.default_rng(seed)
    layout = DatasetLayout(root, root.name)
    tree_ids = [f"t{k}" for k in range(trees)]
    splits = ["train"] * max(trees - 2, 1) + ["val", "test"][: max(trees - 1, 0)]
    split = {tree_id: s for tree_id, s in zip(tree_ids, splits)}
    write_plan(layout, {"views": views, "seed": seed, "split": split})
    for tree_id in tree_ids:
        ids = []
        for b in range(branches):
            complete, centers, radii, directions = tapered_branch(rng, rng.uniform(0.3, 0.6), rng.uniform(0.006, 0.015),
                                                                  rng.uniform(0.0, 0.8))
            sid = sample_id(tree_id, b + 1)
            write_sample(layout, split[tree_id], sid, one_sided_views(rng, complete, views), complete, centers, radii,
                         directions)
            ids.append(sid)
        write_samples_record(layout, tree_id, {"tree_id": tree_id, "split": split[tree_id], "samples": ids})
    merge(root)
    return root


@pytest.fixture(scope="session")
def branch_dataset(tmp_path_factory) -> Path:
    return write_branch_dataset(tmp_path_factory.mktemp("data") / "tubes")


# Not marked `blender`: the datasets are built with bpy in a subprocess (the fixture skips without it), and the
# Blender side of the loop is covered on both bpy versions by tests/headless; this runs once, on the main venv.
@pytest.fixture(scope="session")
def report(tmp_path_factory) -> Path:
    """A finished Sim2Real report on the tiny budget: OUT with data/fb, models/SLUG/model.onnx and branches.csv."""
    for module in ("bpy", "torch", "onnxruntime", "matplotlib"):
        pytest.importorskip(module)
    from training.sim2real_report import main

    out = tmp_path_factory.mktemp("report") / "tiny"
    assert main(["--budget", "tiny", "--out", str(out)]) == 0
    return out
