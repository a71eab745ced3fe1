"""The bundled model (onnx_export/models/branch_completion.onnx): what docs/onnx.md says of it holds."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from onnx_export.runtime import META, BranchCompleter, CompletionReading, default_model_path  # noqa: E402
from real2sim.io_points import read_points  # noqa: E402
from real2sim.traits import measure_branch  # noqa: E402
from training.config import load_config  # noqa: E402


@pytest.fixture(scope="module")
def bundled() -> BranchCompleter:
    assert default_model_path().is_file(), f"{default_model_path()} is missing: the extension ships without a model"
    return BranchCompleter(default_model_path(), threads=2)


def test_the_bundled_model_is_small_circle_at_its_last_epoch(bundled):
    shipped, recipe = bundled.training_config, load_config("small_circle").to_dict()
    checkpoint = json.loads(bundled.metadata[META["checkpoint"]])
    assert (checkpoint["stage"], checkpoint["epoch"]) == (2, recipe["train"]["epochs"])
    # Run 52 trained before small_circle.toml named the wider windows, and its export leaves them out: fitted
    # to the whole scan, the trained window's circles read closer without them (docs/training.md, session 48).
    # Its slabs lie across the scan's own direction, which it trained without (session 49).
    settings = {"skeleton_scan_circle_wider_reaches": [], "skeleton_scan_circle_axis_radius": 0.1}
    assert checkpoint["model_settings"] == settings and recipe["model"]["skeleton_scan_circle_wider_reaches"]
    assert recipe["model"]["skeleton_scan_circle_axis_radius"] == 0.0
    assert shipped["model"] == {**recipe["model"], **settings}
    # A loss setting added since (session 54's radius head trained everywhere) is off in the recipe, as it trained.
    assert {**recipe["loss"], **shipped["loss"]} == recipe["loss"]
    assert recipe["loss"]["skeleton_radius_head_everywhere"] is False
    # Its own seed; and it trained an epoch at a time (--epochs) from a config whose last epoch was 20.
    same = {name for name in recipe["train"] if name not in ("seed", "epochs")}
    # Settings added since (session 52's thinning and circles on the scan) are off in the recipe, as it trained.
    trained = {**{name: recipe["train"][name] for name in same if name not in shipped["train"]}, **shipped["train"]}
    assert {name: trained[name] for name in same} == {name: recipe["train"][name] for name in same}
    assert recipe["train"]["thin_fraction"] == 0.0 and recipe["train"]["circles_on_scan"] is False
    assert bundled.skeleton_radii_from_scan  # so the report and Blender read its diameters from its skeleton
    assert bundled.takes_scan and bundled.format_version == 3  # its circles are fitted to the whole scan


def test_on_trees_it_never_saw_the_bundled_model_reads_diameters_closer_than_the_scan(report, bundled):
    """The tiny report's six trees (seed 0) are not among its training trees (seeds 100 and 300)."""
    from training.sim2real_report import load_report_config, skeleton_diameters_mm, test_branches

    config = load_report_config("tiny")
    reading = CompletionReading()
    truth, scan, model = [], [], []
    for branch in test_branches(report / "data" / "fb", config.traits, "all"):
        partial = read_points(branch.partial_paths[0])
        completions = bundled.complete_mirrored(partial, mirrors=reading.mirrors)
        skeletons = [d for d, _ in skeleton_diameters_mm(bundled, completions, [branch] * len(completions), reading)
                     if d is not None]
        scanned = measure_branch(partial, trunk_axis_m=branch.trunk_centres_m, trunk_radii_m=branch.trunk_radii_m,
                                 junction_m=np.zeros(3), options=config.traits).diameter_mm
        if skeletons and scanned is not None and branch.truth.diameter_mm is not None:
            truth.append(branch.truth.diameter_mm)
            scan.append(scanned)
            model.append(float(np.median(skeletons)))  # as real2sim.traits.with_skeleton_diameter reads them
    truth, scan, model = map(np.asarray, (truth, scan, model))
    assert len(truth) >= 60
    scan_error, model_error = np.abs(scan - truth).mean(), np.abs(model - truth).mean()
    # Session 46's export read 1.18 mm against the scan's 2.35 (113 views).
    assert model_error < min(0.8 * scan_error, 2.0), (model_error, scan_error)


def test_the_complete_command_reads_a_dataset_tree_as_the_report_does(report, bundled, tmp_path):
    """python -m onnx_export.complete on one tree's scans (branch-local, placed by tree.json on the QSM's trunk)."""
    from onnx_export.complete import main
    from training.sim2real_report import load_report_config, skeleton_diameters_mm, test_branches

    config, reading = load_report_config("tiny"), CompletionReading()
    branches = test_branches(report / "data" / "fb", config.traits, "all")
    branches = [b for b in branches if b.tree_id == branches[0].tree_id][:4]
    tree = report / "data" / "fb" / "trees" / branches[0].tree_id
    out = tmp_path / "traits.csv"
    assert main([*(str(b.partial_paths[0]) for b in branches), "--tree-json", str(tree / "tree.json"),
                 "--trunk-spheres", str(tree / "skeletal_spheres.csv"), "--out", str(out), "--threads", "2",
                 "--no-progress"]) == 0
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["tree_id"], r["branch_id"]) for r in rows] == [(b.tree_id, str(b.branch_id)) for b in branches]
    read = 0
    for branch, row in zip(branches, rows):
        partial = read_points(branch.partial_paths[0])
        completions = bundled.complete_mirrored(partial, mirrors=reading.mirrors)
        skeletons = [d for d, _ in skeleton_diameters_mm(bundled, completions, [branch] * len(completions), reading)
                     if d is not None]
        if skeletons:  # the report's reading, in the branch-local frame; the command's is on the trunk
            read += 1
            assert float(row["diameter_mm"]) == pytest.approx(float(np.median(skeletons)), abs=0.01)
            assert "2 x the median skeleton radius" in row["notes"]
    assert read >= 3
