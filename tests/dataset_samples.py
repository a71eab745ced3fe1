"""A tiny valid branch dataset written through real2sim.dataset's public API, for the dataset tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from real2sim.dataset import DatasetLayout, assign_splits, merge, sample_id, write_plan, write_sample, \
    write_samples_record

TREES = ["t0", "t1", "t2", "t3"]
VIEWS = 2
TAX = "apple_branch"


def random_labels(rng, n: int) -> dict:
    return {"branch_id": rng.integers(0, 5, n), "station_id": rng.integers(0, 4, n),
            "ghost": rng.integers(0, 2, n).astype(bool)}


def random_views(rng, views: int = VIEWS) -> list:
    out = []
    for _ in range(views):
        n = int(rng.integers(5, 40))
        out.append((rng.normal(size=(n, 3)) * 0.1, random_labels(rng, n)))
    return out


def random_skeleton(rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    directions = rng.normal(size=(100, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return rng.normal(size=(100, 3)) * 0.2, rng.uniform(0.005, 0.03, 100), directions


def build_dataset(root: Path, name: str = "branches", trees=TREES, views: int = VIEWS, seed: int = 7) -> DatasetLayout:
    """A tiny valid dataset: `trees` (4 by default), 2 samples each (branches 0 and 3), `views` views."""
    layout = DatasetLayout(root, name)
    assignment = assign_splits(list(trees), seed=seed)
    write_plan(layout, {"views": views, "seed": seed, "parameters": {"scanner": "synthetic", "noise_m": 0.002},
                        "split": assignment})
    rng = np.random.default_rng(seed)
    for tree in trees:
        split = assignment[tree]
        ids = [sample_id(tree, b) for b in (0, 3)]
        for sid in ids:
            write_sample(layout, split, sid, random_views(rng, views), rng.normal(size=(16384, 3)) * 0.1,
                         *random_skeleton(rng))
        write_samples_record(layout, tree, {"split": split, "samples": ids, "source": "test", "branch_count": 2})
    merge(root)
    return layout
