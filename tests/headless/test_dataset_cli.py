"""The dataset run as users start it: orchard-tls and pcn-views, check, determinism, workers, shards, kill and resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
pytest.importorskip("embreex")

from headless.ray_engines import resolve_engine  # noqa: E402
from real2sim.dataset import check_dataset  # noqa: E402
from real2sim.io_points import read_point_attributes, read_points  # noqa: E402
from real2sim.polyline import arc_length_m  # noqa: E402
from real2sim.qsm import read_qsm  # noqa: E402
from real2sim.traits import measure_branch  # noqa: E402

pytestmark = pytest.mark.blender
SCRIPT = Path(__file__).resolve().parents[2] / "headless" / "generate.py"
# Coarse beams keep the tests quick; the physics does not change with the step.
SMALL = ["--trees", "3", "--views", "2", "--angular-step-deg", "0.25", "--seed", "5", "--no-progress"]


def generate(*arguments) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), "--", *map(str, arguments)], capture_output=True, text=True,
                          timeout=900)


def dataset_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.suffix != ".blend"}


@pytest.fixture(scope="module")
def orchard(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fb") / "fb"
    result = generate(*SMALL, "--out", out)
    assert result.returncode == 0, result.stderr
    assert "OK:" in result.stdout
    return out


def test_orchard_dataset_passes_check_and_splits_by_tree(orchard):
    assert check_dataset(orchard) == []
    manifest = json.loads((orchard / "manifest.json").read_text())
    index = json.loads((orchard / "fb.json").read_text())
    assert index[0]["taxonomy_id"] == "apple_branch"
    trees = {t["tree_id"]: t["split"] for t in manifest["trees"]}
    assert sorted(trees.values()) == ["test", "train", "val"]  # 3 trees: one per split
    for split in ("train", "val", "test"):
        for sample in index[0][split]:
            assert trees[sample.rsplit("_b", 1)[0]] == split
    record = json.loads((orchard / "trees" / "tree_000" / "samples.json").read_text())
    assert record["scans"] >= 2 and (orchard / "trees" / "tree_000" / "scans" / "00.ply").exists()
    # The plan asked for "auto"; each tree says which engine that was on this machine.
    assert manifest["parameters"]["engine"] == "auto"
    assert {t["ray_engine"] for t in manifest["trees"]} == {resolve_engine("auto")}


def test_partial_views_are_the_branch_seen_by_the_scanner(orchard):
    index = json.loads((orchard / "fb.json").read_text())[0]
    for sample in index["train"][:4]:
        complete = read_points(orchard / "train" / "complete" / "apple_branch" / f"{sample}.pcd")
        from scipy.spatial import cKDTree

        tree = cKDTree(complete)
        branch_id = int(sample.rsplit("_b", 1)[1])
        for view in (0, 1):
            fields = read_point_attributes(orchard / "train" / "partial" / "apple_branch" / sample / f"{view:02d}.pcd")
            points = np.column_stack([fields["x"], fields["y"], fields["z"]]).astype(np.float64)
            assert len(points) >= 64
            clean = fields["ghost"] == 0
            gap, _ = tree.query(points[clean])
            # 5 mm range noise, 5 mm of sway at the tip, 2 mm registration: clean returns stay close to the bark
            assert np.median(gap) < 0.006 and np.percentile(gap, 95) < 0.03
            assert (fields["branch_id"] >= branch_id).any()
            assert set(np.unique(fields["station_id"]).tolist()) <= set(range(3))


def test_complete_clouds_measure_the_builders_base_diameter(orchard):
    """Each tree's first branches: the characterizer on the ground-truth cloud against the diameter the tree was built with."""
    errors_mm, local_errors_mm = [], []
    for folder in sorted((orchard / "trees").iterdir()):
        record = json.loads((folder / "tree.json").read_text())
        trunk = read_qsm(folder / "skeletal_spheres.csv")[0].trunk
        for branch in record["branches"][:5]:
            origin = np.asarray(branch["origin_m"])
            branch_folder = folder / "branches" / str(branch["branch_id"])
            skeleton = np.load(branch_folder / "skeleton.npz")
            traits = measure_branch(read_points(branch_folder / "complete.pcd"), trunk_axis_m=trunk.centers_m - origin,
                                    trunk_radii_m=trunk.radii_m, junction_m=np.zeros(3))
            assert traits.diameter_mm is not None, (folder.name, branch["branch_id"], traits.reasons)
            errors_mm.append(traits.diameter_mm - 2000 * branch["base_radius_m"])
            arc_m = arc_length_m(skeleton["centers"].astype(np.float64))
            true_diameter_mm = 2000 * np.interp(traits.diameter_arc_m, arc_m, skeleton["radii"])
            local_errors_mm.append(traits.diameter_mm - true_diameter_mm)
    errors_mm, local_errors_mm = np.abs(errors_mm), np.abs(local_errors_mm)
    assert len(errors_mm) >= 9
    # The builder's base diameter is at the junction and the characterizer measures further along the tapering
    # branch: loosely against the first, tightly against the true radius at the arc it measured.
    assert (errors_mm < 3.0).mean() >= 0.75
    assert local_errors_mm.mean() < 0.5


def test_the_same_seed_gives_byte_identical_datasets_with_two_workers(orchard, tmp_path):
    out = tmp_path / "fb"
    result = generate(*SMALL, "--out", out, "--workers", "2")
    assert result.returncode == 0, result.stderr
    first, second = dataset_files(orchard), dataset_files(out)
    assert first.keys() == second.keys()
    assert [name for name in first if first[name] != second[name]] == []


def test_shards_then_merge_equal_one_run(orchard, tmp_path):
    out = tmp_path / "fb"
    for shard in ("0/2", "1/2"):
        result = generate(*SMALL, "--out", out, "--shard", shard)
        assert result.returncode == 0, result.stderr
        assert not (out / "manifest.json").exists()
    result = generate(*SMALL, "--out", out, "--merge")
    assert result.returncode == 0, result.stderr
    assert dataset_files(orchard) == dataset_files(out)


def test_sigkill_mid_run_then_rerun_gives_the_uninterrupted_dataset(orchard, tmp_path):
    out = tmp_path / "fb"
    process = subprocess.Popen([sys.executable, str(SCRIPT), *SMALL, "--out", str(out)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while not list(out.glob("trees/*/samples.json")) and time.monotonic() < deadline:
        time.sleep(0.05)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert not (out / "manifest.json").exists(), "killed before the end, no manifest yet"
    result = generate(*SMALL, "--out", out)
    assert result.returncode == 0, result.stderr
    files = dataset_files(out)
    assert not [name for name in files if ".tmp-" in name]
    assert files == dataset_files(orchard)


def test_rerun_with_other_settings_is_refused(orchard):
    result = generate(*[a if a != "0.25" else "0.3" for a in SMALL], "--out", orchard)
    assert result.returncode == 1
    assert "dataset.json" in result.stderr and "parameters" in result.stderr


def test_pcn_views_preset_gives_noise_free_views_of_the_isolated_branch(tmp_path):
    out = tmp_path / "nb"
    result = generate("--trees", "1", "--views", "3", "--preset", "pcn-views", "--out", out, "--no-progress")
    assert result.returncode == 0, result.stderr
    assert check_dataset(out) == []
    index = json.loads((out / "nb.json").read_text())[0]
    split = next(s for s in ("train", "val", "test") if index[s])
    sample = index[split][0]
    complete = read_points(out / split / "complete" / "apple_branch" / f"{sample}.pcd")
    from scipy.spatial import cKDTree

    for view in range(3):
        fields = read_point_attributes(out / split / "partial" / "apple_branch" / sample / f"{view:02d}.pcd")
        points = np.column_stack([fields["x"], fields["y"], fields["z"]]).astype(np.float64)
        gap, _ = cKDTree(complete).query(points)
        assert np.percentile(gap, 99) < 0.006  # on the surface the complete cloud samples, no noise
        assert not fields["ghost"].any()
