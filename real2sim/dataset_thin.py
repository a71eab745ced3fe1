"""A dataset whose partial views are thinned as a sparser scanner would have sampled them (DESIGN 4.2).

    python -m real2sim.dataset thin OUT SOURCE --voxel-mm V [--splits test ...] [--seed 0] [--copy]

What it is for: reading a model on scans sparser than the simulated ones (a real TLS tree scan's
points lie about 9 mm apart, the simulated views' 1.3-1.9 mm; docs/onnx.md), branch by branch
against the same truth, with ``training.compare_traits`` or ``training.evaluate`` on OUT.

* Each partial view of the chosen splits keeps one random point per occupied voxel of edge V mm
  (:func:`real2sim.sampling.voxel_thin_indices`), with its labels; the draw is seeded by ``seed``
  and the view's path, so a rerun gives the same bytes.
* Every other file (complete clouds, skeletons, the other splits, the tree folders, the index) is
  a hard link (``--copy`` copies), so OUT costs little disk and SOURCE is never written: a thinned
  view replaces its link in OUT atomically.
* OUT gets ``thinning.json`` first (the request), then its files, then the record completed with
  the views' median point count and spacing before and after. A stopped run resumes when run again
  with the same arguments; OUT holding anything else is refused.
"""

from __future__ import annotations

import json
import os
import zlib
from pathlib import Path

import numpy as np

from .atomic import atomic_write_bytes, place_file
from .cloud_units import median_point_spacing_m
from .dataset import SPLITS, DatasetError, check_dataset, read_layout
from .io_points import read_point_attributes, write_pcd
from .progress import progress_bar
from .sampling import voxel_thin_indices

__all__ = ["THINNING_RECORD", "thin_dataset"]

THINNING_RECORD = "thinning.json"


def thin_dataset(out: str | os.PathLike, source: str | os.PathLike, voxel_m: float,
                 splits: tuple[str, ...] = ("test",), seed: int = 0, copy: bool = False, progress: bool = True) -> dict:
    """Write OUT as SOURCE with the partial views of splits voxel-thinned (edge voxel_m, metres); returns the record.

    DatasetError names the folder and the problem: a source that fails its check, an OUT that holds
    something else, an unknown split or a voxel edge that is not positive.
    """
    out, source = Path(out), Path(source)
    request = _request(out, source, voxel_m, splits, seed)
    problems = check_dataset(source)
    if problems:
        raise DatasetError(f"{source}: not a valid dataset ({problems[0]}; {len(problems)} problem(s) in all)")
    _start(out, request)
    layout = read_layout(source)
    thinned_roots = {layout.kind_folder(split, "partial") for split in splits}
    files = sorted(p for p in source.rglob("*") if p.is_file() and p.name != THINNING_RECORD)
    before, after = [], []
    bar = progress_bar(len(files), f"thin {out.name}", disable=not progress, unit="file")
    try:
        for path in files:
            relative = path.relative_to(source)
            if path.suffix == ".pcd" and any(root in path.parents for root in thinned_roots):
                before_view, after_view = _thin_view(path, out / relative, voxel_m, seed, relative.as_posix())
                before.append(before_view)
                after.append(after_view)
            else:
                place_file(path, out / relative, copy)
            bar.update(1)
    finally:
        bar.close()
    record = {**request, "finished": True, "views": len(before),
              "median_points": {"before": _median(b[0] for b in before), "after": _median(a[0] for a in after)},
              "median_spacing_mm": {"before": _median(b[1] for b in before), "after": _median(a[1] for a in after)}}
    atomic_write_bytes(out / THINNING_RECORD, (json.dumps(record, indent=2) + "\n").encode("utf-8"))
    return record


def _request(out: Path, source: Path, voxel_m: float, splits: tuple[str, ...], seed: int) -> dict:
    if not voxel_m > 0:
        raise DatasetError(f"voxel edge must be positive, got {voxel_m} m")
    unknown = sorted(set(splits) - set(SPLITS))
    if unknown or not splits:
        raise DatasetError(f"splits {', '.join(unknown) or '(none)'}: choose from {', '.join(SPLITS)}")
    if out.resolve() == source.resolve() or source.resolve() in out.resolve().parents:
        raise DatasetError(f"{out}: OUT must lie outside SOURCE ({source})")
    return {"source": str(source), "voxel_m": float(voxel_m), "splits": sorted(splits), "seed": int(seed)}


def _start(out: Path, request: dict) -> None:
    """Write the request to OUT, or check that OUT holds a run of the same request (a resume)."""
    record = out / THINNING_RECORD
    if record.is_file():
        earlier = json.loads(record.read_bytes())
        if {k: earlier.get(k) for k in request} != request:
            raise DatasetError(f"{out}: holds another thinning ({record.name}: {json.dumps(earlier)[:200]})")
        return
    if out.exists() and any(out.iterdir()):
        raise DatasetError(f"{out}: not empty, and no {THINNING_RECORD} of this request: choose a new folder")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(record, (json.dumps({**request, "finished": False}, indent=2) + "\n").encode("utf-8"))


def _thin_view(path: Path, target: Path, voxel_m: float, seed: int, key: str) -> tuple[tuple, tuple]:
    """Write the thinned view; (points, spacing mm) before and after."""
    fields = read_point_attributes(path)
    xyz = np.column_stack([np.asarray(fields[a], dtype=np.float64) for a in "xyz"])
    rng = np.random.default_rng([seed, zlib.crc32(key.encode("utf-8"))])
    keep = voxel_thin_indices(xyz, voxel_m, rng)
    labels = {name: values[keep] for name, values in fields.items() if name not in ("x", "y", "z")}
    target.parent.mkdir(parents=True, exist_ok=True)
    write_pcd(target, xyz[keep], labels)
    return ((len(xyz), 1000.0 * median_point_spacing_m(xyz)),
            (len(keep), 1000.0 * median_point_spacing_m(xyz[keep])))


def _median(values) -> float | None:
    values = [v for v in values if np.isfinite(v)]
    return float(np.median(values)) if values else None
