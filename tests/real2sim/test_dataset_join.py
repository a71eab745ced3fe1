"""Tests for real2sim.dataset_join: ids, splits, links, renamed tree files, refusals, resume and the CLI."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

import real2sim.dataset_join as dataset_join
from real2sim.dataset import DatasetError, check_dataset, main
from real2sim.dataset_join import join_datasets
from real2sim.orchard_generator import generate_tree
from real2sim.qsm import read_qsm
from real2sim.qsm_native import write_native_csv

from dataset_samples import TAX, build_dataset


def _manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


def _index(root: Path) -> dict:
    return json.loads((root / f"{_manifest(root)['name']}.json").read_text())[0]


def _add_tree_files(root: Path) -> None:
    """Give every tree folder the files a generated dataset has that name the tree: tree.json and the QSM CSV."""
    for tree in _manifest(root)["trees"]:
        folder = root / "trees" / tree["tree_id"]
        (folder / "tree.json").write_text(json.dumps({"tree_id": tree["tree_id"], "branches": []}, indent=1))
        write_native_csv(folder / "skeletal_spheres.csv", [generate_tree(tree["tree_id"], 5).qsm_spheres])
        (folder / "scans").mkdir()
        (folder / "scans" / "00.ply").write_bytes(b"scan of " + tree["tree_id"].encode())


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> tuple[Path, Path]:
    """Two valid datasets with the same tree ids (t0..t3): "first" (seed 7) and "more" (seed 11)."""
    folder = tmp_path_factory.mktemp("sources")
    first, more = folder / "first", folder / "more"
    build_dataset(first, name="first", seed=7)
    build_dataset(more, name="more", seed=11)
    _add_tree_files(more)
    return first, more


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_the_first_keeps_its_ids_and_splits_and_the_others_join_train_prefixed(sources, tmp_path):
    first, more = sources
    before = _files(first), _files(more)
    manifest = join_datasets(tmp_path / "joined", first, [more], progress=False)
    out = tmp_path / "joined"
    assert check_dataset(out) == []
    assert manifest["name"] == "joined" and manifest["views"] == 2 and manifest["seed"] is None
    index, a, b = _index(out), _index(first), _index(more)
    assert index["val"] == a["val"] and index["test"] == a["test"]
    assert index["train"] == sorted(a["train"] + ["more_" + s for split in ("train", "val", "test") for s in b[split]])
    assert manifest["split"]["train"] == sorted(_manifest(first)["split"]["train"] + ["more_t0", "more_t1", "more_t2",
                                                                                      "more_t3"])
    join = manifest["parameters"]["join"]
    assert join["into"] == "train"
    assert [(s["name"], s["seed"], s["prefix"], s["into"], s["trees"]) for s in join["sources"]] == [
        ("first", 7, "", "own", 4), ("more", 11, "more_", "train", 4)]
    assert (_files(first), _files(more)) == before  # the sources are untouched


def test_sample_files_are_hard_links_of_the_sources_or_copies(sources, tmp_path):
    first, more = sources
    sid = _index(more)["val"][0]
    source_file = more / "val" / "complete" / TAX / f"{sid}.pcd"
    linked = join_datasets(tmp_path / "linked", first, [more], progress=False)
    copied = join_datasets(tmp_path / "copied", first, [more], copy=True, progress=False)
    assert _manifest(tmp_path / "linked") == linked and _manifest(tmp_path / "copied")["trees"] == copied["trees"]
    in_linked = tmp_path / "linked" / "train" / "complete" / TAX / f"more_{sid}.pcd"
    in_copied = tmp_path / "copied" / "train" / "complete" / TAX / f"more_{sid}.pcd"
    assert os.stat(in_linked).st_ino == os.stat(source_file).st_ino
    assert os.stat(in_copied).st_ino != os.stat(source_file).st_ino
    assert in_copied.read_bytes() == source_file.read_bytes()
    scans = tmp_path / "linked" / "trees" / "more_t0" / "scans" / "00.ply"
    assert scans.read_bytes() == b"scan of t0"


def test_a_renamed_trees_records_say_its_new_id_and_split(sources, tmp_path):
    first, more = sources
    join_datasets(tmp_path / "joined", first, [more], progress=False)
    source_tree = next(t for t in _manifest(more)["trees"] if t["split"] == "test")
    old_id = source_tree["tree_id"]
    folder = tmp_path / "joined" / "trees" / f"more_{old_id}"
    record = json.loads((folder / "samples.json").read_text())
    assert record["tree_id"] == f"more_{old_id}" and record["split"] == "train"
    assert record["samples"] == ["more_" + s for s in source_tree["samples"]]
    assert record["source"] == "test" and record["branch_count"] == 2  # the rest of the record stays
    assert json.loads((folder / "tree.json").read_text())["tree_id"] == f"more_{old_id}"
    joined_qsm = read_qsm(folder / "skeletal_spheres.csv")[0]
    source_qsm = read_qsm(more / "trees" / old_id / "skeletal_spheres.csv")[0]
    assert joined_qsm.tree_id == f"more_{old_id}" and source_qsm.tree_id == old_id
    joined_rows = (folder / "skeletal_spheres.csv").read_text().splitlines()
    source_rows = (more / "trees" / old_id / "skeletal_spheres.csv").read_text().splitlines()
    assert joined_rows[0] == source_rows[0] and joined_rows[0].startswith("tree_id,")
    assert joined_rows[1:] == ["more_" + row for row in source_rows[1:]]  # every other cell as written


@pytest.mark.parametrize("into", ["own", "val"])
def test_into_own_keeps_the_others_splits_and_into_val_moves_them(sources, tmp_path, into):
    first, more = sources
    manifest = join_datasets(tmp_path / "joined", first, [more], into=into, name="both", progress=False)
    index, a, b = _index(tmp_path / "joined"), _index(first), _index(more)
    assert manifest["name"] == "both" and (tmp_path / "joined" / "both.json").is_file()
    if into == "own":
        assert all(index[s] == sorted(a[s] + ["more_" + x for x in b[s]]) for s in ("train", "val", "test"))
    else:
        assert index["train"] == a["train"] and index["test"] == a["test"]
        assert index["val"] == sorted(a["val"] + ["more_" + x for s in ("train", "val", "test") for x in b[s]])


def test_three_sources_get_one_prefix_each(sources, tmp_path):
    first, more = sources
    third = tmp_path / "third"
    build_dataset(third, name="third", trees=["t0", "t9"], seed=3)
    manifest = join_datasets(tmp_path / "joined", first, [more, third], progress=False)
    trees = {t["tree_id"] for t in manifest["trees"]}
    assert trees == {"t0", "t1", "t2", "t3", "more_t0", "more_t1", "more_t2", "more_t3", "third_t0", "third_t9"}


def test_refuses_sources_whose_views_differ_naming_both(sources, tmp_path):
    first, _ = sources
    three_views = tmp_path / "three_views"
    build_dataset(three_views, name="three_views", views=3, seed=2)
    with pytest.raises(DatasetError, match=f"{three_views}: 3 views per sample, {first} has 2"):
        join_datasets(tmp_path / "joined", first, [three_views], progress=False)
    assert not (tmp_path / "joined").exists()


def test_refuses_a_source_that_fails_its_check_naming_it_and_the_problem(sources, tmp_path):
    first, more = sources
    broken = Path(shutil.copytree(more, tmp_path / "broken"))
    sid = _index(broken)["train"][0]
    (broken / "train" / "complete" / TAX / f"{sid}.pcd").unlink()
    with pytest.raises(DatasetError, match=rf"{broken}: cannot be joined, it has 1 problem") as caught:
        join_datasets(tmp_path / "joined", first, [broken], progress=False)
    assert f"train/complete/{TAX}/{sid}.pcd: missing" in str(caught.value)
    assert f"python -m real2sim.dataset check {broken}" in str(caught.value)


def test_refuses_two_sources_of_one_name_and_a_source_named_twice(sources, tmp_path):
    first, more = sources
    twin = Path(shutil.copytree(more, tmp_path / "twin"))
    with pytest.raises(DatasetError, match=f"{twin}: tree t0 would be more_t0, which {more} already has"):
        join_datasets(tmp_path / "joined", first, [more, twin], progress=False)
    with pytest.raises(ValueError, match="a dataset is named twice"):
        join_datasets(tmp_path / "joined", first, [more, more], progress=False)
    with pytest.raises(ValueError, match="at least two datasets"):
        join_datasets(tmp_path / "joined", first, [], progress=False)


def test_refuses_an_out_folder_that_holds_something_else(sources, tmp_path):
    first, more = sources
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="not empty and holds no dataset.json"):
        join_datasets(occupied, first, [more], progress=False)
    with pytest.raises(DatasetError, match="another dataset's or another join's plan"):
        join_datasets(more, first, [more], progress=False)  # OUT is a source, with that source's plan
    join_datasets(tmp_path / "joined", first, [more], progress=False)
    with pytest.raises(DatasetError, match="another dataset's or another join's plan"):
        join_datasets(tmp_path / "joined", first, [more], into="own", progress=False)
    assert (occupied / "notes.txt").read_text() == "mine"


def test_a_stopped_join_resumes_to_the_same_bytes(sources, tmp_path, monkeypatch):
    first, more = sources
    join_datasets(tmp_path / "whole", first, [more], name="joined", progress=False)
    calls, join_tree = [], dataset_join._join_tree

    def stop_at_the_sixth_tree(*args, **kwargs):
        calls.append(args[2])
        if len(calls) == 6:
            raise KeyboardInterrupt
        return join_tree(*args, **kwargs)

    monkeypatch.setattr(dataset_join, "_join_tree", stop_at_the_sixth_tree)
    with pytest.raises(KeyboardInterrupt):
        join_datasets(tmp_path / "stopped", first, [more], name="joined", progress=False)
    assert not (tmp_path / "stopped" / "manifest.json").exists()
    calls.clear()
    join_datasets(tmp_path / "stopped", first, [more], name="joined", progress=False)
    assert len(calls) == 3  # the five finished trees are not joined again
    assert _files(tmp_path / "stopped") == _files(tmp_path / "whole")


def test_the_command_line_joins_and_reports_errors(sources, tmp_path, capsys):
    first, more = sources
    assert main(["join", str(tmp_path / "joined"), str(first), str(more), "--into", "own", "--no-progress"]) == 0
    assert "OK: 16 samples (train" in capsys.readouterr().out
    assert main(["join", str(tmp_path / "again"), str(first), str(tmp_path / "missing"), "--no-progress"]) == 1
    assert f"join failed: {tmp_path / 'missing'}: cannot be joined" in capsys.readouterr().err
