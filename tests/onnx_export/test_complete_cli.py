"""python -m onnx_export.complete: the bundled model completes a scan and the traits are read the product's way."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")

from onnx_export.complete import main  # noqa: E402
from onnx_export.runtime import default_model_path  # noqa: E402
from real2sim.io_points import read_point_attributes, read_points, write_ply_points  # noqa: E402

TRUNK_RADIUS_M = 0.04
BRANCH_DIAMETER_MM = 18.0
CROTCH_ANGLE_DEG = 60.0
BRANCH_LENGTH_M = 0.5
JUNCTION_M = np.array([0.0, 0.0, 0.8])  # on the trunk's axis, 0.8 m above its lowest centre


def _tube(rng, start, direction, length_m: float, radius_m: float, n: int, facing=None) -> np.ndarray:
    """Points (<= n, 3) on a cylinder's surface with 0.5 mm noise; with facing, only the side a scanner there sees."""
    direction = np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    side = np.cross(direction, [0.0, 0.0, 1.0]) if abs(direction[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    other = np.cross(direction, side)
    along, angle = rng.uniform(0, length_m, n), rng.uniform(0, 2 * np.pi, n)
    normal = np.cos(angle)[:, None] * side + np.sin(angle)[:, None] * other
    points = start + along[:, None] * direction + radius_m * normal + rng.normal(0, 0.0005, (n, 3))
    return points if facing is None else points[normal @ np.asarray(facing, dtype=np.float64) > 0]


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """A vertical trunk cloud, a tree.json, and a one-sided scan of an 18 mm branch at 60 degrees, branch-local."""
    folder = tmp_path_factory.mktemp("complete_cli")
    rng = np.random.default_rng(0)
    write_ply_points(folder / "trunk.ply", _tube(rng, np.zeros(3), [0, 0, 1], 1.6, TRUNK_RADIUS_M, 20000))
    angle = np.radians(CROTCH_ANGLE_DEG)
    direction = np.array([np.sin(angle), 0.0, np.cos(angle)])
    branch = _tube(rng, JUNCTION_M, direction, BRANCH_LENGTH_M, BRANCH_DIAMETER_MM / 2000, 6000, facing=[0, -1, 0.3])
    branch = branch[np.linalg.norm(branch[:, :2], axis=1) > TRUNK_RADIUS_M]  # the part inside the trunk is hidden
    write_ply_points(folder / "t0_b001.ply", branch - JUNCTION_M)
    write_ply_points(folder / "t0_b002.ply", (branch - JUNCTION_M) * 1000)  # exported in millimetres
    branches = [{"branch_id": b, "origin_m": JUNCTION_M.tolist()} for b in (1, 2)]
    (folder / "tree.json").write_text(json.dumps({"tree_id": "t0", "branches": branches}))
    return folder


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _run(scene: Path, out: Path, *extra: str) -> int:
    return main([str(scene / "t0_b001.ply"), str(scene / "t0_b002.ply"), "--tree-json", str(scene / "tree.json"),
                 "--trunk", str(scene / "trunk.ply"), "--out", str(out), "--threads", "2", "--no-progress", *extra])


@pytest.fixture(scope="module")
def completed(scene, tmp_path_factory) -> tuple[Path, Path]:
    """(traits CSV, completions folder) of one run over both scans, with the bundled model."""
    folder = tmp_path_factory.mktemp("completed")
    assert _run(scene, folder / "traits.csv", "--completions", str(folder / "completions")) == 0
    return folder / "traits.csv", folder / "completions"


def test_the_bundled_model_reads_a_known_branch(completed):
    good, _ = _rows(completed[0])
    assert (good["tree_id"], good["branch_id"]) == ("t0", "1")
    assert abs(float(good["diameter_mm"]) - BRANCH_DIAMETER_MM) < 0.5  # measured 17.95 (18.03 in session 48)
    assert "2 x the median skeleton radius" in good["notes"]  # the diameter is the skeleton's
    # Scan first: the mean of the scan's angle (60.1) and the completions' (59.0; 57.9 in session 48, whose
    # circles, fitted to the whole scan, moved the skeleton, and 58.8 before), measured 59.5.
    assert abs(float(good["crotch_angle_deg"]) - CROTCH_ANGLE_DEG) < 1.5
    assert abs(float(good["length_cm"]) - 100 * BRANCH_LENGTH_M) < 1.0
    assert abs(float(good["height_cm"]) - 100 * JUNCTION_M[2]) < 1.0


def test_a_millimetre_scan_gets_a_row_saying_why_and_the_others_are_measured(completed):
    _, millimetres = _rows(completed[0])
    assert millimetres["diameter_mm"] == "" and "t0_b002.ply: spans" in millimetres["notes"]
    assert "millimetres" in millimetres["notes"]
    assert not (completed[1] / "t0_b002_completed.ply").exists()


def test_the_completion_is_written_in_the_scans_frame(completed, scene):
    scan = read_points(scene / "t0_b001.ply") + JUNCTION_M  # --tree-json puts the scan on its trunk
    dense = read_points(completed[1] / "t0_b001_completed.ply")
    skeleton = read_point_attributes(completed[1] / "t0_b001_skeleton.ply")
    assert dense.shape == (16384, 3)
    near = np.sqrt(((scan[::20, None, :] - dense[None, :, :]) ** 2).sum(-1)).min(axis=1)
    assert np.median(near) < 0.003  # the completion covers the scan where it is, not at the origin
    angle = np.radians(CROTCH_ANGLE_DEG)
    direction = np.array([np.sin(angle), 0.0, np.cos(angle)])
    centres = np.column_stack([skeleton["x"], skeleton["y"], skeleton["z"]]) - JUNCTION_M
    off_axis = np.linalg.norm(centres - np.outer(centres @ direction, direction), axis=1)
    beyond_trunk = centres @ direction > 2 * TRUNK_RADIUS_M
    assert np.median(off_axis[beyond_trunk]) < 0.002  # on the branch's axis (measured 0.5 mm off)
    radii = skeleton["radius"][beyond_trunk]
    assert abs(2000 * np.median(radii) - BRANCH_DIAMETER_MM) < 1.0  # measured 17.96


def test_worker_processes_give_the_same_rows(completed, scene, tmp_path):
    assert _run(scene, tmp_path / "workers.csv", "--workers", "2") == 0
    assert (tmp_path / "workers.csv").read_bytes() == completed[0].read_bytes()


def test_a_missing_model_is_refused_before_anything_is_written(scene, tmp_path, capsys):
    assert _run(scene, tmp_path / "traits.csv", "--model", str(tmp_path / "none.onnx")) == 1
    assert f"{tmp_path / 'none.onnx'}: no such model file" in capsys.readouterr().err
    assert not (tmp_path / "traits.csv").exists()
    assert default_model_path().is_file()  # without --model the bundled one is read


def test_without_scan_first_the_completion_gives_the_traits_and_the_skeleton_the_diameter(completed, scene, tmp_path):
    assert _run(scene, tmp_path / "completion.csv", "--no-scan-first") == 0
    completion, scan_first = _rows(tmp_path / "completion.csv")[0], _rows(completed[0])[0]
    assert completion["diameter_mm"] == scan_first["diameter_mm"]  # the skeleton's either way
    assert completion["crotch_angle_deg"] != scan_first["crotch_angle_deg"]  # not meaned with the scan's
    assert abs(float(completion["crotch_angle_deg"]) - CROTCH_ANGLE_DEG) < 3.0


def test_a_stopped_run_resumes_after_its_finished_rows(completed, scene, tmp_path, capsys):
    whole = completed[0].read_text().splitlines(keepends=True)
    stopped = tmp_path / "traits.csv"
    stopped.write_text("".join(whole[:2]))  # the header and the first scan's row, as a stopped run leaves them
    assert _run(scene, stopped, "--resume", "--completions", str(tmp_path / "completions")) == 0
    assert stopped.read_bytes() == completed[0].read_bytes()
    assert not (tmp_path / "completions" / "t0_b001_completed.ply").exists()  # its scan was not completed again
    other = tmp_path / "other.csv"
    other.write_text(whole[0] + whole[1].replace("t0,1,", "t9,1,", 1))
    assert _run(scene, other, "--resume") == 1
    assert f"{other}: row 1 is t9:1, but scan 1 is t0:1" in capsys.readouterr().err


def test_a_scan_too_sparse_gets_no_diameter_from_its_completion(scene, tmp_path):
    from onnx_export.complete import read_completed_branch
    from onnx_export.runtime import BranchCompleter, CompletionReading
    from real2sim.cloud_units import median_point_spacing_m
    from real2sim.traits import TraitOptions, trunk_axis_from_points

    dense = read_points(scene / "t0_b001.ply")
    sparse = dense[np.random.default_rng(1).choice(len(dense), 80, replace=False)]
    assert 1000 * median_point_spacing_m(sparse) > 1.5 * CompletionReading().max_scan_spacing_mm
    write_ply_points(tmp_path / "t0_b001.ply", sparse)
    out = tmp_path / "traits.csv"
    assert main([str(tmp_path / "t0_b001.ply"), "--tree-json", str(scene / "tree.json"), "--trunk",
                 str(scene / "trunk.ply"), "--out", str(out), "--threads", "2", "--no-progress"]) == 0
    (row,) = _rows(out)
    assert row["diameter_mm"] == "" and "mm apart (median), farther than the" in row["notes"]
    assert row["crotch_angle_deg"] != ""  # the other traits stand
    # Read without the limit, the same completions give a diameter, and the limit is what withheld it.
    scan = sparse + JUNCTION_M
    completions = BranchCompleter(default_model_path(), threads=2).complete_mirrored(scan, mirrors=4)
    unlimited = read_completed_branch(scan, completions, True, trunk_axis_from_points(read_points(scene / "trunk.ply")),
                                      JUNCTION_M, TraitOptions(), CompletionReading(max_scan_spacing_mm=0.0))
    assert unlimited.diameter_mm is not None
    # --max-scan-spacing-mm 0 is that reading from the command line; a negative limit is refused by name.
    assert main([str(tmp_path / "t0_b001.ply"), "--tree-json", str(scene / "tree.json"), "--trunk",
                 str(scene / "trunk.ply"), "--out", str(out), "--threads", "2", "--no-progress",
                 "--max-scan-spacing-mm", "0"]) == 0
    (row,) = _rows(out)
    assert float(row["diameter_mm"]) == pytest.approx(unlimited.diameter_mm, abs=1e-3)
    with pytest.raises(SystemExit):
        main([str(tmp_path / "t0_b001.ply"), "--out", str(out), "--max-scan-spacing-mm", "-1"])
