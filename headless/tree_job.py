"""One tree from skeletal spheres to files: build in Blender, sample ground truth, write DIR/trees/<id>/."""

from __future__ import annotations

import hashlib
import io
import json
import os
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import bpy
import numpy as np

import real2sim
from headless.build_tree import build_tree, remove_tree
from real2sim.atomic import atomic_write_bytes
from real2sim.config import BuildConfig
from real2sim.dataset import TREE_RECORD
from real2sim.ground_truth import BranchGroundTruth, branch_ground_truth
from real2sim.io_mesh import write_ply_mesh
from real2sim.io_points import write_pcd
from real2sim.polyline import arc_length_m
from real2sim.qsm_native import native_csv_text, write_native_csv
from real2sim.skeleton import SkeletalSpheres


@dataclass(frozen=True)
class TreeJob:
    """What to build: the spheres, where they came from, and extra sphere sets to keep beside them."""

    spheres: SkeletalSpheres
    source: str
    seed: int
    true_spheres: SkeletalSpheres | None = None  # the noise-free skeleton of a generated tree


def tree_folder(out_dir: Path, tree_id: str) -> Path:
    return out_dir / "trees" / tree_id


def job_key(job: TreeJob, config: BuildConfig) -> str:
    """A fingerprint of everything that decides a tree's files; a finished tree with the same key is skipped."""
    text = native_csv_text([job.spheres]) + json.dumps(asdict(config), sort_keys=True) + str(job.seed)
    return hashlib.sha256((text + real2sim.__version__).encode()).hexdigest()[:16]


def is_finished(out_dir: Path, job: TreeJob, config: BuildConfig) -> bool:
    """True when the tree's record exists and was written for the same inputs and settings."""
    record = tree_folder(out_dir, job.spheres.tree_id) / TREE_RECORD
    try:
        return json.loads(record.read_text())["job_key"] == job_key(job, config)
    except (OSError, ValueError, KeyError):
        return False


def ground_truth_seed(job: TreeJob) -> np.random.SeedSequence:
    """Sampling seed from the run seed and the tree id, so a tree samples alike in any worker or order."""
    return np.random.SeedSequence([job.seed, zlib.crc32(job.spheres.tree_id.encode())])


def run_tree_job(job: TreeJob, config: BuildConfig, out_dir: Path, save_blend: bool = False,
                 after_build=None) -> dict:
    """Build one tree and write its files; returns the tree record written to tree.json.

    after_build(built, truths), when given, runs on the built tree before it leaves the scene
    (the dataset writer scans it there).
    """
    folder = tree_folder(out_dir, job.spheres.tree_id)
    (folder / "branches").mkdir(parents=True, exist_ok=True)
    built = build_tree(job.spheres, config)
    try:
        rng = np.random.default_rng(ground_truth_seed(job))
        truths = [
            branch_ground_truth(job.spheres.tree_id, built.plans, built.meshes, axis.axis_id, config, rng)
            for axis in job.spheres.primary_branches
        ]
        write_native_csv(folder / "skeletal_spheres.csv", [job.spheres])
        if job.true_spheres is not None:
            write_native_csv(folder / "skeletal_spheres_true.csv", [job.true_spheres])
        vertices, triangles, branch_ids = built.combined_mesh()
        write_ply_mesh(folder / "tree.ply", vertices, triangles, face_attributes={"branch_id": branch_ids})
        for truth in truths:
            _write_branch(folder / "branches" / str(truth.branch_id), truth)
        if save_blend:
            _save_blend(folder / "tree.blend")
        record = _tree_record(job, config, built.plans, truths, len(triangles))
        atomic_write_bytes(folder / TREE_RECORD, json.dumps(record, indent=1).encode())
        if after_build is not None:
            after_build(built, truths)
    finally:
        remove_tree(built)
    return record


def _write_branch(folder: Path, truth: BranchGroundTruth) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    write_pcd(folder / "complete.pcd", truth.complete_m)
    buffer = io.BytesIO()
    np.savez(buffer, centers=truth.skeleton_centers_m, radii=truth.skeleton_radii_m,
             directions=truth.skeleton_directions)
    atomic_write_bytes(folder / "skeleton.npz", buffer.getvalue())


def _save_blend(path: Path) -> None:
    temporary = path.with_name(path.stem + f".tmp-{os.getpid()}.blend")
    bpy.ops.wm.save_as_mainfile(filepath=str(temporary), copy=True, compress=True)
    os.replace(temporary, path)


def _tree_record(job: TreeJob, config: BuildConfig, plans, truths: list[BranchGroundTruth], face_count: int) -> dict:
    return {
        "tree_id": job.spheres.tree_id,
        "source": job.source,
        "seed": job.seed,
        "job_key": job_key(job, config),
        "real2sim_version": real2sim.__version__,
        "blender_version": bpy.app.version_string,
        "build_config": asdict(config),
        "frame": "branch-local: origin at the junction (origin_m, world frame), world axes, z up, metres",
        "axis_count": len(plans),
        "face_count": face_count,
        "branches": [
            {
                "branch_id": t.branch_id,
                "parent_axis_id": t.parent_axis_id,
                "origin_m": [float(x) for x in t.origin_m],
                "base_radius_m": float(plans[t.branch_id].radii_m[0]),
                "length_m": float(arc_length_m(plans[t.branch_id].points_m)[-1]),
                "skeleton_points": len(t.skeleton_radii_m),
                "complete_points": len(t.complete_m),
            }
            for t in truths
        ],
    }
