"""Tests for real2sim.dataset_thin: thinned views, links to everything else, the source untouched, resume, refusals."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from real2sim.dataset import DatasetError, check_dataset, main, read_layout
from real2sim.dataset_thin import THINNING_RECORD, thin_dataset
from real2sim.io_points import read_point_attributes

from dataset_samples import build_dataset

VOXEL_M = 0.1  # the tiny dataset's views spread about 0.1 m: thinning keeps some points, not all


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("source") / "tiny"
    build_dataset(root, name="tiny", seed=7)
    return root


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _views(root: Path, split: str) -> list[Path]:
    return sorted(read_layout(root).kind_folder(split, "partial").rglob("*.pcd"))


def test_the_chosen_splits_views_keep_one_point_per_voxel_with_their_labels(source, tmp_path):
    before = _files(source)
    out = tmp_path / "thin"
    record = thin_dataset(out, source, VOXEL_M, ("test", "val"), progress=False)
    assert _files(source) == before  # the source is never written
    assert check_dataset(out) == []
    assert record["finished"] and record["views"] == len(_views(source, "test")) + len(_views(source, "val")) > 0
    assert record["median_points"]["after"] < record["median_points"]["before"]
    assert json.loads((out / THINNING_RECORD).read_text()) == record
    for split in ("test", "val"):
        for original, thinned in zip(_views(source, split), _views(out, split)):
            a, b = read_point_attributes(original), read_point_attributes(thinned)
            xyz_a, xyz_b = (np.column_stack([f[c] for c in "xyz"]) for f in (a, b))
            rows = [int(np.flatnonzero(np.all(xyz_a == point, axis=1))[0]) for point in xyz_b]
            for name in ("branch_id", "station_id", "ghost"):
                np.testing.assert_array_equal(b[name], a[name][rows])  # each kept point keeps its labels
            voxel = np.floor((xyz_a.astype(np.float64) - xyz_a.min(axis=0)) / VOXEL_M).astype(int)
            assert sorted(map(tuple, voxel[rows])) == sorted(set(map(tuple, voxel)))  # one from each voxel
    # The train split and every other file are links to the source's, byte for byte.
    for relative, data in before.items():
        if not relative.startswith(("test/partial", "val/partial")):
            assert (out / relative).read_bytes() == data
            assert os.stat(out / relative).st_ino == os.stat(source / relative).st_ino, relative


def test_a_rerun_resumes_with_the_same_bytes_and_another_folder_matches(source, tmp_path):
    first = tmp_path / "first"
    thin_dataset(first, source, VOXEL_M, progress=False)
    made = _files(first)
    (first / THINNING_RECORD).write_text(json.dumps({**json.loads((first / THINNING_RECORD).read_text()),
                                                     "finished": False}))
    next(iter(_views(first, "test"))).unlink()  # stopped part way
    thin_dataset(first, source, VOXEL_M, progress=False)
    assert _files(first) == made
    thin_dataset(tmp_path / "second", source, VOXEL_M, progress=False)
    assert _files(tmp_path / "second") == made
    other_seed = thin_dataset(tmp_path / "third", source, VOXEL_M, seed=1, progress=False)
    assert other_seed["views"] == len(_views(source, "test"))


def test_refusals_name_the_folder_and_the_problem(source, tmp_path):
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match=r"busy: not empty, and no thinning\.json"):
        thin_dataset(busy, source, VOXEL_M, progress=False)
    thin_dataset(tmp_path / "done", source, VOXEL_M, progress=False)
    with pytest.raises(DatasetError, match=r"done: holds another thinning"):
        thin_dataset(tmp_path / "done", source, 2 * VOXEL_M, progress=False)
    with pytest.raises(DatasetError, match="voxel edge must be positive"):
        thin_dataset(tmp_path / "zero", source, 0.0, progress=False)
    with pytest.raises(DatasetError, match="splits validation: choose from"):
        thin_dataset(tmp_path / "bad", source, VOXEL_M, ("validation",), progress=False)
    with pytest.raises(DatasetError, match="OUT must lie outside SOURCE"):
        thin_dataset(source / "inside", source, VOXEL_M, progress=False)
    with pytest.raises(DatasetError, match="not a valid dataset"):
        thin_dataset(tmp_path / "from_nothing", tmp_path / "busy", VOXEL_M, progress=False)
    assert not (tmp_path / "zero").exists() and not (tmp_path / "from_nothing").exists()


def test_the_command_line_thins_and_checks(source, tmp_path, capsys):
    assert main(["thin", str(tmp_path / "cli"), str(source), "--voxel-mm", "100", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "thinned" in printed and "median point spacing" in printed and "OK:" in printed
    assert main(["thin", str(tmp_path / "cli"), str(source), "--voxel-mm", "50", "--no-progress"]) == 1
    assert "holds another thinning" in capsys.readouterr().err


def test_placing_a_link_again_leaves_no_temporary_file_and_a_rewrite_leaves_the_source(tmp_path):
    from real2sim.atomic import atomic_write_bytes, place_file

    source, target = tmp_path / "a.bin", tmp_path / "out" / "a.bin"
    source.write_bytes(b"scan")
    place_file(source, target)
    place_file(source, target)  # a resumed job links the same file again
    assert sorted(p.name for p in target.parent.iterdir()) == ["a.bin"]
    assert os.stat(target).st_ino == os.stat(source).st_ino
    atomic_write_bytes(target, b"thinned")
    assert source.read_bytes() == b"scan" and target.read_bytes() == b"thinned"
    place_file(source, target, copy=True)
    assert target.read_bytes() == b"scan" and os.stat(target).st_ino != os.stat(source).st_ino
