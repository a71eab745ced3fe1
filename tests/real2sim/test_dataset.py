"""Tests for real2sim.dataset: layout, splits, writers, merge, validator and CLI."""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from real2sim.dataset import (
    RAY_ENGINE_RECORD,
    DatasetError,
    DatasetLayout,
    assign_splits,
    check_dataset,
    main,
    merge,
    read_layout,
    read_plan,
    sample_id,
    split_counts,
    write_sample,
    write_samples_record,
)
from real2sim.io_points import write_pcd

from dataset_samples import TAX, TREES, VIEWS, build_dataset, random_labels, random_skeleton, random_views

REPOSITORY_ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("dataset") / "out"
    build_dataset(root)
    return root


@pytest.fixture
def copy(base, tmp_path) -> Path:
    """A private copy of the base dataset to corrupt."""
    return Path(shutil.copytree(base, tmp_path / "copy"))


def _manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


def _a_sample(root: Path, split: str = "train") -> str:
    tree = next(t for t in _manifest(root)["trees"] if t["split"] == split)
    return tree["samples"][0]


def _names(problems: list[str], text: str) -> bool:
    return any(text in p for p in problems)


# ---------------------------------------------------------------- layout and ids

def test_layout_paths(tmp_path):
    layout = DatasetLayout(tmp_path, "branches")
    assert layout.partial_path("train", "t0_b001", 3) == tmp_path / "train/partial/apple_branch/t0_b001/03.pcd"
    assert layout.complete_path("val", "t0_b001") == tmp_path / "val/complete/apple_branch/t0_b001.pcd"
    assert layout.skeleton_path("test", "t0_b001") == tmp_path / "test/skeleton/apple_branch/t0_b001.npz"
    assert layout.tree_folder("t0") == tmp_path / "trees/t0"
    assert layout.samples_record_path("t0") == tmp_path / "trees/t0/samples.json"
    assert layout.manifest_path == tmp_path / "manifest.json"
    assert layout.index_path == tmp_path / "branches.json"
    with pytest.raises(ValueError, match="split"):
        layout.complete_path("training", "t0_b001")
    with pytest.raises(ValueError, match="sample id"):
        layout.complete_path("train", "../escape")
    with pytest.raises(ValueError, match="reserved"):
        DatasetLayout(tmp_path, "manifest")


def test_sample_id():
    assert sample_id("tree_003", 7) == "tree_003_b007"
    assert sample_id("t", np.int64(12)) == "t_b012"
    with pytest.raises(ValueError):
        sample_id("t", -1)
    with pytest.raises(ValueError):
        sample_id("a/b", 1)


# ---------------------------------------------------------------- splits

def test_assign_splits_counts():
    ids = [f"tree_{k:02d}" for k in range(10)]
    splits = list(assign_splits(ids).values())
    assert (splits.count("train"), splits.count("val"), splits.count("test")) == (8, 1, 1)
    splits = list(assign_splits(["a", "b", "c"]).values())
    assert sorted(splits) == ["test", "train", "val"]
    assert split_counts(2) == (2, 0, 0)
    assert split_counts(1) == (1, 0, 0)
    assert split_counts(0) == (0, 0, 0)
    assert split_counts(46) == (36, 5, 5)
    assert split_counts(3, (0.0, 0.0, 1.0)) == (0, 0, 3)
    assert split_counts(4, (0.0, 0.5, 0.5)) == (0, 2, 2)
    assert split_counts(2, (0.0, 0.5, 0.5)) == (0, 1, 1)
    assert split_counts(5, (1.0, 0.0, 0.0)) == (5, 0, 0)  # a split asked to be empty stays empty


def test_assign_splits_order_and_seed():
    ids = [f"tree_{k:02d}" for k in range(20)]
    first = assign_splits(ids, seed=3)
    assert first == assign_splits(list(reversed(ids)), seed=3)
    assert list(first) == sorted(ids)
    assert first != assign_splits(ids, seed=4)
    assert first == assign_splits(ids, seed=3)


@pytest.mark.parametrize("fractions, match", [
    ((0.8, 0.1, 0.2), "sum to"),
    ((1.1, -0.1, 0.0), "non-negative"),
    ((0.5, 0.5), "three numbers"),
    ((0.8, float("nan"), 0.2), "non-negative"),
    ("abc", "three numbers"),
])
def test_assign_splits_bad_fractions(fractions, match):
    with pytest.raises(ValueError, match=match):
        assign_splits(["a", "b", "c"], fractions)


def test_assign_splits_refuses_duplicate_ids():
    with pytest.raises(ValueError, match="twice: a"):
        assign_splits(["a", "b", "a"])


# ---------------------------------------------------------------- writers

def test_written_dataset_is_valid(base):
    assert check_dataset(base) == []
    manifest = _manifest(base)
    assert manifest["format"] == "real2sim-branches dataset" and manifest["format_version"] == 1
    assert manifest["views"] == VIEWS and manifest["seed"] == 7
    assert manifest["parameters"] == {"scanner": "synthetic", "noise_m": 0.002}
    assert [t["tree_id"] for t in manifest["trees"]] == TREES
    assert manifest["trees"][0]["source"] == "test"
    index = json.loads((base / "branches.json").read_text())
    assert len(index) == 1 and index[0]["taxonomy_id"] == TAX
    assert sum(len(index[0][s]) for s in ("train", "val", "test")) == 8
    assert not list(base.rglob("*.tmp-*"))
    assert read_layout(base) == DatasetLayout(base, "branches")
    assert read_plan(base)["split"] == manifest["split"]


def test_write_sample_refuses_bad_arrays(tmp_path):
    layout = DatasetLayout(tmp_path, "branches")
    rng = np.random.default_rng(1)
    views, complete, skeleton = random_views(rng), rng.normal(size=(16384, 3)), random_skeleton(rng)
    with pytest.raises(ValueError, match="complete"):
        write_sample(layout, "train", "t_b000", views, complete[:100], *skeleton)
    with pytest.raises(ValueError, match="unit"):
        write_sample(layout, "train", "t_b000", views, complete, skeleton[0], skeleton[1], skeleton[2] * 2)
    bad = [(np.full((3, 3), np.nan), random_labels(rng, 3))]
    with pytest.raises(ValueError, match="non-finite"):
        write_sample(layout, "train", "t_b000", bad, complete, *skeleton)
    with pytest.raises(ValueError, match="missing ghost"):
        write_sample(layout, "train", "t_b000", [(np.zeros((2, 3)), {"branch_id": [0, 0], "station_id": [0, 0]})],
                     complete, *skeleton)
    with pytest.raises(ValueError, match="station_id"):
        labels = random_labels(rng, 2) | {"station_id": np.array([0, 300])}
        write_sample(layout, "train", "t_b000", [(np.zeros((2, 3)), labels)], complete, *skeleton)
    assert not (tmp_path / "train").exists()  # nothing written before validation


def test_write_samples_record_needs_the_samples_on_disk(tmp_path):
    layout = DatasetLayout(tmp_path, "branches")
    with pytest.raises(ValueError, match="t_b000"):
        write_samples_record(layout, "t", {"split": "train", "samples": ["t_b000"]})
    with pytest.raises(ValueError, match="split"):
        write_samples_record(layout, "t", {"split": "training", "samples": []})


# ---------------------------------------------------------------- merge

def test_merge_is_idempotent_and_deterministic(base, copy, tmp_path):
    before = {name: (copy / name).read_bytes() for name in ("manifest.json", "branches.json")}
    merge(copy)
    assert {name: (copy / name).read_bytes() for name in before} == before
    (copy / "manifest.json").unlink()
    (copy / "branches.json").unlink()
    merge(DatasetLayout(copy, "branches"))
    assert {name: (copy / name).read_bytes() for name in before} == before
    other = tmp_path / "rebuilt"
    build_dataset(other)
    assert {name: (other / name).read_bytes() for name in before} == before


def test_merge_refuses_missing_trees(copy):
    (copy / "manifest.json").unlink()
    (copy / "trees/t2/samples.json").unlink()
    with pytest.raises(DatasetError, match="t2"):
        merge(copy)
    assert not (copy / "manifest.json").exists()


def test_merge_refuses_records_that_disagree_with_the_plan(copy):
    record_path = copy / "trees/t1/samples.json"
    record = json.loads(record_path.read_text())
    record["split"] = next(s for s in ("train", "val", "test") if s != record["split"])
    record_path.write_text(json.dumps(record))
    with pytest.raises(DatasetError, match="t1"):
        merge(copy)


def _record_engines(root: Path, engines: dict) -> None:
    for tree, engine in engines.items():
        path = root / "trees" / tree / "samples.json"
        path.write_text(json.dumps({**json.loads(path.read_text()), RAY_ENGINE_RECORD: engine}))


def test_merge_keeps_one_ray_engine_per_tree_and_refuses_a_mix_naming_the_fewer(copy):
    _record_engines(copy, {"t0": "embree", "t1": "embree", "t2": "embree"})  # t3's record predates the field
    merge(copy)
    assert {t["tree_id"]: t.get(RAY_ENGINE_RECORD) for t in _manifest(copy)["trees"]} == {
        "t0": "embree", "t1": "embree", "t2": "embree", "t3": None}
    before = (copy / "manifest.json").read_bytes()
    _record_engines(copy, {"t1": "bvhtree", "t3": "bvhtree"})
    with pytest.raises(DatasetError) as refused:
        merge(copy)
    assert str(refused.value) == ("trees t1, t3: scanned with ray engine bvhtree, the other 2 with embree; rebuild "
                                  "them where embree is installed, or every tree with one engine (--engine)")
    assert (copy / "manifest.json").read_bytes() == before


def test_merge_checks_the_existing_manifest(copy):
    (copy / "dataset.json").unlink()
    merge(copy)  # the manifest alone says which trees belong
    manifest = _manifest(copy)
    tree = manifest["split"]["train"].pop()
    manifest["split"]["val"].append(tree)
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match=tree):
        merge(copy)


def test_merge_without_plan_or_manifest(tmp_path):
    with pytest.raises(DatasetError, match="dataset.json"):
        merge(tmp_path)


# ---------------------------------------------------------------- validator: each corruption is named

def _partial(root: Path, sid: str, split: str = "train", view: int = 0) -> Path:
    return root / split / "partial" / TAX / sid / f"{view:02d}.pcd"


def test_check_missing_view(copy):
    sid = _a_sample(copy)
    path = _partial(copy, sid, view=1)
    path.unlink()
    problems = check_dataset(copy)
    assert _names(problems, f"train/partial/{TAX}/{sid}/01.pcd: view 1 of 2 is missing")


def test_check_stray_sample_folder(copy):
    stray = copy / "test" / "partial" / TAX / "zz_b000"
    stray.mkdir()
    problems = check_dataset(copy)
    assert _names(problems, f"test/partial/{TAX}/zz_b000: sample zz_b000 is on disk but not in branches.json")


def test_check_stray_files(copy):
    (copy / "val" / "complete" / TAX / "zz_b001.pcd").write_bytes(b"")
    (copy / "val" / "skeleton" / TAX / "notes.txt").write_text("hi")
    problems = check_dataset(copy)
    assert _names(problems, f"val/complete/{TAX}/zz_b001.pcd: sample zz_b001 is on disk")
    assert _names(problems, f"val/skeleton/{TAX}/notes.txt: unexpected file")


def test_check_nan_in_partial(copy):
    sid = _a_sample(copy)
    points = np.zeros((4, 3))
    points[2, 1] = np.nan
    rng = np.random.default_rng(2)
    labels = {k: v.astype(np.int32 if k == "branch_id" else np.uint8) for k, v in random_labels(rng, 4).items()}
    write_pcd(_partial(copy, sid), points, labels)
    problems = check_dataset(copy)
    assert _names(problems, f"train/partial/{TAX}/{sid}/00.pcd: 1 point has non-finite coordinates")


def test_check_empty_partial(copy):
    sid = _a_sample(copy, "val")
    empty = {"branch_id": np.zeros(0, np.int32), "station_id": np.zeros(0, np.uint8), "ghost": np.zeros(0, np.uint8)}
    write_pcd(_partial(copy, sid, "val"), np.zeros((0, 3)), empty)
    problems = check_dataset(copy)
    assert _names(problems, f"val/partial/{TAX}/{sid}/00.pcd: holds 0 points")


def test_check_partial_label_dtype(copy):
    sid = _a_sample(copy)
    labels = {"branch_id": np.zeros(3, np.int64), "station_id": np.zeros(3, np.uint8)}
    write_pcd(_partial(copy, sid), np.zeros((3, 3)), labels)
    problems = check_dataset(copy)
    assert _names(problems, f"{sid}/00.pcd: field 'branch_id' is int64, expected int32")
    assert _names(problems, f"{sid}/00.pcd: field 'ghost' is missing")


def test_check_wrong_complete_shape(copy):
    sid = _a_sample(copy, "test")
    write_pcd(copy / "test" / "complete" / TAX / f"{sid}.pcd", np.zeros((16000, 3)))
    problems = check_dataset(copy)
    assert _names(problems, f"test/complete/{TAX}/{sid}.pcd: shape (16000, 3), expected (16384, 3)")


def test_check_non_unit_direction(copy):
    sid = _a_sample(copy)
    path = copy / "train" / "skeleton" / TAX / f"{sid}.npz"
    with np.load(path) as npz:
        arrays = dict(npz)
    arrays["directions"][5] *= 1.01
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    path.write_bytes(buffer.getvalue())
    problems = check_dataset(copy)
    assert _names(problems, f"train/skeleton/{TAX}/{sid}.npz: 1 of 100 directions are not unit length")


def test_check_skeleton_dtype_and_shape(copy):
    sid = _a_sample(copy)
    path = copy / "train" / "skeleton" / TAX / f"{sid}.npz"
    with np.load(path) as npz:
        arrays = dict(npz)
    arrays["radii"] = arrays["radii"][:99].astype(np.float64)
    np.savez(path, **arrays)
    problems = check_dataset(copy)
    assert _names(problems, f"{sid}.npz: 'radii' has shape (99,), expected (100,)")
    assert _names(problems, f"{sid}.npz: 'radii' is float64, expected float32")


def test_check_tree_in_two_splits_in_manifest(copy):
    manifest = _manifest(copy)
    tree = manifest["split"]["train"][0]
    manifest["split"]["val"].append(tree)
    (copy / "manifest.json").write_text(json.dumps(manifest))
    problems = check_dataset(copy)
    assert _names(problems, f"manifest.json: tree '{tree}' is in two splits, train and val")


def test_check_tree_samples_in_two_index_splits(copy):
    index = json.loads((copy / "branches.json").read_text())
    sid = _a_sample(copy)
    index[0]["train"].remove(sid)
    index[0]["test"].append(sid)
    (copy / "branches.json").write_text(json.dumps(index))
    problems = check_dataset(copy)
    assert _names(problems, f"branches.json: sample {sid} is in test, but its tree")
    assert _names(problems, "branches.json: tree") and _names(problems, "samples in 2 splits")


def test_check_index_sample_missing_from_disk(copy):
    sid = _a_sample(copy)
    shutil.rmtree(copy / "train" / "partial" / TAX / sid)
    (copy / "train" / "complete" / TAX / f"{sid}.pcd").unlink()
    (copy / "train" / "skeleton" / TAX / f"{sid}.npz").unlink()
    problems = check_dataset(copy)
    assert _names(problems, f"train/partial/{TAX}/{sid}: partial views folder is missing")
    assert _names(problems, f"train/complete/{TAX}/{sid}.pcd: missing")
    assert _names(problems, f"train/skeleton/{TAX}/{sid}.npz: missing")


def test_check_index_sample_of_no_tree(copy):
    index = json.loads((copy / "branches.json").read_text())
    index[0]["val"].append("ghost_b000")
    (copy / "branches.json").write_text(json.dumps(index))
    problems = check_dataset(copy)
    assert _names(problems, "branches.json: sample ghost_b000 (val) belongs to no tree of manifest.json")


def test_check_manifest_sample_missing_from_index(copy):
    index = json.loads((copy / "branches.json").read_text())
    sid = index[0]["train"].pop()
    (copy / "branches.json").write_text(json.dumps(index))
    problems = check_dataset(copy)
    assert _names(problems, f"branches.json: sample {sid} of tree")
    assert _names(problems, f"train/partial/{TAX}/{sid}: sample {sid} is on disk but not in")


def test_check_taxonomy_mismatch(copy):
    index = json.loads((copy / "branches.json").read_text())
    index[0]["taxonomy_id"] = "pear_branch"
    (copy / "branches.json").write_text(json.dumps(index))
    assert _names(check_dataset(copy), "branches.json: taxonomy_id is 'pear_branch'")


def test_check_missing_or_broken_manifest(copy):
    (copy / "branches.json").write_text("[{")
    assert _names(check_dataset(copy), "branches.json: not readable JSON")
    (copy / "manifest.json").unlink()
    assert check_dataset(copy) == ["manifest.json: missing"]


def test_check_leftover_temporary_file(copy):
    sid = _a_sample(copy)
    (copy / "train" / "complete" / TAX / f"{sid}.pcd.tmp-123-456").write_bytes(b"")
    assert _names(check_dataset(copy), f"{sid}.pcd.tmp-123-456: leftover temporary file")


# ---------------------------------------------------------------- command line

def test_cli_check_ok(base, capsys):
    assert main(["check", str(base)]) == 0
    assert capsys.readouterr().out.strip() == "OK: 8 samples (train 4, val 2, test 2), 2 views"


def test_cli_check_problems(copy, capsys):
    sid = _a_sample(copy)
    _partial(copy, sid, view=1).unlink()
    assert main(["check", str(copy)]) == 1
    out = capsys.readouterr().out
    assert f"{sid}/01.pcd: view 1 of 2 is missing" in out
    assert "OK:" not in out


def test_cli_merge(copy, capsys):
    (copy / "manifest.json").unlink()
    assert main(["merge", str(copy)]) == 0
    assert capsys.readouterr().out.strip() == "OK: 8 samples (train 4, val 2, test 2), 2 views"
    (copy / "trees/t3/samples.json").unlink()
    assert main(["merge", str(copy)]) == 1
    assert "t3" in capsys.readouterr().err


def test_cli_usage_errors(capsys):
    with pytest.raises(SystemExit) as exc:
        main([])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        main(["frobnicate", "x"])
    assert exc.value.code == 2


def test_module_runs_as_a_script(base):
    done = subprocess.run([sys.executable, "-m", "real2sim.dataset", "check", str(base)],
                          cwd=REPOSITORY_ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("OK: 8 samples")
