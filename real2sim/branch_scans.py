"""Cutting a whole-tree scan into the product's branch scans, by the tree's QSM fitted to that scan.

    python -m real2sim.branch_scans SCAN --qsm QSM --out DIR [--tree-id ID] [--max-surface-distance-m D]

A real scan has no branch labels; its QSM (TreeQSM, rTwig, AppleQSM or the native spheres, in the
scan's frame and units) gives them: each point takes the axis whose tube surface lies nearest
(none farther than ``max_surface_distance_m``: ground, neighbours, stray returns), and each
primary branch keeps the dataset's crop rule (real2sim.partials.crop_sample): its points and its
sub-branches', and the trunk's within ``junction_crop_trunk_radii`` trunk radii of its junction.
DIR receives ``<tree>_b<NNN>.pcd`` per primary branch in its branch-local frame (origin at the
junction, world axes, as the dataset's partials), ``branch_scans.json`` (each branch's origin_m,
the ``--tree-json`` of ``python -m onnx_export.complete``), and ``qsm_traits.csv``: the QSM's own
traits of each branch (its cylinders' diameter where the branch leaves the trunk, crotch angle,
length, height; a fitted model, not a field measurement). A branch with fewer than ``min_points``
points is listed as skipped, with its count.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from real2sim.atomic import atomic_write_bytes
from real2sim.build_plan import AxisPlan, descendants, plan_tree
from real2sim.config import BuildConfig
from real2sim.dataset_config import DatasetConfig
from real2sim.ground_truth import junction_crop
from real2sim.orchard_scene import TARGET_TREE
from real2sim.partials import crop_sample
from real2sim.polyline import tube_offset_m
from real2sim.progress import progress_bar
from real2sim.reference_traits import reference_branch_traits
from real2sim.scanner import LabelledScan
from real2sim.skeleton import SkeletalSpheres
from real2sim.traits import write_traits_csv

__all__ = ["BranchScanConfig", "BranchScan", "axis_labels", "iter_axis_labels", "cut_branch_scans",
           "branch_scans_from_labels", "qsm_branch_rows", "main"]

UNLABELLED = -1


@dataclass(frozen=True)
class BranchScanConfig:
    """How a whole-tree scan is cut by its QSM; metres."""

    # A scan point farther than this from every QSM surface belongs to none of its axes. A QSM leaves out
    # twigs thinner than its scan resolves; their points lie within a few centimetres of the branch they
    # grow on, and belong to it.
    max_surface_distance_m: float = 0.05
    min_points: int = DatasetConfig.min_partial_points
    # Below this share of points near the QSM, the scan and the QSM are taken to be in different frames.
    min_labelled_fraction: float = 0.2
    # The QSM's own radii, not a taper rule's: they were fitted to this scan.
    build: BuildConfig = field(default_factory=lambda: BuildConfig(radius_rule="spheres"))


@dataclass(frozen=True)
class BranchScan:
    """One primary branch's scan: points (N, 3) float32 in its branch-local frame (world = local + junction_m) and
    the axis (N,) int32 each point was labelled with (the branch, a sub-branch, or the parent near the junction)."""

    branch_id: int
    points_local_m: np.ndarray
    junction_m: np.ndarray
    crop_radius_m: float
    axis_ids: np.ndarray


def axis_labels(points_m: np.ndarray, plans: dict[int, AxisPlan], max_surface_distance_m: float,
                chunk: int = 4096, on_axis: Callable[[], None] | None = None) -> np.ndarray:
    """The axis id (N,) int32 whose tube surface is nearest each point (N, 3) m; UNLABELLED beyond the distance.

    on_axis, when given, is called after each axis (a progress bar's step: a tree scan of millions of points
    takes minutes)."""
    for labels in iter_axis_labels(points_m, plans, max_surface_distance_m, chunk):
        if on_axis is not None:
            on_axis()
    return labels


def iter_axis_labels(points_m: np.ndarray, plans: dict[int, AxisPlan], max_surface_distance_m: float,
                     chunk: int = 4096) -> Iterator[np.ndarray]:
    """axis_labels' labels (N,) as they stand after each axis in turn, one yield per axis (len(plans) >= 1); the
    last is axis_labels'. For callers that step (a Blender operator's progress bar)."""
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    nearest = np.full(len(points), np.inf)
    labels = np.full(len(points), UNLABELLED, dtype=np.int32)
    for axis_id, plan in plans.items():
        # Only points inside the tube's padded bounds can come within the distance of its surface.
        pad = float(plan.radii_m.max()) + max_surface_distance_m
        low, high = plan.points_m.min(axis=0) - pad, plan.points_m.max(axis=0) + pad
        candidates = np.flatnonzero(np.all((points >= low) & (points <= high), axis=1))
        surface = np.abs(tube_offset_m(plan.points_m, plan.radii_m, points[candidates], chunk))
        closer = surface < nearest[candidates]
        nearest[candidates[closer]] = surface[closer]
        labels[candidates[closer]] = axis_id
        yield np.where(nearest > max_surface_distance_m, UNLABELLED, labels).astype(np.int32)


def cut_branch_scans(points_m: np.ndarray, tree: SkeletalSpheres, config: BranchScanConfig = BranchScanConfig(),
                     source: str = "scan", on_axis: Callable[[], None] | None = None
                     ) -> tuple[list[BranchScan], np.ndarray]:
    """Each primary branch's scan (in the tree's order) and every point's axis label (N,), from a scan (N, 3) m.

    ValueError naming source when too few points lie near the QSM (another frame or unit); on_axis as
    axis_labels'.
    """
    plans = plan_tree(tree, config.build)
    labels = axis_labels(points_m, plans, config.max_surface_distance_m, on_axis=on_axis)
    return branch_scans_from_labels(points_m, labels, tree, plans, config, source), labels


def branch_scans_from_labels(points_m: np.ndarray, labels: np.ndarray, tree: SkeletalSpheres,
                             plans: dict[int, AxisPlan], config: BranchScanConfig = BranchScanConfig(),
                             source: str = "scan") -> list[BranchScan]:
    """Each primary branch's scan (in the tree's order) from a scan (N, 3) m, its axis labels (N,) and the plans
    (plan_tree(tree, config.build)) they were labelled by; ValueError naming source as cut_branch_scans'."""
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    labelled = float(np.mean(labels != UNLABELLED)) if len(labels) else 0.0
    if labelled < config.min_labelled_fraction:
        raise ValueError(f"{source}: {labelled:.0%} of its {len(points)} points lie within "
                         f"{config.max_surface_distance_m} m of the QSM's surfaces (at least "
                         f"{config.min_labelled_fraction:.0%} expected): are the scan and the QSM in the same frame "
                         "and units?")
    scan = LabelledScan(points, np.where(labels == UNLABELLED, -1, TARGET_TREE).astype(np.int32), labels,
                        np.zeros(len(points), dtype=np.int16), np.zeros(len(points), dtype=bool))
    branches = []
    for axis in tree.primary_branches:
        junction, crop_radius = junction_crop(plans, axis.axis_id, config.build)
        local, kept = crop_sample(scan, descendants(plans, axis.axis_id), axis.parent_axis_id, junction, crop_radius)
        branches.append(BranchScan(axis.axis_id, local, np.asarray(junction, dtype=np.float64), float(crop_radius),
                                   kept["branch_id"]))
    return branches


def qsm_branch_rows(tree: SkeletalSpheres, config: BranchScanConfig = BranchScanConfig()) -> list[dict]:
    """The QSM's own traits of each primary branch, as rows of write_traits_csv."""
    plans = plan_tree(tree, config.build)
    trunk = plans[tree.trunk.axis_id]
    rows = []
    for axis in tree.primary_branches:
        plan = plans[axis.axis_id]
        traits = reference_branch_traits(plan.points_m, plan.radii_m, trunk.points_m, trunk.radii_m)
        row = {"tree_id": tree.tree_id, "branch_id": str(axis.axis_id), **traits.row()}
        row["notes"] = "the QSM's cylinders: diameter where the branch leaves the trunk's surface"
        rows.append(row)
    return rows


def _branch_file(out: Path, tree_id: str, branch_id: int) -> Path:
    return out / f"{tree_id}_b{branch_id:03d}.pcd"


def _write_outputs(out: Path, tree: SkeletalSpheres, branches: list[BranchScan], labels: np.ndarray,
                   sources: dict, config: BranchScanConfig) -> tuple[int, list[str]]:
    """Write the kept branches' PCDs, then the record and the QSM's traits; (branches written, skip lines)."""
    from real2sim.io_points import write_pcd

    out.mkdir(parents=True, exist_ok=True)
    written, skipped, records = 0, [], []
    for branch in branches:
        record = {"branch_id": str(branch.branch_id), "origin_m": branch.junction_m.tolist(),
                  "crop_radius_m": branch.crop_radius_m, "points": len(branch.points_local_m)}
        if len(branch.points_local_m) >= config.min_points:
            path = _branch_file(out, tree.tree_id, branch.branch_id)
            write_pcd(path, branch.points_local_m)
            record["file"] = path.name
            written += 1
        else:
            skipped.append(f"branch {branch.branch_id}: {len(branch.points_local_m)} points "
                           f"(fewer than {config.min_points})")
        records.append(record)
    summary = {"tree_id": tree.tree_id, "sources": sources, "config": asdict(config),
               "points": int(len(labels)), "labelled_points": int(np.sum(labels != UNLABELLED)),
               "branches": records}
    atomic_write_bytes(out / "branch_scans.json", (json.dumps(summary, indent=2) + "\n").encode("utf-8"))
    write_traits_csv(out / "qsm_traits.csv", qsm_branch_rows(tree, config))
    return written, skipped


def main(argv: list[str] | None = None) -> int:
    """Cut a scan by its QSM into DIR; returns 0, or 1 on a bad argument or file (the message names it)."""
    from real2sim.io_points import PointCloudFormatError, read_points
    from real2sim.qsm import read_qsm
    from real2sim.skeleton import QSMFormatError

    parser = argparse.ArgumentParser(prog="python -m real2sim.branch_scans", description=__doc__.split("\n")[0])
    parser.add_argument("scan", type=Path, help="the whole-tree scan (.pcd/.ply/.las/.xyz/.txt), metres")
    parser.add_argument("--qsm", type=Path, required=True, help="its QSM, same frame and units (its first tree)")
    parser.add_argument("--out", type=Path, required=True, help="folder for the branch scans")
    parser.add_argument("--tree-id", help="the tree id in the file names (default: the QSM's, its file name where "
                                          "the format has none)")
    parser.add_argument("--max-surface-distance-m", type=float, default=BranchScanConfig.max_surface_distance_m)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if not args.max_surface_distance_m > 0:
        print(f"error: --max-surface-distance-m {args.max_surface_distance_m} must be positive", file=sys.stderr)
        return 1
    config = BranchScanConfig(max_surface_distance_m=args.max_surface_distance_m)
    try:
        tree = read_qsm(args.qsm, args.tree_id)[0]
        points = read_points(args.scan)
        bar = progress_bar(len(tree.axes), "label points", disable=args.no_progress, unit="axis")
        try:
            branches, labels = cut_branch_scans(points, tree, config, str(args.scan), lambda: bar.update(1))
        finally:
            bar.close()
    except (OSError, PointCloudFormatError, QSMFormatError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    sources = {"scan": str(args.scan), "qsm": str(args.qsm)}
    written, skipped = _write_outputs(args.out, tree, branches, labels, sources, config)
    for line in skipped:
        print(f"skipped {line}")
    print(f"{written} branch scans of {len(branches)} primary branches ({np.mean(labels != UNLABELLED):.0%} of "
          f"{len(labels)} points near the QSM) -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
