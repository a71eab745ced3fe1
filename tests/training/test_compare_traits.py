"""Paired trait comparison of models against the scan: the pairing, the size classes, the cache and the CLI."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from real2sim.traits import BranchTraits  # noqa: E402
from training.compare_traits import (Readings, branches_at_least, compare, comparison_markdown, main,  # noqa: E402
                                     model_label)
from training import sim2real_report  # noqa: E402  (the module: pytest would collect its test_branches)
from training.sim2real_report import load_report_config  # noqa: E402


def _branch(tree: str, index: int, diameter_mm: float, angle_deg: float | None) -> sim2real_report.TestBranch:
    return sim2real_report.TestBranch(f"{tree}_b{index:03d}", tree, index, np.zeros(3), [], Path("unused"),
                                      np.zeros((2, 3)), np.ones(2),
                                      BranchTraits(diameter_mm=diameter_mm, crotch_angle_deg=angle_deg))


def test_a_view_counts_only_where_the_truth_and_every_reading_measure():
    branches = [_branch("t1", 0, 10.0, 50.0), _branch("t1", 1, 20.0, None), _branch("t2", 0, 30.0, 60.0)]
    nan = np.nan
    scan = Readings("scan", np.array([[12.0, 14.0], [21.0, nan], [33.0, 26.0]]),
                    np.array([[55.0, 40.0], [50.0, 50.0], [nan, 62.0]]), np.ones((3, 2)))
    model = Readings("m", np.array([[11.0, nan], [18.0, 19.0], [29.0, 30.0]]),
                     np.array([[52.0, 50.0], [50.0, 50.0], [61.0, 58.0]]), np.full((3, 2), 2.0))
    result = compare([scan, model], branches)
    # diameter: (0, 1) is lost to the model, (1, 1) to the scan; angle: branch 1 has no true angle, (2, 0) no scan
    assert result["paired"] == {"diameter_mm": 4, "crotch_angle_deg": 3}
    scan_row, model_row = result["rows"]
    assert scan_row["diameter_mm"]["mae"] == pytest.approx((2 + 1 + 3 + 4) / 4)
    assert scan_row["diameter_mm"]["bias"] == pytest.approx((2 + 1 + 3 - 4) / 4)
    assert model_row["diameter_mm"]["mae"] == pytest.approx((1 + 2 + 1 + 0) / 4)
    assert model_row["crotch_angle_deg"]["mae"] == pytest.approx((2 + 0 + 2) / 3)
    by_size = model_row["diameter_by_size"]
    assert list(by_size) == ["<15 mm", "15-25 mm", ">=25 mm"]
    assert [s["cases"] for s in by_size.values()] == [1, 1, 2]
    assert by_size[">=25 mm"]["bias"] == pytest.approx(-0.5)
    assert model_row["cd_l1_x1000"] == 2.0
    # the model's paired diameters against the truth: (10, 11), (20, 18), (30, 29), (30, 30)
    slope, intercept = np.polyfit([10.0, 20.0, 30.0, 30.0], [11.0, 18.0, 29.0, 30.0], 1)
    fit = model_row["agreement"]["diameter_mm"]
    assert (fit["cases"], fit["slope"], fit["intercept"]) == (4, pytest.approx(slope), pytest.approx(intercept))
    assert scan_row["agreement"]["crotch_angle_deg"]["cases"] == 3
    r = np.corrcoef([10.0, 20.0, 30.0, 30.0], [11.0, 18.0, 29.0, 30.0])[0, 1]
    assert f"| {slope:.2f}, {r:.2f} |" in comparison_markdown(result, "t")
    (difference,) = result["differences"]
    assert (difference["a"], difference["b"]) == ("m", "scan")
    assert difference["diameter_mm"]["mean"] == pytest.approx(1.0 - 2.5)
    assert difference["diameter_mm"]["trees"] == 2


def test_models_are_compared_with_the_scan_and_with_the_first_model():
    branches = [_branch(f"t{i}", 0, 10.0, 50.0) for i in range(3)]
    readings = [Readings(name, np.full((3, 1), 10.0 + k), np.full((3, 1), 50.0 - k), np.zeros((3, 1)))
                for k, name in enumerate(("scan", "a", "b"))]
    result = compare(readings, branches)
    pairs = [(d["a"], d["b"], d["diameter_mm"]["mean"]) for d in result["differences"]]
    assert pairs == [("a", "scan", 1.0), ("b", "scan", 2.0), ("b", "a", 1.0)]
    # every true diameter is 10 mm: no slope to fit, shown as "-"
    assert "| a | 1.00, +1.00 | 1.00, +1.00 (3) | - | - | - | 1.00, -1.00 | 0.00 |" in comparison_markdown(result, "t")


def test_a_scan_first_reading_is_the_scan_with_the_skeletons_diameter_and_the_angles_mean():
    from training.compare_traits import scan_first_readings

    nan = np.nan
    scan = Readings("scan", np.array([[12.0, nan, 14.0]]), np.array([[50.0, 40.0, nan]]), np.array([[1.0, 1.0, 1.0]]),
                    np.zeros((1, 3), dtype=bool))
    model = Readings("m", np.array([[10.0, 11.0, 9.0]]), np.array([[60.0, nan, 30.0]]), np.array([[2.0, 2.0, 2.0]]),
                     np.array([[True, False, False]]))
    first = scan_first_readings(scan, model, 0.25)
    assert first.name == "m, scan first"
    # view 0: the skeleton's diameter over the scan's, the angle 0.75 x 50 + 0.25 x 60; view 1: the model fills the
    # scan's missing diameter and the scan's angle stands alone; view 2: the scan's diameter (the model's is its
    # cloud's), the model's angle where the scan has none.
    np.testing.assert_allclose(first.diameter_mm, [[10.0, 11.0, 14.0]])
    np.testing.assert_allclose(first.crotch_angle_deg, [[52.5, 40.0, 30.0]])
    np.testing.assert_allclose(first.cd_l1_x1000, [[2.0, 2.0, 1.0]])  # the CD of the cloud the diameter came from
    np.testing.assert_allclose(scan_first_readings(scan, model, 0.0).crotch_angle_deg, [[50.0, 40.0, 30.0]])


def test_a_readings_key_changes_with_the_files_it_reads(tmp_path):
    from training.compare_traits import reading_key

    paths = {name: tmp_path / f"{name}.bin" for name in ("view0", "view1", "complete", "model")}
    for name, path in paths.items():
        path.write_bytes(name.encode())
    branch = _branch("t1", 0, 10.0, 50.0)
    branch.partial_paths, branch.complete_path = [paths["view0"], paths["view1"]], paths["complete"]
    config = load_report_config("tiny")
    key = reading_key(paths["model"], [branch], 1, config)
    assert reading_key(paths["model"], [branch], 1, config) == key
    paths["view1"].write_bytes(b"a view not read")
    assert reading_key(paths["model"], [branch], 1, config) == key
    for changed in ("view0", "complete", "model"):
        paths[changed].write_bytes(b"another dataset's file")
        assert reading_key(paths["model"], [branch], 1, config) != key
        key = reading_key(paths["model"], [branch], 1, config)
    assert reading_key(None, [branch], 1, config) != key  # the scan is not any model
    assert reading_key(paths["model"], [branch], 2, config) != key


def test_thick_branches_are_chosen_by_their_true_diameter():
    branches = [_branch("t1", 0, 24.9, 50.0), _branch("t1", 1, 25.0, None), _branch("t2", 0, 31.0, 60.0),
                _branch("t2", 1, 12.0, 40.0)]
    branches.append(sim2real_report.TestBranch("t2_b002", "t2", 2, np.zeros(3), [], Path("unused"), np.zeros((2, 3)),
                                               np.ones(2), BranchTraits()))  # no true diameter: never thick
    assert [b.sample_id for b in branches_at_least(branches, 25.0)] == ["t1_b001", "t2_b000"]
    assert branches_at_least(branches, 0.0) == branches
    assert branches_at_least(branches, 40.0) == []


def test_a_models_name_is_its_run_folder():
    assert model_label(Path("runs/small_interior/model.onnx")) == "small_interior"
    assert model_label(Path("exports/r24.onnx")) == "r24"


def test_branches_of_all_splits_and_of_chosen_trees(report):
    dataset = report / "data" / "fb"
    manifest = json.loads((dataset / "manifest.json").read_text())
    options = load_report_config("tiny").traits
    every = sim2real_report.test_branches(dataset, options, "all")
    assert [b.sample_id for b in every] == [s for t in manifest["trees"] for s in t["samples"]]
    first = manifest["trees"][0]
    chosen = sim2real_report.test_branches(dataset, options, "all", (first["tree_id"],))
    assert {b.tree_id for b in chosen} == {first["tree_id"]}
    assert all(f"/{first['split']}/" in str(b.complete_path) for b in chosen)
    with pytest.raises(RuntimeError, match="no branches of trees nonesuch"):
        sim2real_report.test_branches(dataset, options, "all", ("nonesuch",))


def test_the_comparison_reads_as_the_report_does_and_reuses_its_readings(report, tmp_path, capsys):
    models = [report / "models" / slug / "model.onnx" for slug in ("joint-gsv-fb", "adapointr-fb")]
    out = tmp_path / "comparison"
    args = ["--data", str(report / "data" / "fb"), "--models", *map(str, models), "--views", "1", "--every", "3",
            "--budget", "tiny", "--out", str(out)]
    assert main(args) == 0
    result = json.loads((out / "comparison.json").read_text())
    first = ["joint-gsv-fb, scan first", "adapointr-fb, scan first"]
    assert [r["name"] for r in result["rows"]] == ["scan", "joint-gsv-fb", "adapointr-fb", *first]
    assert [(d["a"], d["b"]) for d in result["differences"]] == [
        ("joint-gsv-fb", "scan"), ("adapointr-fb", "scan"), *((name, "scan") for name in first),
        ("adapointr-fb", "joint-gsv-fb"), *((name, "joint-gsv-fb") for name in first)]
    assert "| joint-gsv-fb |" in (out / "comparison.md").read_text()

    # The same model, branches and options as the report's Joint-GSV-FB row read the same traits.
    branches = sim2real_report.test_branches(report / "data" / "fb", load_report_config("tiny").traits)[::3]
    reported = {(r["row"], r["tree_id"], r["branch_id"]): r for r in csv.DictReader((report / "branches.csv").open())
                if r["view"] == "0"}
    stored = np.load(out / "readings" / "joint-gsv-fb.npz")
    scan = np.load(out / "readings" / "scan.npz")
    other = np.load(out / "readings" / "adapointr-fb.npz")  # a view is paired where every reading measures it
    first_row = next(r for r in result["rows"] if r["name"] == "joint-gsv-fb, scan first")
    errors = []
    for i, branch in enumerate(branches):
        for row, readings in (("Joint-GSV-FB", stored), ("Baseline (raw partial)", scan)):
            expected = reported[(row, branch.tree_id, str(branch.branch_id))]["diameter_mm"]
            value = readings["diameter_mm"][i, 0]
            assert (np.isnan(value) if expected == "" else value == pytest.approx(float(expected), abs=1e-3))
        # ... and its scan-first reading is the report's scan-first row (its angle error over the paired views)
        of_report = reported[("Joint-GSV-FB, scan first", branch.tree_id, str(branch.branch_id))]
        paired = all(np.isfinite(r["crotch_angle_deg"][i, 0]) for r in (stored, other, scan))
        if paired and of_report["true_crotch_angle_deg"]:
            errors.append(abs(float(of_report["crotch_angle_deg"]) - float(of_report["true_crotch_angle_deg"])))
    assert first_row["crotch_angle_deg"]["mae"] == pytest.approx(np.mean(errors), abs=1e-3)

    stamps = [p.stat().st_mtime_ns for p in sorted((out / "readings").glob("*.npz"))]
    capsys.readouterr()
    assert main(args) == 0
    assert capsys.readouterr().out.count("reusing") == 3  # the scan-first readings are derived, never stored
    assert [p.stat().st_mtime_ns for p in sorted((out / "readings").glob("*.npz"))] == stamps
    assert json.loads((out / "comparison.json").read_text())["rows"] == result["rows"]
    assert main([*args[:-2], "--every", "2", "--out", str(out)]) == 0  # other branches: measured again
    assert "reusing" not in capsys.readouterr().out
    (out / "readings" / "scan.npz").write_bytes(b"torn")  # an unreadable reading is measured again
    assert main([*args[:-2], "--every", "2", "--out", str(out)]) == 0
    assert capsys.readouterr().out.count("reusing") == 2
    assert np.load(out / "readings" / "scan.npz")["diameter_mm"].shape[1] == 1


def test_bad_arguments_are_refused_with_the_file_and_the_problem(report, tmp_path, capsys):
    data = str(report / "data" / "fb")
    model = report / "models" / "joint-gsv-fb" / "model.onnx"
    cases = [
        (["--data", str(tmp_path), "--models", str(model)], "no manifest.json"),
        (["--data", data, "--models", str(tmp_path / "absent.onnx")], "absent.onnx: no such model file"),
        (["--data", data, "--models", str(model), str(model)], "is taken"),
        (["--data", data, "--models", str(model), "--trees", "nonesuch*"], "no branches of trees nonesuch*"),
        (["--data", data, "--models", str(model), "--views", "9"], "--views must be 1 to 2"),
        (["--data", data, "--models", str(model), "--every", "0"], "--every must be at least 1"),
        (["--data", data, "--models", str(model), "--min-diameter-mm", "500"], "a true diameter of at least 500 mm"),
    ]
    for args, message in cases:
        assert main([*args, "--out", str(tmp_path / "out")]) == 1
        assert message in capsys.readouterr().err
    not_a_model = tmp_path / "model.onnx"
    not_a_model.write_bytes(b"not onnx")
    assert main(["--data", data, "--models", str(not_a_model), "--views", "1", "--out", str(tmp_path / "out")]) == 1
    assert str(not_a_model) in capsys.readouterr().err


def test_where_the_scan_measures_no_view_the_models_are_paired_among_themselves():
    branches = [_branch("t1", 0, 10.0, 50.0), _branch("t2", 0, 30.0, 60.0)]
    nan = np.nan
    scan = Readings("scan", np.full((2, 2), nan), np.array([[52.0, nan], [61.0, 63.0]]), np.ones((2, 2)))
    a = Readings("a", np.array([[11.0, 12.0], [27.0, nan]]), np.array([[50.0, 51.0], [60.0, 60.0]]), np.zeros((2, 2)))
    b = Readings("b", np.array([[10.0, 9.0], [29.0, 28.0]]), np.array([[55.0, 50.0], [64.0, 60.0]]), np.zeros((2, 2)))
    result = compare([scan, a, b], branches)
    assert result["without_scan"] == ["diameter_mm"]
    assert result["paired"] == {"diameter_mm": 3, "crotch_angle_deg": 3}  # the angle still pairs with the scan
    scan_row, a_row, b_row = result["rows"]
    assert scan_row["diameter_mm"]["cases"] == 0
    assert a_row["diameter_mm"]["mae"] == pytest.approx((1 + 2 + 3) / 3)
    assert b_row["diameter_mm"]["mae"] == pytest.approx((0 + 1 + 1) / 3)
    against_scan, _, b_against_a = result["differences"]
    assert against_scan["diameter_mm"] is None and against_scan["crotch_angle_deg"] is not None
    assert b_against_a["diameter_mm"]["mean"] == pytest.approx(2 / 3 - 2)
    markdown = comparison_markdown(result, "t")
    assert "The scan measures no diameter of these views: the models are paired among themselves." in markdown
    assert "| a | 2.00, +0.00 |" in markdown and "nan" not in markdown


def test_where_the_scan_misses_views_the_models_also_pair_on_every_view_both_measure():
    branches = [_branch("t1", 0, 10.0, 50.0), _branch("t2", 0, 30.0, 60.0)]
    nan = np.nan
    scan = Readings("scan", np.array([[13.0, nan], [nan, nan]]), np.full((2, 2), 50.0), np.ones((2, 2)))
    a = Readings("a", np.array([[11.0, 12.0], [27.0, nan]]), np.full((2, 2), 52.0), np.zeros((2, 2)))
    b = Readings("b", np.array([[10.0, 9.0], [29.0, 28.0]]), np.full((2, 2), 53.0), np.zeros((2, 2)))
    result = compare([scan, a, b], branches)
    assert result["paired"]["diameter_mm"] == 1
    b_against_a = result["differences"][2]
    assert (b_against_a["b"], b_against_a["diameter_mm"]["cases"]) == ("a", 1)
    (every_view,) = result["every_view_differences"]  # the angle: the scan measures every view, no wider pairing
    assert (every_view["a"], every_view["b"]) == ("b", "a")
    # b's errors (0, 1, 1) against a's (1, 2, 3) on the three views both measure, of two trees
    assert every_view["diameter_mm"]["mean"] == pytest.approx(2 / 3 - 2)
    assert (every_view["diameter_mm"]["cases"], every_view["diameter_mm"]["trees"]) == (3, 2)
    assert every_view["crotch_angle_deg"]["cases"] == 4
    assert "| b - a | -1.33 [" in comparison_markdown(result, "t") and "] (3) |" in comparison_markdown(result, "t")


def test_where_the_scan_measures_every_view_the_models_do_there_is_no_wider_pairing():
    branches = [_branch(f"t{i}", 0, 10.0, 50.0) for i in range(3)]
    readings = [Readings(name, np.full((3, 1), 10.0 + k), np.full((3, 1), 50.0 - k), np.zeros((3, 1)))
                for k, name in enumerate(("scan", "a", "b"))]
    result = compare(readings, branches)
    assert result["every_view_differences"] == []
    assert "every view both measure" not in comparison_markdown(result, "t")
