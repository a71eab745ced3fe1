"""The dataset plan's split by tree, with the held-out trees drawn among the first N (--held-out-from-first)."""

from __future__ import annotations

import sys
from types import SimpleNamespace

import pytest

bpy = pytest.importorskip("bpy")

import headless.dataset_run  # noqa: E402
from headless.dataset_run import DatasetRun, PlanMismatchError, layout_for  # noqa: E402
from headless.generate import parse_arguments  # noqa: E402
from headless.ray_engines import resolve_engine  # noqa: E402
from real2sim.config import BuildConfig  # noqa: E402
from real2sim.dataset import assign_splits, split_lists  # noqa: E402
from real2sim.dataset_config import DatasetConfig  # noqa: E402

pytestmark = pytest.mark.blender


def jobs_of(count: int) -> list:
    return [SimpleNamespace(spheres=SimpleNamespace(tree_id=f"tree_{k:03d}")) for k in range(count)]


def dataset_run(root, held_out_from_first=None, engine="auto") -> DatasetRun:
    config = DatasetConfig(views=2)
    return DatasetRun(layout_for(root, None, config), BuildConfig(), config, 100, engine, held_out_from_first)


def test_later_trees_all_train_and_the_first_keep_the_smaller_datasets_split(tmp_path):
    split = dataset_run(tmp_path, 16).plan(jobs_of(36))["split"]
    small = dataset_run(tmp_path).plan(jobs_of(16))["split"]
    assert small == assign_splits([f"tree_{k:03d}" for k in range(16)], (0.8, 0.1, 0.1), 100)
    assert {t: split[t] for t in small} == small
    assert {split[f"tree_{k:03d}"] for k in range(16, 36)} == {"train"}
    assert len(split_lists(split)["val"]) == len(split_lists(small)["val"]) >= 1
    assert split_lists(split)["test"] == split_lists(small)["test"] != []


def test_without_the_option_every_tree_can_be_held_out(tmp_path):
    split = dataset_run(tmp_path).plan(jobs_of(36))["split"]
    assert split == dataset_run(tmp_path, 36).plan(jobs_of(36))["split"]
    assert split != dataset_run(tmp_path, 16).plan(jobs_of(36))["split"]


@pytest.mark.parametrize("first", [0, 37])
def test_a_count_outside_the_trees_is_refused(tmp_path, first):
    with pytest.raises(ValueError, match=f"--held-out-from-first {first}: must be 1 to 36"):
        dataset_run(tmp_path, first).plan(jobs_of(36))


def test_a_rerun_with_another_count_is_refused(tmp_path):
    dataset_run(tmp_path, 16).start(jobs_of(36))
    assert dataset_run(tmp_path, 16).start(jobs_of(36))["split"] == split_lists(
        dataset_run(tmp_path, 16).plan(jobs_of(36))["split"])
    with pytest.raises(PlanMismatchError, match="other split"):
        dataset_run(tmp_path, 20).start(jobs_of(36))


def test_the_option_needs_views():
    assert parse_arguments(["--trees", "4", "--views", "2", "--held-out-from-first", "3"]).held_out_from_first == 3
    with pytest.raises(SystemExit):
        parse_arguments(["--trees", "4", "--held-out-from-first", "3"])


def test_a_dataset_grows_in_place_when_the_run_only_adds_training_trees(tmp_path):
    from real2sim.dataset import read_plan

    small = dataset_run(tmp_path).start(jobs_of(16))["split"]
    (tmp_path / "manifest.json").write_text("{}")  # the smaller dataset's merge, which the grown one rebuilds
    grown = dataset_run(tmp_path, 16).start(jobs_of(36))["split"]
    assert not (tmp_path / "manifest.json").exists()
    assert grown == split_lists(dataset_run(tmp_path, 16).plan(jobs_of(36))["split"]) == read_plan(tmp_path)["split"]
    assert len(grown["train"]) == len(small["train"]) + 20 and grown["test"] == small["test"]
    (tmp_path / "manifest.json").write_text("{}")
    assert dataset_run(tmp_path, 16).start(jobs_of(36))["split"] == grown  # a rerun resumes: nothing is dropped
    assert (tmp_path / "manifest.json").exists()
    with pytest.raises(PlanMismatchError, match="other split"):  # dropping training trees is not growing
        dataset_run(tmp_path, 16).start(jobs_of(30))
    with pytest.raises(PlanMismatchError, match="other split"):  # nor is holding out other trees
        dataset_run(tmp_path).start(jobs_of(40))


def test_a_tree_scanned_by_another_ray_engine_is_not_this_runs(tmp_path, monkeypatch):
    monkeypatch.setattr(headless.dataset_run, "job_key", lambda job, build: "one tree job")
    job = jobs_of(1)[0]
    here = resolve_engine("auto")
    other = {"embree": "bvhtree", "bvhtree": "embree"}[here]
    assert dataset_run(tmp_path).key(job) == dataset_run(tmp_path, engine=here).key(job)
    assert dataset_run(tmp_path).key(job) != dataset_run(tmp_path, engine=other).key(job)
    for name in ("embreex", "embreex.mesh_construction", "embreex.rtcore_scene"):
        monkeypatch.setitem(sys.modules, name, None)  # a machine without embree: "auto" is the BVHTree there
    assert resolve_engine("auto") == "bvhtree"
    assert dataset_run(tmp_path).key(job) == dataset_run(tmp_path, engine="bvhtree").key(job)
    with pytest.raises(ValueError, match="unknown ray-casting engine 'optix'"):
        resolve_engine("optix")
