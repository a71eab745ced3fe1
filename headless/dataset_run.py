"""A dataset run over many trees: the plan (split by tree), per-tree resume checks, the tree job, the merge."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

from headless.ray_engines import caster_factory, resolve_engine
from headless.scan_dataset import write_tree_samples
from headless.tree_job import TreeJob, job_key, run_tree_job
from real2sim.config import BuildConfig
from real2sim.dataset import (RAY_ENGINE_RECORD, DatasetLayout, assign_splits, merge, read_plan, split_lists,
                              write_plan)
from real2sim.dataset_config import DatasetConfig


class PlanMismatchError(ValueError):
    """An output folder already holds a dataset planned with other trees or settings."""


@dataclass(frozen=True)
class DatasetRun:
    """Everything a worker needs to turn a tree job into dataset samples."""

    layout: DatasetLayout
    build: BuildConfig
    dataset: DatasetConfig
    seed: int
    engine: str
    # Val and test drawn among the first N trees as an N-tree dataset draws them, the rest all
    # train: a grown training set is then evaluated on the same trees as the N-tree dataset.
    held_out_from_first: int | None = None

    def parameters(self) -> dict:
        return {"build": asdict(self.build), "dataset": asdict(self.dataset), "engine": self.engine}

    def plan(self, jobs: list[TreeJob]) -> dict:
        """The plan of this run: views, seed, parameters and the split by tree."""
        tree_ids = [j.spheres.tree_id for j in jobs]
        first = len(tree_ids) if self.held_out_from_first is None else self.held_out_from_first
        if not 1 <= first <= len(tree_ids):
            raise ValueError(f"--held-out-from-first {first}: must be 1 to {len(tree_ids)}, the number of trees")
        split = assign_splits(tree_ids[:first], self.dataset.split_fractions, self.seed)
        split.update({tree_id: "train" for tree_id in tree_ids[first:]})
        return {"views": self.dataset.views, "seed": self.seed, "parameters": self.parameters(), "split": split}

    def start(self, jobs: list[TreeJob]) -> dict:
        """Write the plan, or check that the one on disk is this run's (a rerun resumes it, a grown one extends it).

        A plan that only adds training trees to the one on disk (--held-out-from-first N on an N-tree
        dataset) replaces it: the finished trees keep their samples and the merge indexes them all anew.
        """
        plan = self.plan(jobs)
        if not self.layout.plan_path.exists():
            return write_plan(self.layout, plan)
        on_disk = read_plan(self.layout.root)
        mine = json.loads(json.dumps({**plan, "split": split_lists(plan["split"])}))
        for key in ("views", "seed", "parameters"):
            if json.dumps(on_disk[key], sort_keys=True) != json.dumps(mine[key], sort_keys=True):
                raise self._mismatch(key)
        if not _only_adds_training_trees(on_disk["split"], mine["split"]):
            raise self._mismatch("split")
        grows = set(mine["split"]["train"]) != set(on_disk["split"].get("train", []))
        return self._grow(plan) if grows else on_disk

    def _mismatch(self, key: str) -> PlanMismatchError:
        return PlanMismatchError(
            f"{self.layout.plan_path}: holds a dataset with other {key}; use a new --out or the same settings"
        )

    def _grow(self, plan: dict) -> dict:
        """Replace the plan with a grown one; the smaller dataset's manifest goes, since the merge rebuilds it."""
        self.layout.manifest_path.unlink(missing_ok=True)
        return write_plan(self.layout, plan)

    def split_of(self, tree_id: str) -> str:
        split = read_plan(self.layout.root)["split"]
        return next(name for name, trees in split.items() if tree_id in trees)

    def key(self, job: TreeJob) -> str:
        """Fingerprint of a tree's samples: the tree job, every dataset setting and the ray engine actually used."""
        # Embree and BVHTree disagree on the sub-rays that graze a silhouette, so the same plan scans
        # other points where the other engine is installed ("auto"): such a tree is not this run's.
        parameters = {**self.parameters(), "engine": resolve_engine(self.engine)}
        text = job_key(job, self.build) + json.dumps(parameters, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def is_finished(self, job: TreeJob) -> bool:
        """True when the tree's samples.json exists and was written by this run's settings."""
        try:
            record = json.loads(self.layout.samples_record_path(job.spheres.tree_id).read_text())
        except (OSError, ValueError):
            return False
        return record.get("dataset_key") == self.key(job)

    def run_job(self, job: TreeJob, save_blend: bool = False) -> None:
        """Build, sample and scan one tree, writing its samples and then its samples.json."""
        split = self.split_of(job.spheres.tree_id)
        engine = resolve_engine(self.engine)
        make_caster = caster_factory(engine)

        def scan(built, truths):
            write_tree_samples(built, truths, job.seed, self.build, self.dataset, self.layout, split, make_caster,
                               extra_record={"dataset_key": self.key(job), RAY_ENGINE_RECORD: engine})

        run_tree_job(job, self.build, self.layout.root, save_blend=save_blend, after_build=scan)

    def finish(self) -> dict:
        """Merge every tree's record into manifest.json and the PCN index."""
        return merge(self.layout.root)


def _only_adds_training_trees(old: dict, new: dict) -> bool:
    """Split lists {train, val, test}: new holds old's val and test exactly and every old training tree."""
    same = lambda name: sorted(old.get(name, [])) == sorted(new.get(name, []))  # noqa: E731
    return same("val") and same("test") and set(old.get("train", [])) <= set(new.get("train", []))


def layout_for(out: Path, name: str | None, config: DatasetConfig) -> DatasetLayout:
    """The dataset layout at out, named after the folder unless a name is given."""
    return DatasetLayout(Path(out), name or Path(out).resolve().name, taxonomy_id=config.taxonomy_id)
