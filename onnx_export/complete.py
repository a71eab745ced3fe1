"""Complete branch scans with an exported model and measure their traits, as the Blender extension does.

    python -m onnx_export.complete SCANS... --out traits.csv [--trunk TRUNK | --trunk-spheres QSM]
        [--tree-json TREE_JSON] [--model MODEL] [--completions DIR] [--no-scan-first] [--max-scan-spacing-mm MM]
        [--workers N] [--resume]

For each partial branch scan (metres, z up; the clouds and trunk options of ``python -m
real2sim.traits``): the model (by default the bundled one) completes it under the
:class:`~onnx_export.runtime.CompletionReading`'s mirrors, and one CSV row gives its traits read
the product's way:

* scan first (the default): the scan's traits, a trait the scan cannot measure from the
  completion, and the diameter from the model's skeleton where the skeleton reads one
  (real2sim.traits.scan_first); ``--no-scan-first``: the completion's traits, with the scan's
  diameter for a branch the completion reads thick (real2sim.traits.scan_diameter_if_thick);
* a completion's traits are the median over its mirrors, its diameter the median of its
  skeletons' over the reading's window beyond the trunk's surface
  (real2sim.traits.measure_completion), so the skeleton's diameter needs the trunk (``--trunk``
  or ``--trunk-spheres``).

The notes column says where each trait came from and why one is missing. ``--completions DIR``
also writes each scan's completion (``<tree>_b<branch>_completed.ply``, the unmirrored dense
points; the scan's file name where the ids are not known) and skeleton (``..._skeleton.ply``,
centres with a ``radius`` property), in the scans' frame. A scan that cannot be read or
completed gets a row saying why; the model is checked before any scan is read. Completion runs
in this process; ``--workers N`` measures the traits, most of the time, in N processes. The
table is rewritten (atomically) as scans finish, and ``--resume`` continues a stopped run.
numpy + onnxruntime + real2sim only.
"""

from __future__ import annotations

import argparse
import csv
import multiprocessing
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from real2sim.cloud_units import branch_units_problem, median_point_spacing_m
from real2sim.io_points import write_ply_points
from real2sim.progress import progress_bar
from real2sim.traits import (BranchTraits, TraitOptions, TrunkAxis, add_branch_cloud_arguments, branch_cloud_inputs,
                             branch_points, measure_branch, measure_completion, scan_and_completion_traits,
                             write_traits_csv)

from .runtime import (BranchCompleter, BranchCompletion, CompletionReading, InvalidPointsError,
                      ModelCompatibilityError, default_model_path)

__all__ = ["read_completed_branch", "main"]


def read_completed_branch(scan_m: np.ndarray, completions: list[BranchCompletion], radii_from_scan: bool,
                          trunk: TrunkAxis | None, junction_m: np.ndarray | None, options: TraitOptions,
                          reading: CompletionReading, scan_is_first: bool = True) -> BranchTraits:
    """Traits of a scan (N, 3) m and its completions (the unmirrored first) as the product reads them.

    radii_from_scan: whether the model's skeleton radii are the scan's circles
    (BranchCompleter.skeleton_radii_from_scan), the only radii the skeleton's diameter is read from. The
    completions give no diameter where the scan is too sparse (CompletionReading.without_diameter_if_sparse).
    """
    def measure_scan() -> BranchTraits:
        return measure_branch(scan_m, trunk_axis_m=trunk, junction_m=junction_m, options=options)

    def measure_completions() -> BranchTraits:
        skeletons = [(c.skeleton, c.skeleton_radii, c.skeleton_radius_reach) for c in completions
                     if c.skeleton is not None] \
            if reading.diameter_from_skeleton and radii_from_scan else []
        traits = measure_completion([c.dense for c in completions], skeletons, reading.skeleton_diameter_window_m,
                                    trunk, junction_m=junction_m, options=options)
        return reading.without_diameter_if_sparse(traits, 1000.0 * median_point_spacing_m(scan_m))

    return scan_and_completion_traits(measure_scan, measure_completions, scan_is_first, reading.scan_diameter_from_mm,
                                      reading.scan_first_angle_weight_for(len(completions)))


def _completion_stems(paths: list[Path], ids: list[tuple[str, str]]) -> list[str]:
    """A file stem per scan, unique: <tree>_b<branch> where the tree is known, else the scan's own stem."""
    stems, used = [], set()
    for path, (tree_id, branch_id) in zip(paths, ids):
        if not tree_id:
            stem = path.stem
        elif branch_id.isdigit():
            stem = f"{tree_id}_b{int(branch_id):03d}"
        else:
            stem = f"{tree_id}_{branch_id}"
        unique, n = stem, 1
        while unique in used:  # the views of one branch, or scans of one name in several folders
            n += 1
            unique = f"{stem}_{n}"
        used.add(unique)
        stems.append(unique)
    return stems


def _write_completion(folder: Path, stem: str, completion: BranchCompletion) -> None:
    write_ply_points(folder / f"{stem}_completed.ply", completion.dense)
    if completion.skeleton is not None:
        write_ply_points(folder / f"{stem}_skeleton.ply", completion.skeleton,
                         {"radius": np.asarray(completion.skeleton_radii, dtype=np.float32)})


@dataclass(frozen=True)
class _Reading:
    """How every scan of a run is read: its trunk, the branches' origins and the reading's settings."""

    trunk: TrunkAxis | None
    origins: dict
    options: TraitOptions
    reading: CompletionReading
    radii_from_scan: bool
    scan_is_first: bool


def _measure(job: tuple) -> dict:
    """One CSV row's traits and notes from (scan, completions, branch id, _Reading); runs in a worker process."""
    scan, completions, branch_id, how = job
    traits = read_completed_branch(scan, completions, how.radii_from_scan, how.trunk, how.origins.get(branch_id),
                                   how.options, how.reading, how.scan_is_first)
    return traits.row()


def _completed(path: Path, branch_id: str, tree_json: Path | None, origins: dict, completer: BranchCompleter,
               mirrors: int) -> tuple[np.ndarray, list[BranchCompletion]] | str:
    """(scan (N, 3) m in the trunk's frame, its completions, the unmirrored first), or why the scan has none."""
    scan = branch_points(path, branch_id, tree_json, origins)
    problem = scan if isinstance(scan, str) else branch_units_problem(scan)
    if problem is not None:
        return problem
    try:
        return scan, completer.complete_mirrored(scan, mirrors=mirrors)
    except InvalidPointsError as error:
        return f"cannot be completed: {error}"


def _finished_rows(out: Path, ids: list[tuple[str, str]]) -> list[dict]:
    """The rows of an earlier run's table at ``out`` (for --resume), checked to be of the first scans given."""
    if not out.is_file():
        return []
    with open(out, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if len(rows) > len(ids):
        raise ValueError(f"{out}: holds {len(rows)} rows, more than the {len(ids)} scans given: not this run's table")
    for k, row in enumerate(rows):
        if (row.get("tree_id"), row.get("branch_id")) != ids[k]:
            raise ValueError(f"{out}: row {k + 1} is {row.get('tree_id')}:{row.get('branch_id')}, but scan {k + 1} "
                             f"is {ids[k][0]}:{ids[k][1]}; give the scans in the first run's order, or drop --resume")
    return rows


def _rows(args, completer: BranchCompleter, ids: list, how: _Reading, pool, rows: list[dict]) -> list[dict]:
    """A CSV row per scan, in the scans' order: completed here, measured in the pool's processes (or here).

    rows: the finished rows of the first scans (--resume). The table is written after every chunk
    of scans, so a stopped run keeps what it measured.
    """
    scans = list(zip(args.clouds, ids, _completion_stems(args.clouds, ids)))
    chunk = max(1, 2 * args.workers)  # completions held in memory at once: a few MB a scan
    bar = progress_bar(len(scans), "complete", disable=args.no_progress, unit="scan")
    bar.update(len(rows))
    try:
        for first in range(len(rows), len(scans), chunk):
            part, jobs, notes = scans[first:first + chunk], [], {}
            for k, (path, (_, branch_id), stem) in enumerate(part):
                found = _completed(path, branch_id, args.tree_json, how.origins, completer, how.reading.mirrors)
                if isinstance(found, str):
                    print(f"{path}: {found}", file=sys.stderr)
                    notes[k] = {"notes": f"{path.name}: {found}"}
                    continue
                if args.completions is not None:
                    _write_completion(args.completions, stem, found[1][0])
                jobs.append((*found, branch_id, how))
            measured = iter(pool.map(_measure, jobs) if pool is not None else map(_measure, jobs))
            for k, (_, (tree_id, branch_id), _) in enumerate(part):
                rows.append({"tree_id": tree_id, "branch_id": branch_id, **(notes[k] if k in notes else next(measured))})
            write_traits_csv(args.out, rows)
            bar.update(len(part))
    finally:
        bar.close()
    return rows


def main(argv: list[str] | None = None) -> int:
    """Complete and measure each scan, one CSV row per scan; returns 0, or 1 on a bad argument, file or model."""
    parser = argparse.ArgumentParser(prog="python -m onnx_export.complete", description=__doc__.split("\n")[0])
    add_branch_cloud_arguments(parser)
    parser.add_argument("--model", type=Path, help="an exported .onnx model (default: the bundled model)")
    parser.add_argument("--completions", type=Path, metavar="DIR",
                        help="also write each completion's dense points and skeleton here (PLY, the scans' frame)")
    parser.add_argument("--no-scan-first", action="store_true",
                        help="read the completion's traits, not the scan's first (the scan's diameter for a "
                             f"branch the completion reads {CompletionReading.scan_diameter_from_mm:g} mm or more)")
    parser.add_argument("--max-scan-spacing-mm", type=float, default=CompletionReading.max_scan_spacing_mm,
                        help="no diameter from the completion of a scan whose points lie farther apart (median, mm; "
                             f"default {CompletionReading.max_scan_spacing_mm:g}: the bundled model reads sparser "
                             "scans' branches thin; 0: never withheld)")
    parser.add_argument("--threads", type=int, help="onnxruntime threads (default: all cores)")
    parser.add_argument("--workers", type=int, default=1, help="processes measuring traits (default 1)")
    parser.add_argument("--resume", action="store_true",
                        help="keep the rows already in --out (a stopped run's, same scans in the same order) and "
                             "measure the rest")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error("--workers must be at least 1")
    try:
        reading = CompletionReading(max_scan_spacing_mm=args.max_scan_spacing_mm)
    except ValueError as error:
        parser.error(f"--max-scan-spacing-mm: {error}")
    model = args.model or default_model_path()
    try:
        if not model.is_file():
            raise FileNotFoundError(f"{model}: no such model file" + ("" if args.model else
                                    " (this install has no bundled model: give --model)"))
        completer = BranchCompleter(model, threads=args.threads)
        ids, trunk, origins = branch_cloud_inputs(args)
        finished = _finished_rows(args.out, ids) if args.resume else []  # another table is refused here
        if args.completions is not None:
            args.completions.mkdir(parents=True, exist_ok=True)
    except (OSError, ValueError, ModelCompatibilityError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    how = _Reading(trunk, origins, TraitOptions(diameter_method=args.diameter_method), reading,
                   completer.skeleton_radii_from_scan, not args.no_scan_first)
    # spawn, not fork: this process holds onnxruntime's threads.
    pool = ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) \
        if args.workers > 1 else None
    try:
        rows = _rows(args, completer, ids, how, pool, finished)
    finally:
        if pool is not None:
            pool.shutdown()
    print(f"{len(rows)} rows -> {args.out} ({completer.path.name}, {completer.variant})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
