"""End to end: the Sim2Real report on the tiny budget (generate FB + NB, train, export, complete, measure)."""

from __future__ import annotations

import csv
import math
import os

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("onnxruntime")
pytest.importorskip("matplotlib")

from real2sim.traits import measure_branch  # noqa: E402
from training.sim2real_report import ROWS, SUMMARY_COLUMNS, ReportConfigError, load_report_config, main  # noqa: E402

# The `report` fixture (tests/training/conftest.py) runs the tiny report once per session.


def _summary(out):
    return {r["row"]: r for r in csv.DictReader((out / "summary.csv").open())}


def test_every_row_and_column_is_there_with_finite_numbers(report):
    summary = _summary(report)
    assert list(summary) == [row.name for row in ROWS]
    for name, row in summary.items():
        assert list(row) == list(SUMMARY_COLUMNS)
        for column, value in row.items():
            if column != "row":
                assert value != "" and math.isfinite(float(value)), (name, column, value)
    markdown = (report / "report.md").read_text()
    assert all(row.name in markdown for row in ROWS) and "CD-l1 x 1000" in markdown


def test_the_bundled_rows_read_the_shipped_model_and_its_diameters_beat_the_scans(report):
    """The tiny budget's own models prove the loop; the shipped model, trained on other trees, reads better."""
    from training.sim2real_report import BASELINE, BUNDLED

    summary = _summary(report)
    assert not (report / "models" / BUNDLED.slug).exists()  # nothing trained for it
    scan, bundled = summary[BASELINE.name], summary[f"{BUNDLED.name}, scan first"]
    assert float(bundled["diameter_mae_mm"]) < 0.6 * float(scan["diameter_mae_mm"])  # measured 1.58 against 3.50
    assert float(bundled["cut_recall"]) >= float(scan["cut_recall"])  # 0.50 against 0.25


def test_the_ground_truth_row_is_the_characterizers_floor(report):
    truth = _summary(report)["Ground truth (complete)"]
    assert float(truth["diameter_mae_mm"]) <= 0.5
    assert float(truth["angle_mae_deg"]) <= 2.0
    assert float(truth["diameter_measured_percent"]) >= 90 and float(truth["cd_l1_x1000"]) == 0.0
    # Every true cut is found on the complete clouds (the rules read the same traits).
    assert float(truth["cut_recall"]) >= 0.5
    baseline = _summary(report)["Baseline (raw partial)"]
    assert float(baseline["cd_l1_x1000"]) > 0.0


def test_figures_are_pngs_with_content(report):
    import matplotlib.image as mpimg

    for name in ("diameter_mm_scatter", "crotch_angle_deg_scatter", "diameter_mm_errors", "crotch_angle_deg_errors",
                 "pruning_map"):
        image = mpimg.imread(report / "figures" / f"{name}.png")
        assert image.shape[0] > 200 and image.shape[1] > 200
        assert float(np.std(image[..., :3])) > 0.02, name  # not a blank canvas
        assert f"figures/{name}.png" in (report / "report.md").read_text()


def test_per_branch_table_matches_the_summary(report):
    rows = list(csv.DictReader((report / "branches.csv").open()))
    summary = _summary(report)
    for name, row in summary.items():
        mine = [r for r in rows if r["row"] == name]
        assert len(mine) == int(row["cases"])
        errors = [abs(float(r["diameter_mm"]) - float(r["true_diameter_mm"])) for r in mine if r["diameter_mm"]]
        assert np.mean(errors) == pytest.approx(float(row["diameter_mae_mm"]), abs=1e-3)
        assert {r["decision"] for r in mine} <= {"keep", "cut", "shorten"}


def test_scan_first_rows_keep_the_scan_and_fill_in_from_their_model(report):
    from onnx_export.runtime import CompletionReading
    from training.sim2real_report import BASELINE, SCAN_FIRST_ROWS

    rows = list(csv.DictReader((report / "branches.csv").open()))
    by_row = {}
    for r in rows:
        by_row.setdefault(r["row"], {})[(r["tree_id"], r["branch_id"], r["view"])] = r
    scan = by_row[BASELINE.name]
    summary = _summary(report)
    for row in SCAN_FIRST_ROWS:
        mine, model = by_row[row.name], by_row[row.completes]
        assert set(mine) == set(scan) == set(model)
        for case, measured in mine.items():
            for trait in ("diameter_mm", "crotch_angle_deg", "length_cm"):
                expected = scan[case][trait] or model[case][trait]  # "" where unmeasured
                if trait == "diameter_mm" and "skeleton radius" in model[case]["notes"]:
                    expected = model[case][trait]  # a skeleton's diameter reads closer than a scan's
                if trait == "crotch_angle_deg" and scan[case][trait] and model[case][trait]:
                    weight = CompletionReading().scan_first_angle_weight  # the budget's: the default
                    mean = (1 - weight) * float(scan[case][trait]) + weight * float(model[case][trait])
                    assert float(measured[trait]) == pytest.approx(mean, abs=1e-3), (row.name, case)
                    continue
                assert measured[trait] == expected, (row.name, case, trait)
        for trait in ("diameter", "angle"):
            assert float(summary[row.name][f"{trait}_measured_percent"]) >= max(
                float(summary[name][f"{trait}_measured_percent"]) for name in (BASELINE.name, row.completes))


def test_a_rerun_reuses_data_and_models(report, capfd):
    """Datasets and models are kept: a second run rebuilds no tree and retrains no model."""
    from training.sim2real_report import ensure_dataset, ensure_model

    config = load_report_config("tiny")
    checkpoints = sorted((report / "models").glob("*/last.pt"))
    assert len(checkpoints) == 4
    stamps = [p.stat().st_mtime_ns for p in checkpoints + [p.with_name("model.onnx") for p in checkpoints]]
    for kind in ("fb", "nb"):
        ensure_dataset(kind, report / "data" / kind, config.data)
        assert "(0 built" in capfd.readouterr().out
    for row in ROWS:
        if row.cloud == "model" and row.trained_on:  # the bundled row trains nothing
            ensure_model(row, report / "data" / row.trained_on, report / "models" / row.slug, config.models)
    assert [p.stat().st_mtime_ns for p in checkpoints + [p.with_name("model.onnx") for p in checkpoints]] == stamps


def test_a_missing_bundled_model_is_refused_before_anything_is_built(tmp_path, capsys, monkeypatch):
    import training.sim2real_report as report_module

    monkeypatch.setattr(report_module, "default_model_path", lambda: tmp_path / "gone.onnx")
    assert main(["--out", str(tmp_path / "out")]) == 1
    assert f"{tmp_path / 'gone.onnx'}: the bundled model is missing" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_bad_budget_files_and_datasets_are_refused(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[data]\nfb_tree = 3\n")
    with pytest.raises(ReportConfigError, match=r"bad\.toml: \[data\] has unknown key\(s\) fb_tree"):
        load_report_config(bad)
    bad.write_text("[completion]\nmirrors = 5\n")
    with pytest.raises(ReportConfigError, match=r"bad\.toml: \[completion\]: mirrors must be 1 to 4, got 5"):
        load_report_config(bad)
    bad.write_text("[completion]\nskeleton_diameter_window_m = [0.11, 0.01]\n")
    with pytest.raises(ReportConfigError, match=r"bad\.toml: \[completion\]: skeleton_diameter_window_m must be two "
                                                 r"distances"):
        load_report_config(bad)
    bad.write_text("[completion]\nscan_diameter_from_mm = -15.0\n")
    with pytest.raises(ReportConfigError, match=r"bad\.toml: \[completion\]: scan_diameter_from_mm must be 0 "
                                                 r"\(never\) or more, got -15\.0"):
        load_report_config(bad)
    assert main(["--budget", "nonesuch"]) == 1
    assert "no such report budget" in capsys.readouterr().err
    assert main(["--budget", "tiny", "--fb-data", str(tmp_path)]) == 1
    assert "no manifest.json" in capsys.readouterr().err


def test_branches_of_any_split_come_from_that_splits_trees(report):
    """Choices are made on val, results reported on test: the two splits' branches never share a tree."""
    import json

    from training.sim2real_report import test_branches

    dataset = report / "data" / "fb"
    manifest = json.loads((dataset / "manifest.json").read_text())
    trees_of = {s: {t["tree_id"] for t in manifest["trees"] if t["split"] == s} for s in ("val", "test")}
    options = load_report_config("tiny").traits
    by_split = {s: test_branches(dataset, options, s) for s in ("val", "test")}
    for split, branches in by_split.items():
        assert branches and {b.tree_id for b in branches} <= trees_of[split]
        assert all(f"/{split}/" in str(b.complete_path) and b.truth.diameter_mm > 0 for b in branches)
    assert not {b.tree_id for b in by_split["val"]} & {b.tree_id for b in by_split["test"]}
    with pytest.raises(RuntimeError, match="the nonesuch split holds no branches"):
        test_branches(dataset, options, "nonesuch")


def test_a_model_resumed_under_a_changed_config_is_refused(report, tmp_path, capsys):
    """A longer budget resumes the report's models; a model config changed since they trained is an error."""
    from training.config import resolve_config_path
    from training.sim2real_report import BUDGET_FOLDER

    changed = tmp_path / "tiny_changed.toml"
    changed.write_text(resolve_config_path("tiny").read_text().replace("lr = 1e-3", "lr = 2e-3"))
    budget = tmp_path / "longer.toml"
    budget.write_text((BUDGET_FOLDER / "tiny.toml").read_text()
                      .replace('config = "tiny"', f'config = "{changed}"').replace("epochs = 3", "epochs = 4"))
    stamps = [p.stat().st_mtime_ns for p in sorted((report / "models").glob("*/last.pt"))]
    assert main(["--budget", str(budget), "--out", str(report)]) == 1
    error = capsys.readouterr().err
    assert "last.pt" in error and "train.lr: run 0.001, given 0.002" in error
    assert [p.stat().st_mtime_ns for p in sorted((report / "models").glob("*/last.pt"))] == stamps


def test_a_model_rows_traits_are_the_median_over_its_mirrored_completions(report):
    from onnx_export.runtime import MIRRORS, BranchCompleter
    from real2sim.io_points import read_points
    from training.sim2real_report import MODEL_ROWS, chamfer_l1_x1000, test_branches

    config = load_report_config("tiny")
    assert config.completion.mirrors == len(MIRRORS)
    row = MODEL_ROWS[-1]
    completer = BranchCompleter(report / "models" / row.slug / "model.onnx", threads=1)
    branches = test_branches(report / "data" / "fb", config.traits)
    table = {(r["tree_id"], r["branch_id"], r["view"]): r
             for r in csv.DictReader((report / "branches.csv").open()) if r["row"] == row.name}
    # The tiny budget's models train without the scan's circles: their skeleton radii read no diameter.
    assert completer.has_skeleton and not completer.skeleton_radii_from_scan
    spread = []
    for branch in branches[:3]:
        partial = read_points(branch.partial_paths[0])
        readings = [measure_branch(c.dense, trunk_axis_m=branch.trunk_centres_m, trunk_radii_m=branch.trunk_radii_m,
                                   junction_m=np.zeros(3), options=config.traits)
                    for c in completer.complete_mirrored(partial)]
        of_scan = measure_branch(partial, trunk_axis_m=branch.trunk_centres_m, trunk_radii_m=branch.trunk_radii_m,
                                 junction_m=np.zeros(3), options=config.traits).diameter_mm
        reported = table[(branch.tree_id, str(branch.branch_id), "0")]
        for trait in ("diameter_mm", "crotch_angle_deg"):
            values = [getattr(r, trait) for r in readings if getattr(r, trait) is not None]
            expected = float(np.median(values)) if values else None
            if (trait == "diameter_mm" and expected is not None and of_scan is not None
                    and expected >= config.completion.scan_diameter_from_mm):
                expected = of_scan  # read thick: the scan's diameter
            if expected is not None:  # branches.csv keeps 4 decimals
                assert float(reported[trait]) == pytest.approx(expected, abs=1e-3)
            else:
                assert reported[trait] == ""
            spread.append(np.ptp(values) if values else 0.0)
        # the CD is the unmirrored completion's
        cd = chamfer_l1_x1000(completer.complete(partial).dense, read_points(branch.complete_path))
        assert float(reported["cd_l1_x1000"]) == pytest.approx(cd, abs=1e-3)
    assert max(spread) > 0  # the mirrors do read differently: the median is not one of them repeated


def test_a_model_with_the_scans_circles_reads_its_diameter_from_its_mirrors_skeletons(report, monkeypatch):
    from dataclasses import replace

    from onnx_export.runtime import MIRRORS, BranchCompleter, CompletionReading
    from real2sim.io_points import read_points
    from real2sim.traits import skeleton_diameter_mm, trunk_axis_from_centres
    from training import sim2real_report
    from training.sim2real_report import BASELINE, MODEL_ROWS, measure_row, test_branches

    def stand_in_skeleton(partial: np.ndarray, mirror) -> tuple[np.ndarray, np.ndarray]:
        """A level line from the junction toward the partial's mean, 4 mm in radius plus 1 mm per mirror."""
        direction = np.array([*partial.mean(axis=0)[:2], 0.0])
        centres = np.linspace(0.0, 0.3, 100)[:, None] * direction / np.linalg.norm(direction)
        return centres, np.full(100, 0.004 + 0.001 * MIRRORS.index(tuple(mirror)))

    class CirclesModel(BranchCompleter):
        """A tiny model whose skeleton is a stand-in: the tiny budget's models fit no scan circles."""

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.skeleton_radii_from_scan = True

        def complete_many(self, clouds, seed=0, batch_size=16, mirror=MIRRORS[0]):
            done = super().complete_many(clouds, seed, batch_size, mirror)
            return [replace(c, skeleton=(line := stand_in_skeleton(np.asarray(p), mirror))[0], skeleton_radii=line[1])
                    for c, p in zip(done, clouds)]

    monkeypatch.setattr(sim2real_report, "BranchCompleter", CirclesModel)
    config = load_report_config("tiny")
    row = MODEL_ROWS[-1]
    model = report / "models" / row.slug / "model.onnx"
    branches = test_branches(report / "data" / "fb", config.traits)[:6]
    scan = measure_row(BASELINE, branches, 1, None, config.traits, threads=1)
    # The scan's rule at 1e-6 mm would give every branch the scan's diameter: it does not reach the skeleton's.
    read = measure_row(row, branches, 1, model, config.traits, 1, reading=CompletionReading(scan_diameter_from_mm=1e-6),
                       scan=scan)
    cloud = measure_row(row, branches, 1, model, config.traits, 1, scan=scan,
                        reading=CompletionReading(scan_diameter_from_mm=1e-6, diameter_from_skeleton=False))
    window = CompletionReading().skeleton_diameter_window_m
    for branch, measured, of_cloud in zip(branches, read, cloud):
        trunk = trunk_axis_from_centres(branch.trunk_centres_m, branch.trunk_radii_m)
        partial = read_points(branch.partial_paths[0])
        diameters = [skeleton_diameter_mm(*stand_in_skeleton(partial, mirror), trunk, window) for mirror in MIRRORS]
        assert None not in diameters and len(set(diameters)) == 4
        assert measured.traits.diameter_mm == pytest.approx(float(np.median(diameters)), rel=1e-9)  # 11 mm
        assert measured.traits.filled_from == {"diameter_mm": "skeleton"}
        assert "median of 4 mirrored completions" in measured.traits.method["diameter_mm"]
        # The other traits, the cloud and the CD are the completion's, as without the skeleton.
        assert measured.traits.crotch_angle_deg == of_cloud.traits.crotch_angle_deg
        assert measured.cd_l1_x1000 == of_cloud.cd_l1_x1000
    assert any(m.traits.diameter_mm != c.traits.diameter_mm for m, c in zip(read, cloud))


def test_a_model_row_reads_the_scans_diameter_only_where_its_completion_reads_thick(report):
    from onnx_export.runtime import CompletionReading
    from training.sim2real_report import BASELINE, MODEL_ROWS, measure_row, test_branches

    config = load_report_config("tiny")
    row = MODEL_ROWS[-1]
    model = report / "models" / row.slug / "model.onnx"
    branches = test_branches(report / "data" / "fb", config.traits)[:6]
    scan = measure_row(BASELINE, branches, 1, None, config.traits, threads=1)

    def diameters(from_mm: float, of_scan=None) -> list:
        reading = CompletionReading(mirrors=1, scan_diameter_from_mm=from_mm, diameter_from_skeleton=False)
        return [m.traits.diameter_mm
                for m in measure_row(row, branches, 1, model, config.traits, 1, reading=reading, scan=of_scan)]

    own, everywhere = diameters(0.0), diameters(1e-6)
    assert diameters(1e-6, scan) == everywhere  # the scan's measurements reused: the same reading
    for of_scan, completed, gated in zip((m.traits.diameter_mm for m in scan), own, everywhere):
        # Every branch is thick at 1e-6 mm: the scan's diameter wherever both read one, else the completion's.
        assert gated == (of_scan if of_scan is not None and completed is not None else completed)
    assert sum(a != b for a, b in zip(own, everywhere)) >= 2  # the two readings do differ
    middle = float(np.median([d for d in own if d is not None]))
    between = diameters(middle)
    assert [g if c is not None and c >= middle else c for c, g in zip(own, everywhere)] == between


def test_a_model_row_gives_no_diameter_for_partials_sparser_than_the_reading_allows(report):
    from onnx_export.runtime import CompletionReading
    from real2sim.cloud_units import median_point_spacing_m
    from real2sim.io_points import read_points
    from training.sim2real_report import MODEL_ROWS, measure_row, test_branches

    config = load_report_config("tiny")
    row = MODEL_ROWS[-1]
    model = report / "models" / row.slug / "model.onnx"
    branches = test_branches(report / "data" / "fb", config.traits)[:4]
    spacings_mm = [1000 * median_point_spacing_m(read_points(b.partial_paths[0])) for b in branches]
    assert max(spacings_mm) < CompletionReading().max_scan_spacing_mm  # the datasets' scans are denser (1.3-1.7)

    def measured(limit_mm: float):
        reading = CompletionReading(mirrors=1, diameter_from_skeleton=False, max_scan_spacing_mm=limit_mm)
        return measure_row(row, branches, 1, model, config.traits, 1, reading=reading)

    limit_mm = float(np.median(spacings_mm))
    unlimited, limited = measured(0.0), measured(limit_mm)
    for spacing_mm, free, held in zip(spacings_mm, unlimited, limited):
        if spacing_mm > limit_mm:
            assert held.traits.diameter_mm is None and "mm apart (median)" in held.traits.reasons["diameter_mm"]
        else:
            assert held.traits.diameter_mm == free.traits.diameter_mm
        assert held.traits.crotch_angle_deg == free.traits.crotch_angle_deg  # the other traits stand
    assert any(f.traits.diameter_mm is not None and h.traits.diameter_mm is None for f, h in zip(unlimited, limited))
