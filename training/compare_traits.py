"""Models' trait readings against the scan's on any branches of a dataset, paired, with tree-bootstrap intervals.

    python -m training.compare_traits --data DIR --models RUN/model.onnx [MORE.onnx ...]
        [--split test|val|train|all] [--trees PATTERN ...] [--min-diameter-mm D] [--every N] [--views V] [--out DIR]

Every reading measures the same views of the same branches: the scan is the raw partial, a model
is the median over its mirrored completions, its diameter its skeletons' for a model fitted to the
scan's circles, else the partial's where that median reads a thick branch (as in the Sim2Real
report, whose budget file says how branches are measured). Each model also gets its scan-first
reading, as the product reads a completed scan by default (real2sim.traits.scan_first: the scan's
traits, the skeleton's diameter, the two crotch angles' weighted mean), derived from the two readings
without measuring again. Errors are paired: a view counts for a trait only where the truth, the scan
and every model measure it; where a sparse scan misses views, each model is also paired with the first
on every view the two measure. Intervals resample whole trees, since one tree's branches are not
independent. Each reading's traits are kept under OUT/readings, keyed by the model file's hash and the
branches read, so a rerun, or a rerun with one more model, measures only what is new.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import sys
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from onnx_export.runtime import BranchCompleter, ModelCompatibilityError
from real2sim.atomic import atomic_write_bytes
from real2sim.traits import BranchTraits, scan_first
from real2sim.scan_realism import class_labels, diameter_class
from real2sim.trait_metrics import PairedDifference, agreement, error_summary, tree_bootstrap_difference
from training.sim2real_report import (ALL_SPLITS, BASELINE, ReportConfig, ReportConfigError, Row, TestBranch,
                                      load_report_config, measure_row, test_branches)

SCAN = "scan"
SCAN_FIRST = ", scan first"  # a model's scan-first reading is named <model><SCAN_FIRST>
COMPARED_TRAITS = ("diameter_mm", "crotch_angle_deg")


class ComparisonError(ValueError):
    """Arguments that cannot be compared on; the message names the file or option and the problem."""


@dataclass(frozen=True)
class ComparisonSettings:
    """How errors are grouped and how their intervals are drawn."""

    # Branch diameter classes (mm) of the table: thin shoots, those around the pruning rules' 20 mm candidate
    # threshold, thick limbs.
    size_edges_mm: tuple[float, ...] = (15.0, 25.0)
    resamples: int = 2000
    seed: int = 0


@dataclass
class Readings:
    """One reading's traits and CD-l1 x 1000 of every (branch, view), NaN where it cannot measure."""

    name: str
    diameter_mm: np.ndarray  # (B, V)
    crotch_angle_deg: np.ndarray  # (B, V)
    cd_l1_x1000: np.ndarray  # (B, V)
    diameter_from_skeleton: np.ndarray | None = None  # (B, V) bool: the diameter is the model's skeleton's


def model_label(path: Path) -> str:
    """A model's name in the table: its run folder for RUN/model.onnx, else the file's stem."""
    return path.parent.name if path.stem == "model" and path.parent.name else path.stem


def reading_key(model: Path | None, branches: list[TestBranch], views: int, config: ReportConfig) -> str:
    """A hash of everything a reading's numbers depend on: the model's bytes, the branches' files and truth, options."""
    digest = hashlib.sha256()
    if model is not None:
        digest.update(model.read_bytes())
    for branch in branches:  # the files, not only the ids: another dataset reuses the same sample ids
        for path in [*branch.partial_paths[:views], branch.complete_path]:
            digest.update(path.read_bytes())
    digest.update(json.dumps([[(b.sample_id, b.truth.diameter_mm, b.truth.crotch_angle_deg) for b in branches],
                              views, asdict(config.traits), asdict(config.completion) if model is not None else None],
                             default=str).encode())
    return digest.hexdigest()


def branches_at_least(branches: list[TestBranch], min_diameter_mm: float) -> list[TestBranch]:
    """The branches whose true diameter (mm) is at least min_diameter_mm, in their order; all of them for 0."""
    if min_diameter_mm <= 0:
        return list(branches)
    return [b for b in branches if b.truth.diameter_mm is not None and b.truth.diameter_mm >= min_diameter_mm]


def _as_array(measurements, branches: list[TestBranch], views: int, value_of) -> np.ndarray:
    """(B, V) value_of(measurement) (a number, True / False, or None: NaN) of each branch and view."""
    index = {b.sample_id: i for i, b in enumerate(branches)}
    values = np.full((len(branches), views), np.nan)
    for m in measurements:
        value = value_of(m)
        values[index[m.branch.sample_id], m.view] = np.nan if value is None else value
    return values


def measure_readings(name: str, model: Path | None, branches: list[TestBranch], views: int, config: ReportConfig,
                     threads: int = 1, workers: int = 1) -> Readings:
    """One reading (the scan when model is None) of the first views views of every branch."""
    row = BASELINE if model is None else Row(name, "model")
    measurements = measure_row(row, branches, views, model, config.traits, threads, workers, config.completion)
    traits = [_as_array(measurements, branches, views, lambda m, t=t: getattr(m.traits, t)) for t in COMPARED_TRAITS]
    cd = _as_array(measurements, branches, views, lambda m: m.cd_l1_x1000)
    from_skeleton = _as_array(measurements, branches, views,
                              lambda m: m.traits.filled_from.get("diameter_mm") == "skeleton") == 1.0
    return Readings(name, *traits, cd, from_skeleton)


def cached_readings(name: str, model: Path | None, branches: list[TestBranch], views: int, config: ReportConfig,
                    folder: Path, threads: int = 1, workers: int = 1) -> tuple[Readings, bool]:
    """The reading from folder/NAME.npz when its key matches, else measured and written there; (readings, reused)."""
    key = reading_key(model, branches, views, config)
    path = folder / f"{name}.npz"
    try:
        with np.load(path) as stored:
            if str(stored["key"]) == key:
                return Readings(name, stored["diameter_mm"], stored["crotch_angle_deg"], stored["cd_l1_x1000"],
                                stored["diameter_from_skeleton"]), True
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):  # absent or unreadable: measured again
        pass
    readings = measure_readings(name, model, branches, views, config, threads, workers)
    buffer = io.BytesIO()
    np.savez(buffer, key=np.array(key), diameter_mm=readings.diameter_mm, crotch_angle_deg=readings.crotch_angle_deg,
             cd_l1_x1000=readings.cd_l1_x1000, diameter_from_skeleton=readings.diameter_from_skeleton)
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buffer.getvalue())
    return readings, False


def _traits_of_view(readings: Readings, index: tuple[int, int]) -> BranchTraits:
    """One view's compared traits as BranchTraits (the others unmeasured), a skeleton's diameter marked so."""
    def value(of_views: np.ndarray) -> float | None:
        return float(of_views[index]) if np.isfinite(of_views[index]) else None

    skeleton = readings.diameter_from_skeleton is not None and bool(readings.diameter_from_skeleton[index])
    return BranchTraits(diameter_mm=value(readings.diameter_mm), crotch_angle_deg=value(readings.crotch_angle_deg),
                        method={"diameter_mm": "its skeleton's"} if skeleton else {},
                        filled_from={"diameter_mm": "skeleton"} if skeleton else {})


def scan_first_readings(scan: Readings, model: Readings, completion_angle_weight: float) -> Readings:
    """The model's scan-first reading of every view (real2sim.traits.scan_first of the scan's and the model's);
    its CD that of the cloud its diameter came from, as in the Sim2Real report."""
    diameter, angle, cd = (np.full(scan.diameter_mm.shape, np.nan) for _ in range(3))
    for index in np.ndindex(scan.diameter_mm.shape):
        of_model = _traits_of_view(model, index)
        traits = scan_first(_traits_of_view(scan, index), lambda: of_model, completion_angle_weight)
        diameter[index] = np.nan if traits.diameter_mm is None else traits.diameter_mm
        angle[index] = np.nan if traits.crotch_angle_deg is None else traits.crotch_angle_deg
        cd[index] = (model if "diameter_mm" in traits.filled_from else scan).cd_l1_x1000[index]
    return Readings(model.name + SCAN_FIRST, diameter, angle, cd)


def paired_mask(readings: list[Readings], truth: np.ndarray, trait: str) -> np.ndarray:
    """(B, V) True where the truth (B,) and every reading measure trait."""
    mask = np.isfinite(truth)[:, None] & np.ones_like(readings[0].diameter_mm, dtype=bool)
    for r in readings:
        mask &= np.isfinite(getattr(r, trait))
    return mask


def _errors(r: Readings, truth: np.ndarray, trait: str, mask: np.ndarray) -> np.ndarray:
    return (getattr(r, trait) - truth[:, None])[mask]


def _true(truth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return np.broadcast_to(truth[:, None], mask.shape)[mask]


def _summary(r: Readings, truth: np.ndarray, trait: str, mask: np.ndarray) -> dict:
    return asdict(error_summary(getattr(r, trait)[mask].tolist(), _true(truth, mask).tolist()))


def compare(readings: list[Readings], branches: list[TestBranch],
            settings: ComparisonSettings = ComparisonSettings()) -> dict:
    """Paired errors of every reading (the scan first) and intervals of each model against the scan and the first model.

    Returns {"paired": {trait: cases}, "rows": [...], "differences": [...], "every_view_differences": [...]}:
    per row the ErrorSummary fields (MAE, MAPE, RMSE, bias) of both traits, the diameter's by class of the true
    diameter, each trait's Agreement with the truth (slope, intercept, r), and the mean CD-l1 x 1000 over all
    views; per difference the tree-bootstrap PairedDifference of absolute errors (negative: the first-named
    reads better); every_view_differences, each model against the first on every view the two measure, only
    where that is more views than every reading measures.
    """
    truth = {t: np.array([np.nan if getattr(b.truth, t) is None else getattr(b.truth, t) for b in branches])
             for t in COMPARED_TRAITS}
    trees = np.array([b.tree_id for b in branches])
    masks = {t: paired_mask(readings, truth[t], t) for t in COMPARED_TRAITS}
    # Where the scan measures none of the views (a scan too sparse for it), the models still compare.
    without_scan = [t for t in COMPARED_TRAITS if not masks[t].any() and len(readings) > 1
                    and not np.isfinite(getattr(readings[0], t)).any()]
    for t in without_scan:
        masks[t] = paired_mask(readings[1:], truth[t], t)
    size_class = diameter_class(truth["diameter_mm"], settings.size_edges_mm)[:, None]  # (B, 1), against (B, V)
    labels = class_labels(settings.size_edges_mm)
    rows = []
    for r in readings:
        row = {"name": r.name, "cd_l1_x1000": float(np.nanmean(r.cd_l1_x1000))}
        measured = {t: masks[t] & np.isfinite(getattr(r, t)) for t in COMPARED_TRAITS}  # the scan's: none there
        for t in COMPARED_TRAITS:
            row[t] = _summary(r, truth[t], t, measured[t])
        row["agreement"] = {t: asdict(agreement(getattr(r, t)[measured[t]], _true(truth[t], measured[t])))
                            for t in COMPARED_TRAITS}
        row["diameter_by_size"] = {label: _summary(r, truth["diameter_mm"], "diameter_mm",
                                                   measured["diameter_mm"] & (size_class == k))
                                   for k, label in enumerate(labels)}
        rows.append(row)
    pairs = [(r, readings[0]) for r in readings[1:]] + [(r, readings[1]) for r in readings[2:]]
    differences = []
    for a, b in pairs:
        entry = {"a": a.name, "b": b.name}
        for t in COMPARED_TRAITS:
            entry[t] = (_difference(a, b, truth[t], t, masks[t], trees, settings)
                        if not (t in without_scan and b is readings[0]) else None)
        differences.append(entry)
    # A sparse scan misses views that the models still read: there the models also pair among themselves.
    every_view_differences = []
    for a, b in ((r, readings[1]) for r in readings[2:]):
        both = {t: paired_mask([a, b], truth[t], t) for t in COMPARED_TRAITS}
        if any(both[t].sum() > masks[t].sum() for t in COMPARED_TRAITS):
            every_view_differences.append({"a": a.name, "b": b.name, **{
                t: _difference(a, b, truth[t], t, both[t], trees, settings) for t in COMPARED_TRAITS}})
    return {"paired": {t: int(m.sum()) for t, m in masks.items()}, "without_scan": without_scan, "rows": rows,
            "differences": differences, "every_view_differences": every_view_differences}


def _difference(a: Readings, b: Readings, truth: np.ndarray, trait: str, mask: np.ndarray, trees: np.ndarray,
                settings: ComparisonSettings) -> dict | None:
    """Tree-bootstrap PairedDifference of a's and b's absolute errors on the (B, V) mask, as a dict; None if empty."""
    if not mask.any():
        return None
    return asdict(tree_bootstrap_difference(
        np.abs(_errors(a, truth, trait, mask)), np.abs(_errors(b, truth, trait, mask)),
        np.broadcast_to(trees[:, None], mask.shape)[mask], settings.resamples, settings.seed))


def _cell(summary: dict, scale: float | None = None) -> str:
    if not summary["cases"]:
        return "-"
    ratio = f" ({summary['mae'] / scale:.2f}x)" if scale and np.isfinite(scale) else ""  # no scan reading: none
    return f"{summary['mae']:.2f}{ratio}, {summary['bias']:+.2f}"


def _fit_cell(fit: dict) -> str:
    return f"{fit['slope']:.2f}, {fit['r']:.2f}" if np.isfinite(fit["slope"]) else "-"


def _interval(difference: dict | None) -> str:
    if difference is None:
        return "-"
    d = PairedDifference(**difference)
    return f"{d.mean:+.2f} [{d.low:+.2f}, {d.high:+.2f}]"


def comparison_markdown(result: dict, title: str) -> str:
    """The comparison as Markdown: the paired error table, then the tree-bootstrap intervals."""
    rows = result["rows"]
    scan = {t: rows[0][t]["mae"] for t in COMPARED_TRAITS}
    labels = list(rows[0]["diameter_by_size"])
    lines = [f"# {title}", "",
             f"Paired on {result['paired']['diameter_mm']} views for diameter, {result['paired']['crotch_angle_deg']} "
             "for crotch angle. Cells: MAE (x the scan's), mean signed error; by size: MAE, bias (cases); "
             "slope, r: the least-squares slope of the reading on the true diameter (1: it follows the truth "
             "millimetre for millimetre), and their correlation."
             + "".join(f" The scan measures no {t.rsplit('_', 1)[0].replace('_', ' ')} of these views: the models "
                       "are paired among themselves." for t in result.get("without_scan", ())), "",
             "| reading | diameter (mm) | " + " | ".join(f"diameter, true {c}" for c in labels)
             + " | diameter slope, r | crotch angle (deg) | CD-l1 x 1000 |",
             "|---" * (len(labels) + 5) + "|"]
    for row in rows:
        by_size = [f"{_cell(s)} ({s['cases']})" if s["cases"] else "-" for s in row["diameter_by_size"].values()]
        fit = row["agreement"]["diameter_mm"]
        angle = _cell(row["crotch_angle_deg"], scan["crotch_angle_deg"])
        lines.append(f"| {row['name']} | {_cell(row['diameter_mm'], scan['diameter_mm'])} | " + " | ".join(by_size)
                     + f" | {_fit_cell(fit)} | {angle} | {row['cd_l1_x1000']:.2f} |")
    lines += ["", "Difference of absolute errors, a - b (negative: a reads closer to the truth), with its 95 % "
              "interval from resampling whole trees:", "",
              "| a - b | diameter (mm) | crotch angle (deg) |", "|---|---|---|"]
    for d in result["differences"]:
        lines.append(f"| {d['a']} - {d['b']} | {_interval(d['diameter_mm'])} | {_interval(d['crotch_angle_deg'])} |")
    if result.get("every_view_differences"):
        lines += ["", "The same among the models on every view both measure, the scan's or not (views):", "",
                  "| a - b | diameter (mm) | crotch angle (deg) |", "|---|---|---|"]
        for d in result["every_view_differences"]:
            cells = [f"{_interval(d[t])} ({d[t]['cases']})" if d[t] else "-" for t in COMPARED_TRAITS]
            lines.append(f"| {d['a']} - {d['b']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.compare_traits", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="a dataset folder (DESIGN 4.2)")
    parser.add_argument("--models", type=Path, nargs="+", required=True, help="exported ONNX models")
    parser.add_argument("--split", default="test", help=f"train, val, test or {ALL_SPLITS} (default test)")
    parser.add_argument("--trees", nargs="+", default=(), metavar="PATTERN",
                        help="read only trees whose id matches one of these shell patterns, e.g. 'tree_01[6-9]'")
    parser.add_argument("--min-diameter-mm", type=float, default=0.0, metavar="D",
                        help="read only branches whose true diameter is at least D mm, e.g. 25 for thick limbs, which "
                             "are rare (default 0: all)")
    parser.add_argument("--every", type=int, default=1, help="read every Nth of those branches (default 1: all)")
    parser.add_argument("--views", type=int, help="read the first V views of each branch (default: all)")
    parser.add_argument("--budget", default="full", help="report budget whose [traits] and [completion] sections "
                        "say how branches are measured (default full)")
    parser.add_argument("--out", type=Path, default=Path("reports") / "comparison", help="folder for the results")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime threads (default 1)")
    parser.add_argument("--workers", type=int, default=1, help="processes measuring traits (default 1)")
    args = parser.parse_args(argv)
    try:
        config = load_report_config(args.budget)
        if not (args.data / "manifest.json").is_file():
            raise ComparisonError(f"{args.data}: not a finished dataset (no manifest.json)")
        labels = [model_label(m) for m in args.models]
        for model, label in zip(args.models, labels):
            if not model.is_file():
                raise ComparisonError(f"{model}: no such model file")
            if label == SCAN or labels.count(label) > 1:
                raise ComparisonError(f"{model}: its name {label!r} is taken; give each model its own folder or stem")
        if args.every < 1:
            raise ComparisonError(f"--every must be at least 1, got {args.every}")
        branches = branches_at_least(test_branches(args.data, config.traits, args.split, tuple(args.trees)),
                                     args.min_diameter_mm)[::args.every]
        if not branches:
            raise ComparisonError(f"{args.data}: none of the branches read ({args.split} split) has a true diameter "
                                  f"of at least {args.min_diameter_mm:g} mm")
        available = len(branches[0].partial_paths)
        views = available if args.views is None else args.views
        if not 1 <= views <= available:
            raise ComparisonError(f"{args.data}: --views must be 1 to {available}, got {views}")
        for model in args.models:  # an unreadable model is refused before anything is measured
            BranchCompleter(model, threads=1)
    except (ComparisonError, ReportConfigError, RuntimeError, ModelCompatibilityError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    folder = args.out / "readings"
    readings = []
    for label, model in [(SCAN, None), *zip(labels, args.models)]:
        reading, reused = cached_readings(label, model, branches, views, config, folder, args.threads, args.workers)
        if reused:
            print(f"{label}: reusing {folder / (label + '.npz')}")
        readings.append(reading)
    angle_weight = config.completion.scan_first_angle_weight_for(config.completion.mirrors)
    readings += [scan_first_readings(readings[0], model, angle_weight) for model in readings[1:]]
    result = compare(readings, branches)
    trees = sorted({b.tree_id for b in branches})
    title = f"{args.data} {args.split}: {len(branches)} branches of {len(trees)} trees x {views} view(s)"
    result.update(title=title, command="python -m training.compare_traits " + " ".join(
        argv if argv is not None else sys.argv[1:]), models={label: str(m) for label, m in zip(labels, args.models)},
        trees=trees, settings=asdict(ComparisonSettings()))
    markdown = comparison_markdown(result, title)
    atomic_write_bytes(args.out / "comparison.md", markdown.encode())
    atomic_write_bytes(args.out / "comparison.json", json.dumps(result, indent=1).encode())
    print(markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
