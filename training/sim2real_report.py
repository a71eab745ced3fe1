"""The Sim2Real report: the paper's Table 2 on our data, in one command.

    python -m training.sim2real_report [--budget tiny|full|FILE.toml] [--out reports/NAME]

Builds the FB (tall-spindle) and NB (Nozeran) datasets when missing, trains (or resumes, or
reuses) one model per row, exports each to ONNX (the BUNDLED rows read the model the package
ships instead) and completes every view of every held-out FB test branch, and its x / y
mirrors, with the torch-free runtime, then measures the traits of
the raw, completed (the median over the mirrors) and ground-truth clouds (and, per model, the
scan with the completion filling what the scan cannot measure) and scores them, and the pruning
decisions they lead to, against the truth (real2sim.reference_traits). Every step keeps its
files under OUT, so a rerun continues.
"""

from __future__ import annotations

import argparse
import csv
import fnmatch
import io
import json
import subprocess
import sys
import time
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from onnx_export.runtime import MIRRORS, BranchCompleter, CompletionReading, default_model_path
from real2sim.atomic import atomic_write_bytes
from real2sim.cloud_units import median_point_spacing_m
from real2sim.dataset import TREE_RECORD, read_layout
from real2sim.io_points import read_points
from real2sim.progress import progress_bar
from real2sim.pruning import PruningRules, prune
from real2sim.qsm import read_qsm
from real2sim.reference_traits import reference_branch_traits
from real2sim.trait_metrics import ErrorSummary, cut_score, error_summary
from real2sim.traits import (BranchTraits, TraitOptions, measure_branch, median_traits, scan_diameter_if_thick,
                             scan_first, skeleton_diameter_reading, trunk_axis_from_centres,
                             with_skeleton_diameter)

BUDGET_FOLDER = Path(__file__).parent / "configs" / "report"
DEFAULT_OUT = Path("reports") / "quickstart"


class ReportConfigError(ValueError):
    """A report budget file that cannot be used; the message names the file and the problem."""


@dataclass(frozen=True)
class DataBudget:
    """How many trees of each generator, and how they are scanned."""

    fb_trees: int = 6
    nb_trees: int = 3
    views: int = 2
    preset: str = "orchard-tls"
    seed: int = 0
    workers: int = 1


@dataclass(frozen=True)
class ModelBudget:
    """Which training config every model row uses, and for how many stage-2 epochs."""

    config: str = "tiny"
    epochs: int = 3


@dataclass(frozen=True)
class ReportConfig:
    """A whole report budget: data, models, the characterizer's options and the pruning rules."""

    budget: str
    source: str
    data: DataBudget = field(default_factory=DataBudget)
    models: ModelBudget = field(default_factory=ModelBudget)
    traits: TraitOptions = field(default_factory=TraitOptions)
    pruning: PruningRules = field(default_factory=PruningRules)
    completion: CompletionReading = field(default_factory=CompletionReading)


@dataclass(frozen=True)
class Row:
    """One row of the table: how its clouds are made."""

    name: str
    cloud: str  # "partial", "complete", "model" or "scan-first" (the scan, a model's completion where it cannot)
    variant: str | None = None
    trained_on: str | None = None  # "fb" or "nb"; a model row trained on neither is BUNDLED
    completes: str | None = None  # scan-first: the model row whose measurements fill the scan's gaps

    @property
    def slug(self) -> str:
        return self.name.lower().replace(" ", "-").replace("(", "").replace(")", "")


BASELINE = Row("Baseline (raw partial)", "partial")
MODEL_ROWS = (
    Row("AdaPoinTr-NB", "model", "adapointr", "nb"),
    Row("AdaPoinTr-FB", "model", "adapointr", "fb"),
    Row("Joint-GS-FB", "model", "joint-gs", "fb"),
    Row("Joint-GSV-FB", "model", "joint-gsv", "fb"),
)
# The model the package ships (onnx_export.runtime.default_model_path; docs/onnx.md), trained before on other
# generated trees: the row a user's completion reads as, next to the rows the budget trains.
BUNDLED = Row("Bundled model", "model")
# Measured on validation (docs/training.md): at the `small` budget a completion measures the views its
# scan cannot about as well as the scan measures the others, but worse where the scan can.
SCAN_FIRST_ROWS = tuple(Row(f"{row.name}, scan first", "scan-first", completes=row.name)
                        for row in (*MODEL_ROWS, BUNDLED))
ROWS = (BASELINE, *MODEL_ROWS, BUNDLED, *SCAN_FIRST_ROWS, Row("Ground truth (complete)", "complete"))
ALL_SPLITS = "all"  # test_branches: every split of a dataset at once
GENERATORS = {"fb": "tall-spindle", "nb": "nozeran"}


def _section(cls, values: dict, name: str, source: str):
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ReportConfigError(f"{source}: [{name}] has unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    try:
        return cls(**values)
    except (TypeError, ValueError) as error:
        raise ReportConfigError(f"{source}: [{name}]: {error}") from None


def load_report_config(name_or_path: str | Path) -> ReportConfig:
    """A budget from training/configs/report/<name>.toml, or from a TOML file path."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = BUDGET_FOLDER / f"{name_or_path}.toml"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in BUDGET_FOLDER.glob("*.toml")))
        raise ReportConfigError(f"{name_or_path}: no such report budget (built-in: {known})")
    try:
        document = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise ReportConfigError(f"{path}: {error}") from None
    unknown = sorted(set(document) - {"budget", "data", "models", "traits", "pruning", "completion"})
    if unknown:
        raise ReportConfigError(f"{path}: unknown top-level key(s) {', '.join(unknown)}")
    return ReportConfig(
        budget=str(document.get("budget", path.stem)), source=str(path),
        data=_section(DataBudget, document.get("data", {}), "data", str(path)),
        models=_section(ModelBudget, document.get("models", {}), "models", str(path)),
        traits=_section(TraitOptions, document.get("traits", {}), "traits", str(path)),
        pruning=_section(PruningRules, document.get("pruning", {}), "pruning", str(path)),
        completion=_section(CompletionReading, document.get("completion", {}), "completion", str(path)))


# --------------------------------------------------------------------------- datasets and models

def ensure_dataset(kind: str, folder: Path, data: DataBudget) -> Path:
    """Build (or finish) the FB or NB dataset at folder with headless.generate in a subprocess; returns folder."""
    trees = data.fb_trees if kind == "fb" else data.nb_trees
    seed = data.seed if kind == "fb" else data.seed + 1  # NB trees must not share the FB trees' draws
    command = [sys.executable, "-m", "headless.generate", "--generator", GENERATORS[kind], "--trees", str(trees),
               "--views", str(data.views), "--preset", data.preset, "--seed", str(seed), "--out", str(folder),
               "--name", kind, "--workers", str(data.workers)]
    print(f"[report] {kind.upper()} dataset: {trees} trees, {data.views} views -> {folder}", flush=True)
    result = subprocess.run(command)
    if result.returncode != 0:
        raise RuntimeError(f"generating the {kind.upper()} dataset failed (exit {result.returncode}): {' '.join(command)}")
    return folder


def bundled_model() -> Path:
    """The .onnx file of the BUNDLED row; FileNotFoundError naming it when this install lacks it."""
    path = default_model_path()
    if not path.is_file():
        raise FileNotFoundError(f"{path}: the bundled model is missing, so the report's {BUNDLED.name!r} rows "
                                f"cannot be read (reinstall the package, or restore the file from the repository)")
    return path


def ensure_model(row: Row, data_folder: Path, run_folder: Path, models: ModelBudget) -> Path:
    """Train, resume or reuse a row's model and export its best checkpoint; returns the .onnx path."""
    from onnx_export.export import export_checkpoint
    from training.config import load_config
    from training.train import read_checkpoint, train

    last, best, onnx_path = run_folder / "last.pt", run_folder / "best.pt", run_folder / "model.onnx"
    done = last.is_file() and int(read_checkpoint(last)["epoch"]) >= models.epochs
    if not done:
        config = load_config(models.config, variant=row.variant)
        print(f"[report] training {row.name} ({models.config}, {row.variant}, {models.epochs} epochs) on "
              f"{data_folder.name}", flush=True)
        train(config, data_folder, run_folder, stage=2, resume_run=last.is_file(), epochs=models.epochs)
    if not onnx_path.is_file() or onnx_path.stat().st_mtime < best.stat().st_mtime:
        export_checkpoint(best, onnx_path, data=data_folder)
    return onnx_path


# --------------------------------------------------------------------------- test cases

@dataclass
class TestBranch:
    """One held-out branch: its views (branch-local frame), complete cloud, truth and trunk."""

    sample_id: str
    tree_id: str
    branch_id: int
    origin_m: np.ndarray
    partial_paths: list[Path]
    complete_path: Path
    trunk_centres_m: np.ndarray  # (T, 3) branch-local frame
    trunk_radii_m: np.ndarray
    truth: BranchTraits


def test_branches(dataset: Path, options: TraitOptions, split: str = "test",
                  tree_patterns: tuple[str, ...] = ()) -> list[TestBranch]:
    """Every branch of one split (test by default; "all": every split) of a dataset with its true traits.

    tree_patterns: shell-style patterns of tree ids (fnmatch); when given, only trees matching one are read.
    Branches come in manifest tree order, then branch order.
    """
    layout = read_layout(dataset)
    manifest = json.loads((dataset / "manifest.json").read_text())
    branches = []
    for tree in manifest["trees"]:
        tree_split = tree["split"]
        if split not in (tree_split, ALL_SPLITS):
            continue
        if tree_patterns and not any(fnmatch.fnmatchcase(tree["tree_id"], p) for p in tree_patterns):
            continue
        folder = dataset / "trees" / tree["tree_id"]
        record = json.loads((folder / TREE_RECORD).read_text())
        trunk = read_qsm(folder / "skeletal_spheres.csv")[0].trunk
        origins = {f"{tree['tree_id']}_b{b['branch_id']:03d}": b for b in record["branches"]}
        for sample_id in tree["samples"]:
            branch = origins[sample_id]
            origin = np.asarray(branch["origin_m"], dtype=np.float64)
            skeleton = np.load(layout.skeleton_path(tree_split, sample_id))
            trunk_local = trunk.centers_m - origin
            truth = reference_branch_traits(skeleton["centers"], skeleton["radii"], trunk_local, trunk.radii_m, options)
            branches.append(TestBranch(
                sample_id, tree["tree_id"], int(branch["branch_id"]), origin,
                [layout.partial_path(tree_split, sample_id, v) for v in range(manifest["views"])],
                layout.complete_path(tree_split, sample_id), trunk_local, trunk.radii_m, truth))
    if not branches:
        why = (f" of trees {', '.join(tree_patterns)}" if tree_patterns else f" (too few trees for a {split} tree?)")
        raise RuntimeError(f"{dataset}: the {split} split holds no branches{why}")
    return branches


def chamfer_l1_x1000(cloud_m: np.ndarray, complete_m: np.ndarray) -> float:
    """CD-l1 x 1000 (mm) between a cloud (N, 3) and the complete cloud (M, 3), metres in."""
    import torch

    from training.ops import chamfer_distance

    a = torch.as_tensor(np.asarray(cloud_m, dtype=np.float32))[None]
    b = torch.as_tensor(np.asarray(complete_m, dtype=np.float32))[None]
    return 1000.0 * float(chamfer_distance(a, b, norm="l1")[0])


@dataclass
class Measurement:
    """One row's measurement of one view of one test branch."""

    row: str
    branch: TestBranch
    view: int
    traits: BranchTraits
    cd_l1_x1000: float
    cloud_m: np.ndarray


def row_clouds(row: Row, branches: list[TestBranch], view: int, completer=None,
               mirror: tuple[int, int] = MIRRORS[0]) -> tuple[list[np.ndarray], list | None]:
    """The clouds (branch-local metres) a row measures for one view of every test branch, and its completions.

    completer: the model row's onnx_export.runtime.BranchCompleter; its completions
    (BranchCompletion, else None) are of the partials under mirror (one of MIRRORS).
    """
    if row.cloud == "complete":
        return [read_points(b.complete_path) for b in branches], None
    partials = [read_points(b.partial_paths[view]) for b in branches]
    if row.cloud == "partial":
        return partials, None
    completions = completer.complete_many(partials, mirror=mirror)
    return [c.dense for c in completions], completions


def skeleton_diameters_mm(completer: BranchCompleter, completions: list, branches: list[TestBranch],
                          reading: CompletionReading) -> list[tuple[float | None, bool]]:
    """Each completion's real2sim.traits.skeleton_diameter_reading: its diameter (None where it reads none) and
    whether it is the radius head's estimates alone; all (None, False) unless the reading asks for them and
    the model's skeleton radii are the scan's circles."""
    if not (reading.diameter_from_skeleton and completer.skeleton_radii_from_scan):
        return [(None, False)] * len(branches)
    trunks = [trunk_axis_from_centres(b.trunk_centres_m, b.trunk_radii_m) for b in branches]
    return [skeleton_diameter_reading(c.skeleton, c.skeleton_radii, trunk, reading.skeleton_diameter_window_m,
                                      c.skeleton_radius_reach) for c, trunk in zip(completions, trunks)]


def _traits_of(job: tuple) -> BranchTraits:
    cloud, trunk_centres, trunk_radii, options = job
    return measure_branch(cloud, trunk_axis_m=trunk_centres, trunk_radii_m=trunk_radii, junction_m=np.zeros(3),
                          options=options)


def measure_row(row: Row, branches: list[TestBranch], views: int, onnx_path: Path | None, options: TraitOptions,
                threads: int, workers: int = 1, reading: CompletionReading = CompletionReading(),
                scan: list[Measurement] | None = None) -> list[Measurement]:
    """Measure every view of every test branch for one row; traits in workers processes, CD in this one.

    A model row's traits are the median over its completions of reading.mirrors mirrors of each
    partial (real2sim.traits.median_traits), the diameter the median of their skeletons' where
    reading.diameter_from_skeleton and the model fits the scan's circles (skeleton_diameters_mm), else
    the partial's where that median reads at least
    reading.scan_diameter_from_mm: from scan (BASELINE's measurements of the same views) when
    given, else the partials are measured here; none from a partial too sparse
    (reading.without_diameter_if_sparse). Its cloud and CD are the identity mirror's.
    """
    from concurrent.futures import ProcessPoolExecutor
    import multiprocessing

    completer = BranchCompleter(onnx_path, threads=threads) if row.cloud == "model" else None
    mirrors = MIRRORS[:reading.mirrors] if completer is not None else MIRRORS[:1]
    thick_from_scan = completer is not None and reading.scan_diameter_from_mm > 0
    scan_by_view = None if scan is None else {(m.branch.sample_id, m.view): m.traits for m in scan}
    measurements = []
    bar = progress_bar(views * len(branches) * (len(mirrors) + (thick_from_scan and scan is None)),
                       f"measure {row.name}", unit="cloud")
    # spawn, not fork: this process may hold torch's and onnxruntime's threads.
    pool = (ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) if workers > 1 else None)

    def traits_of(clouds_m: list[np.ndarray]) -> list[BranchTraits]:
        jobs = [(cloud, b.trunk_centres_m, b.trunk_radii_m, options) for b, cloud in zip(branches, clouds_m)]
        measured = list(pool.map(_traits_of, jobs) if pool is not None else map(_traits_of, jobs))
        bar.update(len(branches))
        return measured

    try:
        for view in range(views):
            readings, skeleton_readings, clouds = [], [], None
            for mirror in mirrors:
                mirrored, completions = row_clouds(row, branches, view, completer, mirror)
                if clouds is None:  # the unmirrored clouds: the row's cloud and CD
                    clouds = mirrored
                readings.append(traits_of(mirrored))
                if completions is not None:
                    skeleton_readings.append(skeleton_diameters_mm(completer, completions, branches, reading))
            of_scans = (None if not thick_from_scan else
                        traits_of(row_clouds(BASELINE, branches, view)[0]) if scan_by_view is None else
                        [scan_by_view[(b.sample_id, view)] for b in branches])
            for index, (branch, cloud) in enumerate(zip(branches, clouds)):
                branch_traits = (median_traits([of_mirror[index] for of_mirror in readings], "mirrored completions")
                                 if len(readings) > 1 else readings[0][index])
                if skeleton_readings:
                    of_branch = [of_mirror[index] for of_mirror in skeleton_readings]
                    branch_traits = with_skeleton_diameter(
                        branch_traits, [d for d, _ in of_branch], "mirrored completions",
                        sum(estimate for _, estimate in of_branch))
                if completer is not None:
                    spacing_mm = 1000.0 * median_point_spacing_m(read_points(branch.partial_paths[view]))
                    branch_traits = reading.without_diameter_if_sparse(branch_traits, spacing_mm)
                if of_scans is not None:
                    branch_traits = scan_diameter_if_thick(branch_traits, lambda: of_scans[index],
                                                           reading.scan_diameter_from_mm)
                cd = 0.0 if row.cloud == "complete" else chamfer_l1_x1000(cloud, read_points(branch.complete_path))
                measurements.append(Measurement(row.name, branch, view, branch_traits, cd, cloud))
    finally:
        if pool is not None:
            pool.shutdown()
        bar.close()
    return measurements


def scan_first_measurements(row: Row, scan: list[Measurement], completed: list[Measurement],
                            completion_angle_weight: float) -> list[Measurement]:
    """Per view of each branch, real2sim.traits.scan_first: the scan's traits with the completion's where the scan
    cannot measure one, the completion's diameter where its skeleton gave it, and the crotch angle weighted
    completion_angle_weight to the completion's where both read one.

    The row's cloud and CD are those of the cloud its diameter came from.
    """
    by_view = {(m.branch.sample_id, m.view): m for m in completed}
    measurements = []
    for from_scan in scan:
        from_completion = by_view[(from_scan.branch.sample_id, from_scan.view)]
        traits = scan_first(from_scan.traits, lambda: from_completion.traits, completion_angle_weight)
        source = from_completion if "diameter_mm" in traits.filled_from else from_scan
        measurements.append(Measurement(row.name, from_scan.branch, from_scan.view, traits, source.cd_l1_x1000,
                                        source.cloud_m))
    return measurements


def measure_rows(rows, branches: list[TestBranch], views: int, onnx_paths: dict, options: TraitOptions, threads: int,
                 workers: int = 1, reading: CompletionReading = CompletionReading()) -> dict[str, list[Measurement]]:
    """Each row's measurements by name, in order; scan-first rows are derived from BASELINE and their model row.

    A model row after BASELINE takes the diameters its reading asks of the scan from BASELINE's measurements.
    """
    measurements = {}
    for row in rows:
        measurements[row.name] = (
            scan_first_measurements(row, measurements[BASELINE.name], measurements[row.completes],
                                    reading.scan_first_angle_weight_for(reading.mirrors))
            if row.cloud == "scan-first" else
            measure_row(row, branches, views, onnx_paths.get(row.name), options, threads, workers, reading,
                        measurements.get(BASELINE.name)))
    return measurements


# --------------------------------------------------------------------------- scoring

def decisions_by_tree(items: list[tuple[str, object, BranchTraits]], rules: PruningRules) -> dict:
    """{tree_id: {branch_id: PruningDecision}} from (tree_id, branch_id, traits) items."""
    trees: dict[str, list] = {}
    for tree_id, branch_id, traits in items:
        trees.setdefault(tree_id, []).append((branch_id, traits))
    return {tree_id: {d.branch_id: d for d in prune(items_of_tree, rules)} for tree_id, items_of_tree in trees.items()}


def true_decisions(branches: list[TestBranch], rules: PruningRules) -> dict:
    """The pruning decisions the true traits give, {tree_id: {branch_id: decision}}."""
    return decisions_by_tree([(b.tree_id, b.branch_id, b.truth) for b in branches], rules)


def row_decisions(measurements: list[Measurement], views: int, rules: PruningRules) -> list[dict]:
    """Per view, the decisions a row's measurements give, {tree_id: {branch_id: decision}}."""
    return [decisions_by_tree([(m.branch.tree_id, m.branch.branch_id, m.traits) for m in measurements if m.view == v],
                              rules) for v in range(views)]


def _cuts(decisions: dict) -> list[set]:
    return [{b for b, d in tree.items() if d.action == "cut"} for _, tree in sorted(decisions.items())]


@dataclass(frozen=True)
class RowScore:
    """The table's numbers for one row."""

    row: str
    diameter_mm: ErrorSummary
    crotch_angle_deg: ErrorSummary
    cd_l1_x1000: float
    cut_precision: float
    cut_recall: float
    cuts_predicted: int
    cuts_true: int


def score_row(row: Row, measurements: list[Measurement], truth_decisions: dict, views: int,
              rules: PruningRules) -> RowScore:
    """Trait errors, mean CD and cut precision / recall (pooled over views and trees) of one row."""
    diameter = error_summary([m.traits.diameter_mm for m in measurements],
                             [m.branch.truth.diameter_mm for m in measurements])
    angle = error_summary([m.traits.crotch_angle_deg for m in measurements],
                          [m.branch.truth.crotch_angle_deg for m in measurements])
    predicted, actual = [], []
    for per_view in row_decisions(measurements, views, rules):
        predicted += _cuts(per_view)
        actual += _cuts({t: truth_decisions[t] for t in per_view})
    cuts = cut_score(predicted, actual)
    return RowScore(row.name, diameter, angle, float(np.mean([m.cd_l1_x1000 for m in measurements])),
                    cuts.precision, cuts.recall, cuts.predicted, cuts.actual)


# --------------------------------------------------------------------------- outputs

SUMMARY_COLUMNS = ("row", "cases", "diameter_measured_percent", "diameter_mae_mm", "diameter_mape_percent",
                   "diameter_rmse_mm", "angle_measured_percent", "angle_mae_deg", "angle_mape_percent", "angle_rmse_deg",
                   "cd_l1_x1000", "cut_precision", "cut_recall", "cuts_predicted", "cuts_true")


def summary_row(score: RowScore) -> dict:
    d, a = score.diameter_mm, score.crotch_angle_deg
    return {"row": score.row, "cases": d.cases, "diameter_measured_percent": 100 * d.measured_fraction,
            "diameter_mae_mm": d.mae, "diameter_mape_percent": d.mape_percent, "diameter_rmse_mm": d.rmse,
            "angle_measured_percent": 100 * a.measured_fraction, "angle_mae_deg": a.mae,
            "angle_mape_percent": a.mape_percent, "angle_rmse_deg": a.rmse, "cd_l1_x1000": score.cd_l1_x1000,
            "cut_precision": score.cut_precision, "cut_recall": score.cut_recall,
            "cuts_predicted": score.cuts_predicted, "cuts_true": score.cuts_true}


def _csv_bytes(rows: list[dict], columns) -> bytes:
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(columns), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if v is None else (f"{v:.4f}" if isinstance(v, float) else v)) for k, v in row.items()})
    return text.getvalue().encode()


BRANCH_COLUMNS = ("row", "tree_id", "branch_id", "view", "diameter_mm", "true_diameter_mm", "crotch_angle_deg",
                  "true_crotch_angle_deg", "length_cm", "true_length_cm", "cd_l1_x1000", "decision", "true_decision",
                  "notes")


def branch_rows(measurements: list[Measurement], decisions: list[dict], truth_decisions: dict) -> list[dict]:
    rows = []
    for m in measurements:
        b = m.branch
        rows.append({"row": m.row, "tree_id": b.tree_id, "branch_id": b.branch_id, "view": m.view,
                     "diameter_mm": m.traits.diameter_mm, "true_diameter_mm": b.truth.diameter_mm,
                     "crotch_angle_deg": m.traits.crotch_angle_deg, "true_crotch_angle_deg": b.truth.crotch_angle_deg,
                     "length_cm": m.traits.length_cm, "true_length_cm": b.truth.length_cm,
                     "cd_l1_x1000": m.cd_l1_x1000, "decision": decisions[m.view][b.tree_id][b.branch_id].action,
                     "true_decision": truth_decisions[b.tree_id][b.branch_id].action,
                     "notes": m.traits.row()["notes"]})
    return rows


def _number(value: float, digits: int = 2) -> str:
    return "n/a" if not np.isfinite(value) else f"{value:.{digits}f}"


def markdown_table(scores: list[RowScore]) -> str:
    """The Table-2-style markdown table of the rows."""
    head = ("| row | diameter MAE (mm) | MAPE (%) | RMSE (mm) | angle MAE (deg) | MAPE (%) | RMSE (deg) | "
            "CD-l1 x 1000 | cut precision | cut recall | measured (diam / angle) |")
    lines = [head, "|" + "---|" * 11]
    for s in scores:
        d, a = s.diameter_mm, s.crotch_angle_deg
        lines.append(f"| {s.row} | {_number(d.mae)} | {_number(d.mape_percent, 1)} | {_number(d.rmse)} | "
                     f"{_number(a.mae)} | {_number(a.mape_percent, 1)} | {_number(a.rmse)} | {_number(s.cd_l1_x1000)} | "
                     f"{_number(s.cut_precision)} ({s.cuts_predicted} cut) | {_number(s.cut_recall)} ({s.cuts_true} true) | "
                     f"{d.measured}/{d.cases} / {a.measured}/{a.cases} |")
    return "\n".join(lines)


def _reading_line(reading: CompletionReading) -> str:
    line = ("A model row measures the completion of each partial." if reading.mirrors == 1 else
            f"A model row's traits are, per trait, the median over the completions of the partial and of its first "
            f"{reading.mirrors - 1} x/y mirror(s) (each mirrored back); its CD is the unmirrored completion's.")
    if reading.diameter_from_skeleton:
        near, far = (100 * d for d in reading.skeleton_diameter_window_m)
        line += (f" For a model whose skeleton radii are the scan's circles (exported with skeleton_scan_circle), "
                 f"its diameter is twice the median radius of its skeleton centres {near:g}-{far:g} cm beyond the "
                 "trunk's surface, the median over the same completions.")
    if reading.scan_diameter_from_mm > 0:
        line += (f" Where a diameter read from the completed cloud is {reading.scan_diameter_from_mm:g} mm or more, "
                 "the partial's own diameter is used.")
    return line


def report_markdown(config: ReportConfig, scores: list[RowScore], branches: list[TestBranch], figures: dict[str, str],
                    command: str, seconds: float) -> str:
    trees = sorted({b.tree_id for b in branches})
    figure_lines = "\n".join(f"![{title}]({path})" for title, path in figures.items())
    return f"""# Sim2Real report ({config.budget} budget)

Command: `{command}` ({seconds / 60:.1f} min). Budget file: `{config.source}`.

Test set: {len(branches)} branches of {len(trees)} held-out FB tree(s) ({', '.join(trees)}), {config.data.views} views each,
split by tree; models use training config `{config.models.config}` for {config.models.epochs} stage-2 epochs, but for
the "{BUNDLED.name}" rows: the model the package ships, trained before on other generated trees (docs/onnx.md).
Trees: {config.data.fb_trees} FB (tall-spindle), {config.data.nb_trees} NB (Nozeran model); preset {config.data.preset}.

{markdown_table(scores)}

How to read it:
- Truth is the ground truth of the simulated tree (real2sim.reference_traits): the diameter where the true
  skeleton leaves the trunk surface, the crotch angle of its first part against the local trunk line.
- Every row is measured by the same characterizer (real2sim.traits, diameter method
  `{config.traits.diameter_method}`, radii above {config.traits.max_trunk_radius_fraction} x the trunk radius
  rejected), with the built trunk axis and the junction (the branch frame's origin) given to all rows alike, and its
  own estimated skeleton (a joint model's predicted skeleton is used only for the diameter, below).
- MAE, MAPE and RMSE are over the cases where the trait could be measured (the last column says how many);
  CD-l1 x 1000 is in mm against the complete cloud; cut precision / recall pool every view of every test tree
  (a precision or recall with no cut to count is shown as 0).
- {_reading_line(config.completion)}
- A "scan first" row measures the raw scan and takes a trait from that model's completion only where the scan
  cannot measure it; its CD is that of the cloud its diameter came from.
- The ground-truth row is the characterizer's own floor.

{figure_lines}
"""


def run_report(config: ReportConfig, out: Path, fb_data: Path | None = None, nb_data: Path | None = None,
               threads: int = 1, command: str = "") -> list[RowScore]:
    """The whole report into out (see the module docstring); returns the table's rows."""
    start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    data = {"fb": fb_data or ensure_dataset("fb", out / "data" / "fb", config.data),
            "nb": nb_data or ensure_dataset("nb", out / "data" / "nb", config.data)}
    models = {row.name: ensure_model(row, data[row.trained_on], out / "models" / row.slug, config.models)
              for row in ROWS if row.cloud == "model" and row.trained_on}
    models[BUNDLED.name] = bundled_model()
    branches = test_branches(data["fb"], config.traits)
    views = len(branches[0].partial_paths)
    truth = true_decisions(branches, config.pruning)
    measurements = measure_rows(ROWS, branches, views, models, config.traits, threads, config.data.workers,
                                config.completion)
    scores = [score_row(row, measurements[row.name], truth, views, config.pruning) for row in ROWS]
    decisions = {row.name: row_decisions(measurements[row.name], views, config.pruning) for row in ROWS}

    from training.report_figures import error_histograms, pruning_map, trait_scatter

    figures_dir = out / "figures"
    # The histograms overlay every row; the scan-first rows repeat the baseline's errors where it measures.
    own_clouds = {row.name: measurements[row.name] for row in ROWS if row.cloud != "scan-first"}
    figures = {
        "diameter, predicted vs true": trait_scatter(measurements, "diameter_mm", "diameter (mm)", figures_dir),
        "crotch angle, predicted vs true": trait_scatter(measurements, "crotch_angle_deg", "crotch angle (deg)",
                                                         figures_dir),
        "diameter errors": error_histograms(own_clouds, "diameter_mm", "diameter error (mm)", figures_dir),
        "crotch angle errors": error_histograms(own_clouds, "crotch_angle_deg", "crotch angle error (deg)",
                                                figures_dir),
        # The scan, the paper's model, and the bundled model read as a user reads it (scan first).
        "pruning map": pruning_map(branches, measurements, decisions, truth, figures_dir,
                                   rows=(BASELINE.name, MODEL_ROWS[-1].name, SCAN_FIRST_ROWS[-1].name)),
    }
    figures = {title: str(path.relative_to(out)) for title, path in figures.items()}
    all_rows = [r for row in ROWS for r in branch_rows(measurements[row.name], decisions[row.name], truth)]
    atomic_write_bytes(out / "branches.csv", _csv_bytes(all_rows, BRANCH_COLUMNS))
    atomic_write_bytes(out / "summary.csv", _csv_bytes([summary_row(s) for s in scores], SUMMARY_COLUMNS))
    atomic_write_bytes(out / "summary.json", json.dumps(
        {"budget": asdict(config), "rows": [summary_row(s) for s in scores]}, indent=1, default=str).encode())
    markdown = report_markdown(config, scores, branches, figures, command, time.perf_counter() - start)
    atomic_write_bytes(out / "report.md", markdown.encode())
    return scores


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.sim2real_report", description=__doc__.split("\n\n")[0])
    parser.add_argument("--budget", default="tiny", help="tiny (minutes), full, or a budget .toml (default tiny)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"report folder (default {DEFAULT_OUT})")
    parser.add_argument("--fb-data", type=Path, help="use this FB dataset instead of building one under OUT/data")
    parser.add_argument("--nb-data", type=Path, help="use this NB dataset instead of building one under OUT/data")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime threads for completion (default 1)")
    args = parser.parse_args(argv)
    try:
        config = load_report_config(args.budget)
        for given in (args.fb_data, args.nb_data):
            if given is not None and not (given / "manifest.json").is_file():
                raise ReportConfigError(f"{given}: not a finished dataset (no manifest.json)")
        bundled_model()  # before hours of training, not after
    except (ReportConfigError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    from training.config import ConfigError
    from training.train import CheckpointError

    command = "python -m training.sim2real_report " + " ".join(argv if argv is not None else sys.argv[1:])
    try:
        scores = run_report(config, args.out, args.fb_data, args.nb_data, args.threads, command.strip())
    except (ConfigError, CheckpointError) as error:  # e.g. a model resumed under a changed model config
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(markdown_table(scores))
    print(f"\n[report] {args.out / 'report.md'} (figures in {args.out / 'figures'}, tables summary.csv and branches.csv)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
