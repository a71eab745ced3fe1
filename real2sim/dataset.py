"""The branch dataset on disk (DESIGN 4.2): layout, tree splits, PCN index, manifest, merge and validator.

    python -m real2sim.dataset check DIR    validate DIR; list every problem and exit 1 if any
    python -m real2sim.dataset merge DIR    write manifest.json and <name>.json from trees/*/samples.json, then check
    python -m real2sim.dataset join OUT FIRST OTHER... [--into SPLIT]
                                            one dataset of several (real2sim.dataset_join), then check
    python -m real2sim.dataset thin OUT SOURCE --voxel-mm V [--splits test ...]
                                            SOURCE with sparser views (real2sim.dataset_thin), then check

Layout (PCN-compatible, so PoinTr-family loaders read it)::

    OUT/dataset.json                                    the plan: written when a run starts
    OUT/manifest.json                                   format, versions, parameters, split, per-tree records
    OUT/<name>.json                                     PCN index [{taxonomy_id, taxonomy_name, train, val, test}]
    OUT/<split>/partial/<tax>/<sample_id>/<v:02d>.pcd   view v: N_v x 3 float32 + branch_id, station_id, ghost
    OUT/<split>/complete/<tax>/<sample_id>.pcd          16384 x 3 float32
    OUT/<split>/skeleton/<tax>/<sample_id>.npz          centers (100, 3), radii (100,), directions (100, 3) float32
    OUT/trees/<tree_id>/samples.json                    the tree's record, written once its samples all are

Coordinates are metres. Splits are by tree, so no tree (and no branch of it) is in two
splits. A cluster run writes the plan, runs ``--shard i/n`` tree jobs, then ``merge``.
numpy-only (runs inside Blender).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import operator
import os
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import __version__
from .atomic import atomic_write_bytes
from .io_points import PointCloudFormatError, read_point_attributes, write_pcd

__all__ = [
    "DatasetError",
    "DatasetLayout",
    "sample_id",
    "split_counts",
    "assign_splits",
    "split_lists",
    "write_sample",
    "write_samples_record",
    "write_plan",
    "read_plan",
    "read_layout",
    "pcn_index",
    "merge",
    "RAY_ENGINE_RECORD",
    "SAMPLES_RECORD",
    "TREE_RECORD",
    "check_dataset",
    "summary_line",
    "main",
]

FORMAT = "real2sim-branches dataset"
FORMAT_VERSION = 1
PLAN_FORMAT = "real2sim-branches dataset plan"
SPLITS = ("train", "val", "test")
COMPLETE_POINTS = 16384
SKELETON_POINTS = 100
UNIT_TOLERANCE = 1e-3  # |direction| may differ from 1 by this much (float32 rounding and resampling)
PARTIAL_LABELS = {"branch_id": np.dtype(np.int32), "station_id": np.dtype(np.uint8), "ghost": np.dtype(np.uint8)}
SKELETON_SHAPES = {"centers": (SKELETON_POINTS, 3), "radii": (SKELETON_POINTS,),
                   "directions": (SKELETON_POINTS, 3)}
MANIFEST_FILE = "manifest.json"
PLAN_FILE = "dataset.json"
SAMPLES_RECORD = "samples.json"
TREE_RECORD = "tree.json"  # a tree's build record; headless.tree_job writes it last, so it marks a finished build
# A tree's samples.json names the ray caster that scanned it: one dataset is scanned by one engine.
RAY_ENGINE_RECORD = "ray_engine"
_RESERVED_NAMES = ("manifest", "dataset")  # <name>.json must not overwrite manifest.json or the plan
_TEMP_MARK = ".tmp-"  # see real2sim.atomic.temp_path_for


class DatasetError(ValueError):
    """A dataset or plan on disk is inconsistent; the message names the file and the problem."""


# --------------------------------------------------------------------------- layout and ids

def _name_problem(what: str, value) -> str | None:
    # Ids become file and folder names: refuse anything that would leave or confuse the layout.
    if (not isinstance(value, str) or not value or value in (".", "..") or value != value.strip()
            or any(c in value for c in "/\\\0")):
        return f"{what} {value!r} must be a non-empty file name without '/', '\\' or surrounding spaces"
    return None


def _check_name(what: str, value) -> None:
    problem = _name_problem(what, value)
    if problem:
        raise ValueError(problem)


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"split {split!r} must be one of {', '.join(SPLITS)}")


@dataclass(frozen=True)
class DatasetLayout:
    """Where each file of the dataset at ``root`` (OUT) lives; ``name`` names the PCN index <name>.json."""

    root: Path
    name: str
    taxonomy_id: str = "apple_branch"
    taxonomy_name: str = "apple primary branch"

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))
        _check_name("dataset name", self.name)
        if self.name in _RESERVED_NAMES:
            raise ValueError(f"dataset name {self.name!r} is reserved: {self.name}.json is another layout file")
        _check_name("taxonomy id", self.taxonomy_id)
        if not isinstance(self.taxonomy_name, str) or not self.taxonomy_name:
            raise ValueError(f"taxonomy name {self.taxonomy_name!r} must be a non-empty string")

    def kind_folder(self, split: str, kind: str) -> Path:
        """OUT/<split>/<kind>/<tax>, kind one of partial, complete, skeleton."""
        _check_split(split)
        return self.root / split / kind / self.taxonomy_id

    def partial_folder(self, split: str, sample_id: str) -> Path:
        _check_name("sample id", sample_id)
        return self.kind_folder(split, "partial") / sample_id

    def partial_path(self, split: str, sample_id: str, view: int) -> Path:
        """OUT/<split>/partial/<tax>/<sample_id>/<view:02d>.pcd."""
        view = operator.index(view)
        if view < 0:
            raise ValueError(f"view {view} must be >= 0")
        return self.partial_folder(split, sample_id) / f"{view:02d}.pcd"

    def complete_path(self, split: str, sample_id: str) -> Path:
        _check_name("sample id", sample_id)
        return self.kind_folder(split, "complete") / f"{sample_id}.pcd"

    def skeleton_path(self, split: str, sample_id: str) -> Path:
        _check_name("sample id", sample_id)
        return self.kind_folder(split, "skeleton") / f"{sample_id}.npz"

    def tree_folder(self, tree_id: str) -> Path:
        _check_name("tree id", tree_id)
        return self.root / "trees" / tree_id

    def samples_record_path(self, tree_id: str) -> Path:
        return self.tree_folder(tree_id) / SAMPLES_RECORD

    @property
    def manifest_path(self) -> Path:
        return self.root / MANIFEST_FILE

    @property
    def index_path(self) -> Path:
        return self.root / f"{self.name}.json"

    @property
    def plan_path(self) -> Path:
        return self.root / PLAN_FILE


def sample_id(tree_id: str, branch_id: int) -> str:
    """The id of a tree's primary branch sample, e.g. ``tree_003_b007``."""
    _check_name("tree id", tree_id)
    branch_id = operator.index(branch_id)
    if branch_id < 0:
        raise ValueError(f"branch id {branch_id} must be >= 0")
    return f"{tree_id}_b{branch_id:03d}"


# --------------------------------------------------------------------------- splits

def _check_fractions(fractions) -> tuple[float, float, float]:
    try:
        values = tuple(float(f) for f in fractions)
    except (TypeError, ValueError):
        raise ValueError(f"split fractions {fractions!r} must be three numbers (train, val, test)") from None
    if len(values) != 3:
        raise ValueError(f"split fractions {fractions!r} must be three numbers (train, val, test), got {len(values)}")
    if not all(math.isfinite(f) and f >= 0 for f in values):
        raise ValueError(f"split fractions {fractions!r} must be finite and non-negative")
    if abs(sum(values) - 1.0) > 1e-9:
        raise ValueError(f"split fractions {fractions!r} sum to {sum(values):.12g}, not 1")
    return values


def split_counts(n: int, fractions=(0.8, 0.1, 0.1)) -> tuple[int, int, int]:
    """(train, val, test) tree counts for n trees; the rule is the one of :func:`assign_splits`."""
    f_train, f_val, f_test = _check_fractions(fractions)
    n = operator.index(n)
    if n < 0:
        raise ValueError(f"tree count {n} must be >= 0")
    n_val, n_test = round(f_val * n), round(f_test * n)
    # A split asked for (fraction > 0) must not come out empty, or its metrics are undefined.
    min_val = 1 if n >= 3 and f_val > 0 else 0
    min_test = 1 if n >= 3 and f_test > 0 else 0
    min_train = 1 if n >= 1 and f_train > 0 else 0
    n_val, n_test = max(n_val, min_val), max(n_test, min_test)
    while n - n_val - n_test < min_train:
        # Take from the larger of val and test (test on a tie); the minimums always leave room.
        if n_test >= n_val and n_test > min_test:
            n_test -= 1
        elif n_val > min_val:
            n_val -= 1
        else:
            n_test -= 1
    return n - n_val - n_test, n_val, n_test


def assign_splits(tree_ids: list[str], fractions=(0.8, 0.1, 0.1), seed: int = 0) -> dict[str, str]:
    """Tree id -> "train" / "val" / "test", deterministic for the seed and independent of the input order.

    Ids are sorted, then shuffled with ``np.random.default_rng(seed)``; the first n_train go
    to train, the next n_val to val, the rest to test. Counts for n trees:
    n_val = round(f_val * n) and n_test = round(f_test * n) (Python's round: halves go to the
    even number); when n >= 3, val and test each get at least 1; train gets the rest and at
    least 1 (n >= 1). A split whose fraction is 0 gets no minimum, so (1, 0, 0) puts every
    tree in train. When the minimums leave train empty, test then val (the larger first) give
    trees back. ``fractions`` = (train, val, test), each >= 0, summing to 1 within 1e-9.
    """
    ids = list(tree_ids)
    for tree_id in ids:
        _check_name("tree id", tree_id)
    if len(set(ids)) != len(ids):
        doubled = sorted({t for t in ids if ids.count(t) > 1})
        raise ValueError(f"tree ids are listed twice: {', '.join(doubled)}")
    n_train, n_val, _ = split_counts(len(ids), fractions)
    ids.sort()
    order = np.random.default_rng(seed).permutation(len(ids))
    split_of = {}
    for rank, k in enumerate(order):
        split_of[ids[k]] = "train" if rank < n_train else "val" if rank < n_train + n_val else "test"
    return {tree_id: split_of[tree_id] for tree_id in ids}


def split_lists(assignment: dict[str, str]) -> dict[str, list[str]]:
    """{"train": [sorted tree ids], "val": [...], "test": [...]} from tree id -> split."""
    lists = {s: [] for s in SPLITS}
    for tree_id, split in assignment.items():
        _check_split(split)
        lists[split].append(tree_id)
    return {s: sorted(lists[s]) for s in SPLITS}


def _normalise_split(split) -> dict[str, list[str]]:
    """Split lists from either lists form or a tree id -> split mapping; raises ValueError when malformed."""
    if isinstance(split, dict) and split and all(isinstance(v, str) for v in split.values()):
        split = split_lists(split)
    problems = _split_problems(split, "split")
    if problems:
        raise ValueError("; ".join(problems))
    return {s: sorted(split[s]) for s in SPLITS}


def _split_problems(split, where: str) -> list[str]:
    """Problems of a {"train": [...], "val": [...], "test": [...]} tree split, each starting with ``where``."""
    if not isinstance(split, dict) or set(split) != set(SPLITS):
        return [f"{where}: 'split' must be an object with exactly the lists train, val and test"]
    problems, seen = [], {}
    for s in SPLITS:
        trees = split[s]
        if not isinstance(trees, list):
            problems.append(f"{where}: split '{s}' must be a list of tree ids")
            continue
        for tree_id in trees:
            bad = _name_problem("tree id", tree_id)
            if bad:
                problems.append(f"{where}: split '{s}': {bad}")
            elif tree_id in seen:
                other = seen[tree_id]
                problems.append(f"{where}: tree {tree_id!r} is listed twice in {s}" if other == s
                                else f"{where}: tree {tree_id!r} is in two splits, {other} and {s}")
            else:
                seen[tree_id] = s
    return problems


def _assignment(split: dict) -> dict[str, str]:
    """Tree id -> split from split lists (the first split wins for a tree listed twice)."""
    out = {}
    if not isinstance(split, dict):
        return out
    for s in SPLITS:
        trees = split.get(s)
        for tree_id in trees if isinstance(trees, list) else []:
            if isinstance(tree_id, str):
                out.setdefault(tree_id, s)
    return out


# --------------------------------------------------------------------------- array checks (writer and checker)

def _cloud_problems(xyz: np.ndarray, points: int | None) -> list[str]:
    """Problems of an (N, 3) float32 cloud: N == points, or N >= 1 when points is None."""
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        return [f"points have shape {xyz.shape}, expected (N, 3)"]
    problems = []
    if points is not None and len(xyz) != points:
        problems.append(f"shape {xyz.shape}, expected ({points}, 3)")
    if points is None and len(xyz) < 1:
        problems.append("holds 0 points, needs at least 1")
    if xyz.dtype != np.float32:
        problems.append(f"coordinates are {xyz.dtype}, expected float32")
    bad = int(np.count_nonzero(~np.isfinite(xyz).all(axis=1)))
    if bad:
        problems.append(f"{bad} points have non-finite coordinates")
    return problems


def _label_problems(fields: dict, n: int) -> list[str]:
    """Problems of a partial view's per-point labels branch_id (int32), station_id (uint8), ghost (uint8, 0/1)."""
    problems = []
    for name, dtype in PARTIAL_LABELS.items():
        a = fields.get(name)
        if a is None:
            problems.append(f"field '{name}' is missing")
        elif a.shape != (n,):
            problems.append(f"field '{name}' has shape {a.shape}, expected ({n},)")
        elif a.dtype != dtype:
            problems.append(f"field '{name}' is {a.dtype}, expected {dtype}")
        elif name == "ghost" and a.size and int(a.max()) > 1:
            problems.append("field 'ghost' holds values other than 0 and 1")
    return problems


def _skeleton_problems(arrays: dict) -> list[str]:
    """Problems of centers (100, 3), radii (100,), directions (100, 3): float32, finite, directions unit."""
    problems = []
    for key, shape in SKELETON_SHAPES.items():
        a = arrays.get(key)
        if a is None:
            problems.append(f"array '{key}' is missing")
            continue
        if a.shape != shape:
            problems.append(f"'{key}' has shape {a.shape}, expected {shape}")
        if a.dtype != np.float32:
            problems.append(f"'{key}' is {a.dtype}, expected float32")
        if a.dtype.kind in "fiu" and not np.isfinite(a).all():
            problems.append(f"'{key}' holds {int(np.count_nonzero(~np.isfinite(a)))} non-finite values")
    d = arrays.get("directions")
    if d is not None and d.ndim == 2 and d.shape[1] == 3 and d.dtype.kind == "f" and np.isfinite(d).all():
        norms = np.linalg.norm(d.astype(np.float64), axis=1)
        bad = np.abs(norms - 1.0) > UNIT_TOLERANCE
        if bad.any():
            problems.append(f"{int(bad.sum())} of {len(d)} directions are not unit length within {UNIT_TOLERANCE:g} "
                            f"(lengths {norms[bad].min():.6g} to {norms[bad].max():.6g})")
    return problems


# --------------------------------------------------------------------------- writers

def _json_default(value):
    # Records and parameters often carry numpy scalars or small arrays.
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _json_bytes(document) -> bytes:
    # Strict JSON (no NaN) so any loader reads it; fixed formatting so a rerun writes identical bytes.
    return (json.dumps(document, indent=1, allow_nan=False, default=_json_default) + "\n").encode("utf-8")


def _cast_label(name: str, values, n: int) -> np.ndarray:
    a = np.asarray(values)
    target = PARTIAL_LABELS[name]
    if a.shape != (n,):
        raise ValueError(f"label '{name}' has shape {a.shape}, expected ({n},)")
    if a.dtype.kind not in "biu":
        raise ValueError(f"label '{name}' must hold integers, got {a.dtype}")
    info = np.iinfo(target)
    if a.size and (int(a.min()) < info.min or int(a.max()) > info.max):
        raise ValueError(f"label '{name}' holds values outside {target} ({info.min}..{info.max})")
    return a.astype(target)


def _partial_view(points, labels: dict, where: str) -> tuple[np.ndarray, dict]:
    """(N, 3) float32 points and labels cast to the layout's dtypes; ValueError naming ``where``."""
    xyz = np.asarray(points, dtype=np.float32)
    missing = sorted(set(PARTIAL_LABELS) - set(labels))
    unknown = sorted(set(labels) - set(PARTIAL_LABELS))
    if missing or unknown:
        raise ValueError(f"{where}: labels must be exactly {', '.join(PARTIAL_LABELS)}"
                         + (f"; missing {', '.join(missing)}" if missing else "")
                         + (f"; unknown {', '.join(unknown)}" if unknown else ""))
    problems = _cloud_problems(xyz, None)
    if problems:
        raise ValueError(f"{where}: " + "; ".join(problems))
    cast = {name: _cast_label(name, labels[name], len(xyz)) for name in PARTIAL_LABELS}
    problems = _label_problems(cast, len(xyz))
    if problems:
        raise ValueError(f"{where}: " + "; ".join(problems))
    return xyz, cast


def _remove_stale_views(folder: Path, views: int) -> None:
    # A rerun with fewer views must not leave the old higher-numbered views behind.
    for path in folder.glob("*.pcd"):
        if path.stem.isdigit() and int(path.stem) >= views:
            path.unlink()


def write_sample(layout: DatasetLayout, split: str, sample_id: str, partial_views: list,
                 complete, centers, radii, directions) -> None:
    """Write one sample atomically: V partial views [(points (N, 3), {branch_id, station_id, ghost: (N,)})],
    complete (16384, 3) and skeleton centers (100, 3), radii (100,), directions (100, 3) unit; metres, float32.

    Everything is validated before the first file is written, with the checks of :func:`check_dataset`.
    """
    _check_split(split)
    _check_name("sample id", sample_id)
    if not partial_views:
        raise ValueError(f"sample {sample_id}: needs at least one partial view")
    views = [_partial_view(points, labels, f"sample {sample_id} view {v}")
             for v, (points, labels) in enumerate(partial_views)]
    complete = np.asarray(complete, dtype=np.float32)
    skeleton = {"centers": np.asarray(centers, dtype=np.float32), "radii": np.asarray(radii, dtype=np.float32),
                "directions": np.asarray(directions, dtype=np.float32)}
    problems = ([f"complete: {p}" for p in _cloud_problems(complete, COMPLETE_POINTS)]
                + [f"skeleton: {p}" for p in _skeleton_problems(skeleton)])
    if problems:
        raise ValueError(f"sample {sample_id}: " + "; ".join(problems))
    folder = layout.partial_folder(split, sample_id)
    folder.mkdir(parents=True, exist_ok=True)
    for v, (xyz, labels) in enumerate(views):
        write_pcd(layout.partial_path(split, sample_id, v), xyz, labels)
    _remove_stale_views(folder, len(views))
    complete_path = layout.complete_path(split, sample_id)
    complete_path.parent.mkdir(parents=True, exist_ok=True)
    write_pcd(complete_path, complete)
    skeleton_path = layout.skeleton_path(split, sample_id)
    skeleton_path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    np.savez(buffer, **skeleton)
    atomic_write_bytes(skeleton_path, buffer.getvalue())


def _record_problems(record, tree_id: str, where: str) -> list[str]:
    """Problems of a per-tree record {"tree_id", "split", "samples": [ids], ...} for ``tree_id``."""
    if not isinstance(record, dict):
        return [f"{where}: must be a JSON object with tree_id, split and samples"]
    problems = []
    if record.get("tree_id") != tree_id:
        problems.append(f"{where}: tree_id is {record.get('tree_id')!r}, expected {tree_id!r}")
    if record.get("split") not in SPLITS:
        problems.append(f"{where}: split is {record.get('split')!r}, expected one of {', '.join(SPLITS)}")
    samples = record.get("samples")
    if not isinstance(samples, list):
        return problems + [f"{where}: samples must be a list of sample ids"]
    for s in samples:
        bad = _name_problem("sample id", s)
        if bad:
            problems.append(f"{where}: {bad}")
    doubled = sorted({s for s in samples if isinstance(s, str) and samples.count(s) > 1})
    if doubled:
        problems.append(f"{where}: samples listed twice: {', '.join(doubled)}")
    return problems


def write_samples_record(layout: DatasetLayout, tree_id: str, record: dict) -> dict:
    """Write trees/<tree_id>/samples.json {"tree_id", "split", "samples", ...}; call it once the samples are on disk.

    Returns the record as written. Raises ValueError when the record is malformed or a listed
    sample's files are missing, since merge trusts this file to mean "this tree is done".
    """
    _check_name("tree id", tree_id)
    full = {"tree_id": record.get("tree_id", tree_id), "split": record.get("split"), "samples": record.get("samples")}
    if isinstance(full["samples"], (list, tuple)):
        full["samples"] = list(full["samples"])
    full.update((k, v) for k, v in record.items() if k not in full)
    problems = _record_problems(full, tree_id, f"samples record of tree {tree_id}")
    if problems:
        raise ValueError("; ".join(problems))
    split = full["split"]
    missing = [s for s in full["samples"]
               if not (layout.partial_folder(split, s).is_dir() and layout.complete_path(split, s).is_file()
                       and layout.skeleton_path(split, s).is_file())]
    if missing:
        raise ValueError(f"tree {tree_id}: samples not (fully) written in {split}: {', '.join(missing)}")
    folder = layout.tree_folder(tree_id)
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(folder / SAMPLES_RECORD, _json_bytes(full))
    return full


def _header_problems(document, where: str, expected_format: str) -> list[str]:
    """Problems of the fields the plan and the manifest share: format, name, taxonomy, views, seed, parameters."""
    if not isinstance(document, dict):
        return [f"{where}: must be a JSON object"]
    problems = []
    if document.get("format") != expected_format:
        problems.append(f"{where}: format is {document.get('format')!r}, expected {expected_format!r}")
    if document.get("format_version") != FORMAT_VERSION:
        problems.append(f"{where}: format_version is {document.get('format_version')!r}, "
                        f"this reader knows {FORMAT_VERSION}")
    for key in ("name", "taxonomy_id"):
        bad = _name_problem(key, document.get(key))
        if bad:
            problems.append(f"{where}: {bad}")
    if document.get("name") in _RESERVED_NAMES:
        problems.append(f"{where}: name {document.get('name')!r} is reserved")
    if not isinstance(document.get("taxonomy_name"), str) or not document.get("taxonomy_name"):
        problems.append(f"{where}: taxonomy_name must be a non-empty string")
    views = document.get("views")
    if not isinstance(views, int) or isinstance(views, bool) or views < 1:
        problems.append(f"{where}: views is {views!r}, expected an integer >= 1")
    for key in ("seed", "parameters", "split"):
        if key not in document:
            problems.append(f"{where}: '{key}' is missing")
    return problems


def write_plan(layout: DatasetLayout, plan: dict) -> dict:
    """Write OUT/dataset.json when a run starts: {views, seed, parameters, split} plus the layout's name and taxonomy.

    ``plan["split"]`` is {"train": [tree ids], "val": [...], "test": [...]} or the tree id -> split
    mapping of :func:`assign_splits`; ``parameters`` (any JSON) defaults to {}. Returns the plan written.
    """
    for key in ("name", "taxonomy_id", "taxonomy_name"):
        if key in plan and plan[key] != getattr(layout, key):
            raise ValueError(f"plan {key} {plan[key]!r} differs from the layout's {getattr(layout, key)!r}")
    missing = [k for k in ("views", "seed", "split") if k not in plan]
    if missing:
        raise ValueError(f"plan lacks {', '.join(missing)}")
    full = {
        "format": PLAN_FORMAT, "format_version": FORMAT_VERSION, "generator_version": __version__,
        "name": layout.name, "taxonomy_id": layout.taxonomy_id, "taxonomy_name": layout.taxonomy_name,
        "views": plan["views"], "seed": plan["seed"], "parameters": plan.get("parameters", {}),
        "split": _normalise_split(plan["split"]),
    }
    problems = _header_problems(full, "plan", PLAN_FORMAT)
    if problems:
        raise ValueError("; ".join(problems))
    layout.root.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(layout.plan_path, _json_bytes(full))
    return full


def _load_json(path: Path, root: Path):
    """Parsed JSON of ``path``; DatasetError naming the file when it is missing or unreadable."""
    where = _relative(path, root)
    try:
        return json.loads(path.read_bytes())
    except FileNotFoundError:
        raise DatasetError(f"{where}: missing") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise DatasetError(f"{where}: not readable JSON ({exc})") from None


def read_plan(root) -> dict:
    """The plan OUT/dataset.json written by :func:`write_plan`; DatasetError when missing or malformed."""
    root = Path(root)
    plan = _load_json(root / PLAN_FILE, root)
    problems = _header_problems(plan, PLAN_FILE, PLAN_FORMAT)
    if not problems:
        problems = _split_problems(plan["split"], PLAN_FILE)
    if problems:
        raise DatasetError("\n".join(problems))
    return plan


def read_layout(root) -> DatasetLayout:
    """The layout of the dataset at ``root``, from its plan or else its manifest."""
    root = Path(root)
    path = root / PLAN_FILE if (root / PLAN_FILE).exists() else root / MANIFEST_FILE
    document = _load_json(path, root)
    try:
        return DatasetLayout(root, document["name"], document["taxonomy_id"], document["taxonomy_name"])
    except (KeyError, TypeError, ValueError) as exc:
        raise DatasetError(f"{path.name}: no usable name and taxonomy ({exc})") from None


# --------------------------------------------------------------------------- merge

def pcn_index(manifest: dict) -> list[dict]:
    """The PCN index <name>.json of a manifest: one taxonomy with the sorted sample ids of each split."""
    lists = {s: [] for s in SPLITS}
    for tree in manifest["trees"]:
        lists[tree["split"]].extend(tree["samples"])
    return [{"taxonomy_id": manifest["taxonomy_id"], "taxonomy_name": manifest["taxonomy_name"],
             **{s: sorted(lists[s]) for s in SPLITS}}]


def _read_samples_records(root: Path) -> dict[str, dict]:
    """Every trees/<id>/samples.json as {tree id: record}; DatasetError listing all malformed ones."""
    records, problems = {}, []
    trees = root / "trees"
    folders = sorted(p for p in trees.iterdir() if p.is_dir()) if trees.is_dir() else []
    for folder in folders:
        path = folder / SAMPLES_RECORD
        if not path.is_file():
            continue
        try:
            record = _load_json(path, root)
        except DatasetError as exc:
            problems.append(str(exc))
            continue
        found = _record_problems(record, folder.name, _relative(path, root))
        problems += found
        if not found:
            records[folder.name] = record
    if problems:
        raise DatasetError("\n".join(problems))
    return records


def _merge_source(root: Path) -> tuple[dict, str]:
    """The plan (or, without one, the existing manifest) and its file name; checks the two agree on the split."""
    plan = read_plan(root) if (root / PLAN_FILE).exists() else None
    manifest = None
    if (root / MANIFEST_FILE).exists():
        manifest = _load_json(root / MANIFEST_FILE, root)
        problems = _header_problems(manifest, MANIFEST_FILE, FORMAT)
        if not problems:
            problems = _split_problems(manifest["split"], MANIFEST_FILE)
        if problems:
            raise DatasetError("\n".join(problems))
    if plan is None and manifest is None:
        raise DatasetError(f"{root}: neither {PLAN_FILE} (the run's plan) nor {MANIFEST_FILE} exists, "
                           f"so nothing says which trees belong to the dataset")
    if plan is not None and manifest is not None:
        planned, merged = _assignment(plan["split"]), _assignment(manifest["split"])
        differ = sorted(t for t in set(planned) | set(merged) if planned.get(t) != merged.get(t))
        if differ:
            raise DatasetError(f"{PLAN_FILE} and {MANIFEST_FILE} disagree on the split of trees {', '.join(differ)}; "
                               f"{MANIFEST_FILE} is from an earlier merge: delete it to merge from the plan")
    return (plan, PLAN_FILE) if plan is not None else (manifest, MANIFEST_FILE)


def _check_records_against(records: dict, planned: dict, source_name: str) -> None:
    missing = sorted(set(planned) - set(records))
    if missing:
        raise DatasetError(f"{len(missing)} of {len(planned)} trees in {source_name} have no "
                           f"trees/<id>/{SAMPLES_RECORD} yet (unfinished or failed tree jobs): {', '.join(missing)}")
    problems = [f"trees/{t}/{SAMPLES_RECORD}: tree {t} is not in {source_name}'s split"
                for t in sorted(set(records) - set(planned))]
    problems += [f"trees/{t}/{SAMPLES_RECORD}: split is {r['split']}, but {source_name} puts tree {t} in {planned[t]}"
                 for t, r in sorted(records.items()) if t in planned and r["split"] != planned[t]]
    problems += _mixed_engine_problems(records)
    owner = {}
    for t, r in sorted(records.items()):
        for s in r["samples"]:
            if s in owner:
                problems.append(f"trees/{t}/{SAMPLES_RECORD}: sample {s} is also listed by tree {owner[s]}")
            owner.setdefault(s, t)
    if problems:
        raise DatasetError("\n".join(problems))


def _mixed_engine_problems(records: dict) -> list[str]:
    """{tree id: samples record} -> a problem per ray engine but the most used one, naming its trees."""
    trees_by_engine = {}
    for t, r in sorted(records.items()):
        if RAY_ENGINE_RECORD in r:  # records written before the engine was recorded name none
            trees_by_engine.setdefault(str(r[RAY_ENGINE_RECORD]), []).append(t)
    if len(trees_by_engine) < 2:
        return []
    # Embree and BVHTree place other points where sub-rays graze a silhouette, enough to move a
    # scan's diameter reading by a millimetre: a mixed dataset is not its plan's reproducible one.
    most = max(trees_by_engine, key=lambda e: (len(trees_by_engine[e]), e))
    return [f"trees {', '.join(trees)}: scanned with ray engine {engine}, the other {len(trees_by_engine[most])} "
            f"with {most}; rebuild them where {most} is installed, or every tree with one engine (--engine)"
            for engine, trees in sorted(trees_by_engine.items()) if engine != most]


def merge(layout_root) -> dict:
    """Write manifest.json and <name>.json from every trees/*/samples.json; returns the manifest.

    The trees and their splits come from the plan dataset.json (else from an existing
    manifest.json; when both exist they must agree). Refuses, naming them, when planned trees
    have no samples.json. Ids are sorted, so the output is byte-identical on every run.
    """
    root = layout_root.root if isinstance(layout_root, DatasetLayout) else Path(layout_root)
    source, source_name = _merge_source(root)
    records = _read_samples_records(root)
    planned = _assignment(source["split"])
    _check_records_against(records, planned, source_name)
    layout = DatasetLayout(root, source["name"], source["taxonomy_id"], source["taxonomy_name"])
    trees = []
    for tree_id in sorted(records):
        record = records[tree_id]
        entry = {"tree_id": tree_id, "split": record["split"], "samples": sorted(record["samples"])}
        entry.update((k, v) for k, v in record.items() if k not in entry)
        trees.append(entry)
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "generator_version": __version__,
        "name": layout.name, "taxonomy_id": layout.taxonomy_id, "taxonomy_name": layout.taxonomy_name,
        "views": source["views"], "seed": source["seed"], "parameters": source["parameters"],
        "split": {s: sorted(source["split"][s]) for s in SPLITS},
        "trees": trees,
    }
    # Index first, manifest last: a manifest on disk means the merge finished.
    atomic_write_bytes(layout.index_path, _json_bytes(pcn_index(manifest)))
    atomic_write_bytes(layout.manifest_path, _json_bytes(manifest))
    return manifest


def summary_line(manifest: dict) -> str:
    """"OK: N samples (train a, val b, test c), V views" for a valid dataset's manifest."""
    counts = {s: 0 for s in SPLITS}
    for tree in manifest["trees"]:
        counts[tree["split"]] += len(tree["samples"])
    return (f"OK: {sum(counts.values())} samples (train {counts['train']}, val {counts['val']}, "
            f"test {counts['test']}), {manifest['views']} views")


# --------------------------------------------------------------------------- validator

def _relative(path: Path, root: Path) -> str:
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return str(path)


def _manifest_problems(manifest: dict, layout: DatasetLayout) -> tuple[list[str], dict[str, str], dict[str, str]]:
    """Problems of the manifest's split and tree records, {sample id: tree id} and {tree id: split}."""
    problems = _split_problems(manifest["split"], MANIFEST_FILE)
    listed = _assignment(manifest["split"])
    trees = manifest.get("trees")
    if not isinstance(trees, list):
        return problems + [f"{MANIFEST_FILE}: 'trees' must be a list of tree records"], {}, {}
    tree_of, split_of = {}, {}
    for k, record in enumerate(trees):
        tree_id = record.get("tree_id") if isinstance(record, dict) else None
        where = f"{MANIFEST_FILE}: trees[{k}]" if not isinstance(tree_id, str) else f"{MANIFEST_FILE}: tree {tree_id}"
        found = _record_problems(record, tree_id, where) if isinstance(tree_id, str) else \
            [f"{where}: must be an object with tree_id, split and samples"]
        if isinstance(tree_id, str) and tree_id in split_of:
            found.append(f"{where}: listed twice in 'trees'")
        problems += found
        if found:
            continue
        split_of[tree_id] = record["split"]
        if listed.get(tree_id) != record["split"]:
            problems.append(f"{where}: record says split {record['split']}, "
                            f"'split' lists it in {listed.get(tree_id, 'none')}")
        if not layout.tree_folder(tree_id).is_dir():
            problems.append(f"trees/{tree_id}: tree folder is missing")
        for s in record["samples"]:
            if s in tree_of:
                problems.append(f"{where}: sample {s} is also listed by tree {tree_of[s]}")
            else:
                tree_of[s] = tree_id
    problems += [f"{MANIFEST_FILE}: tree {t} is in 'split' ({listed[t]}) but has no record in 'trees'"
                 for t in sorted(set(listed) - set(split_of))]
    return problems, tree_of, split_of


def _index_lists(index, layout: DatasetLayout) -> tuple[list[str], dict[str, list[str]] | None]:
    """Problems of the PCN index and its {split: [sample ids]} (None when unusable)."""
    where = layout.index_path.name
    if not isinstance(index, list) or len(index) != 1 or not isinstance(index[0], dict):
        return [f"{where}: must be a list holding one taxonomy entry"], None
    entry, problems = index[0], []
    for key in ("taxonomy_id", "taxonomy_name"):
        if entry.get(key) != getattr(layout, key):
            problems.append(f"{where}: {key} is {entry.get(key)!r}, {MANIFEST_FILE} says {getattr(layout, key)!r}")
    lists = {}
    for s in SPLITS:
        ids = entry.get(s)
        if not isinstance(ids, list):
            problems.append(f"{where}: '{s}' must be a list of sample ids")
            lists[s] = []
            continue
        good = []
        for sid in ids:
            bad = _name_problem("sample id", sid)
            if bad:
                problems.append(f"{where}: '{s}': {bad}")
            else:
                good.append(sid)
        lists[s] = good
    return problems, lists


def _index_vs_manifest(lists: dict, tree_of: dict, split_of: dict, where: str) -> list[str]:
    """The index's split lists must hold exactly the manifest trees' samples, each in its tree's split."""
    problems, split_of_sample, splits_of_tree = [], {}, {}
    for s in SPLITS:
        for sid in lists[s]:
            if sid in split_of_sample:
                other = split_of_sample[sid]
                problems.append(f"{where}: sample {sid} is listed twice in {s}" if other == s
                                else f"{where}: sample {sid} is in two splits, {other} and {s}")
                continue
            split_of_sample[sid] = s
            tree = tree_of.get(sid)
            if tree is None:
                problems.append(f"{where}: sample {sid} ({s}) belongs to no tree of {MANIFEST_FILE}")
                continue
            splits_of_tree.setdefault(tree, set()).add(s)
            if split_of[tree] != s:
                problems.append(f"{where}: sample {sid} is in {s}, but its tree {tree} is in {split_of[tree]}")
    for tree, splits in sorted(splits_of_tree.items()):
        if len(splits) > 1:
            problems.append(f"{where}: tree {tree} has samples in {len(splits)} splits "
                            f"({', '.join(s for s in SPLITS if s in splits)})")
    problems += [f"{where}: sample {sid} of tree {tree_of[sid]} ({split_of[tree_of[sid]]}) is missing from the index"
                 for sid in sorted(set(tree_of) - set(split_of_sample))]
    return problems


def _read_fields(path: Path, where: str) -> tuple[dict | None, list[str]]:
    try:
        return read_point_attributes(path), []
    except (PointCloudFormatError, OSError) as exc:
        message = str(exc)
        if message.startswith(path.name + ": "):  # io_points names the bare file; ours names the whole path
            message = message[len(path.name) + 2:]
        return None, [f"{where}: {message}"]


def _xyz(fields: dict) -> np.ndarray:
    return np.column_stack([fields[a] for a in "xyz"])  # mixed x, y, z types upcast: reported as not float32


def _partial_file_problems(path: Path, where: str) -> list[str]:
    fields, problems = _read_fields(path, where)
    if fields is None:
        return problems
    xyz = _xyz(fields)
    return [f"{where}: {p}" for p in _cloud_problems(xyz, None) + _label_problems(fields, len(xyz))]


def _complete_file_problems(path: Path, where: str) -> list[str]:
    fields, problems = _read_fields(path, where)
    if fields is None:
        return problems
    return [f"{where}: {p}" for p in _cloud_problems(_xyz(fields), COMPLETE_POINTS)]


def _skeleton_file_problems(path: Path, where: str) -> list[str]:
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in SKELETON_SHAPES if key in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        return [f"{where}: not a readable .npz ({exc})"]
    return [f"{where}: {p}" for p in _skeleton_problems(arrays)]


def _sample_file_problems(layout: DatasetLayout, split: str, sid: str, views: int) -> list[str]:
    """Problems of one sample's V partial views, complete cloud and skeleton in the ``split`` folders."""
    rel = lambda p: _relative(p, layout.root)  # noqa: E731
    problems = []
    folder = layout.partial_folder(split, sid)
    if not folder.is_dir():
        problems.append(f"{rel(folder)}: partial views folder is missing")
    else:
        names = {entry.name for entry in os.scandir(folder)}
        wanted = [f"{v:02d}.pcd" for v in range(views)]
        for v, name in enumerate(wanted):
            if name not in names:
                problems.append(f"{rel(folder / name)}: view {v} of {views} is missing")
            else:
                problems += _partial_file_problems(folder / name, rel(folder / name))
        for name in sorted(names - set(wanted)):
            problems.append(f"{rel(folder / name)}: {_unexpected(name)} in a sample folder of {views} views")
    for path, check in ((layout.complete_path(split, sid), _complete_file_problems),
                        (layout.skeleton_path(split, sid), _skeleton_file_problems)):
        if not path.is_file():
            problems.append(f"{rel(path)}: missing")
        else:
            problems += check(path, rel(path))
    return problems


def _unexpected(name: str) -> str:
    return "leftover temporary file of an interrupted write" if _TEMP_MARK in name else "unexpected file"


def _stray_problems(layout: DatasetLayout, split: str, expected: set[str], where: str) -> list[str]:
    """Files and folders under OUT/<split>/{partial,complete,skeleton} that the index does not list."""
    problems = []
    for kind, suffix in (("partial", None), ("complete", ".pcd"), ("skeleton", ".npz")):
        kind_folder = layout.root / split / kind
        if not kind_folder.is_dir():
            continue  # missing files of listed samples are reported per sample
        for entry in sorted(os.scandir(kind_folder), key=lambda e: e.name):
            if entry.name != layout.taxonomy_id:
                problems.append(f"{_relative(Path(entry.path), layout.root)}: not the dataset's taxonomy folder "
                                f"({layout.taxonomy_id})")
        tax_folder = layout.kind_folder(split, kind)
        if not tax_folder.is_dir():
            continue
        for entry in sorted(os.scandir(tax_folder), key=lambda e: e.name):
            rel, name = _relative(Path(entry.path), layout.root), entry.name
            if suffix is None:
                sid = name if entry.is_dir() else None
            else:
                sid = name[:-len(suffix)] if name.endswith(suffix) and entry.is_file() else None
            if sid is None or _TEMP_MARK in name:
                problems.append(f"{rel}: {_unexpected(name)}")
            elif sid not in expected:
                problems.append(f"{rel}: sample {sid} is on disk but not in {where}'s {split} list")
    return problems


def check_dataset(root) -> list[str]:
    """Every problem of the dataset at ``root`` as "file: problem" lines; an empty list means valid.

    Reads one file at a time, so memory stays bounded whatever the dataset's size.
    """
    root = Path(root)
    try:
        manifest = _load_json(root / MANIFEST_FILE, root)
    except DatasetError as exc:
        return [str(exc)]
    problems = _header_problems(manifest, MANIFEST_FILE, FORMAT)
    if problems:
        return problems  # without a usable name, taxonomy and view count no file can be located
    layout = DatasetLayout(root, manifest["name"], manifest["taxonomy_id"], manifest["taxonomy_name"])
    found, tree_of, split_of = _manifest_problems(manifest, layout)
    problems += found
    try:
        index = _load_json(layout.index_path, root)
    except DatasetError as exc:
        return problems + [str(exc)]
    found, lists = _index_lists(index, layout)
    problems += found
    if lists is None:
        return problems
    where = layout.index_path.name
    problems += _index_vs_manifest(lists, tree_of, split_of, where)
    for split in SPLITS:
        expected = sorted(set(lists[split]))
        for sid in expected:
            problems += _sample_file_problems(layout, split, sid, manifest["views"])
        problems += _stray_problems(layout, split, set(expected), where)
    return problems


# --------------------------------------------------------------------------- command line

def _join_arguments(commands) -> None:
    from .dataset_join import JOIN_SPLITS

    join = commands.add_parser("join", help="join datasets into a new folder: FIRST keeps its splits, the OTHERs' "
                                            "trees (ids prefixed with their dataset name) go to --into")
    join.add_argument("dir", type=Path, metavar="OUT", help="the joined dataset's folder (new, or a stopped join's)")
    join.add_argument("first", type=Path, help="the dataset whose ids and splits are kept")
    join.add_argument("others", type=Path, nargs="+", metavar="OTHER", help="datasets whose trees are added")
    join.add_argument("--into", choices=JOIN_SPLITS, default="train",
                      help="split of the OTHERs' trees (default train; own: keep their splits)")
    join.add_argument("--name", help="the joined dataset's name, for its PCN index <name>.json (default: OUT's name)")
    join.add_argument("--copy", action="store_true", help="copy the files instead of hard-linking them")
    join.add_argument("--no-progress", action="store_true", help="no progress bar")


def _thin_arguments(commands) -> None:
    thin = commands.add_parser("thin", help="copy a dataset with its partial views thinned to one point per voxel, "
                                            "as a sparser scanner would have sampled them")
    thin.add_argument("dir", type=Path, metavar="OUT", help="the thinned dataset's folder (new, or a stopped run's)")
    thin.add_argument("source", type=Path, help="the dataset to thin")
    thin.add_argument("--voxel-mm", type=float, required=True, help="voxel edge (mm): 7 leaves views about 3.6 mm "
                                                                    "apart, 20 about 9 (docs/onnx.md)")
    thin.add_argument("--splits", nargs="+", choices=SPLITS, default=["test"], help="splits to thin (default test)")
    thin.add_argument("--seed", type=int, default=0)
    thin.add_argument("--copy", action="store_true", help="copy the other files instead of hard-linking them")
    thin.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(argv: list[str] | None = None) -> int:
    """``check DIR``, ``merge DIR``, ``join OUT FIRST OTHER...`` or ``thin OUT SOURCE --voxel-mm V``: print the
    summary and return 0, else the problems and 1."""
    parser = argparse.ArgumentParser(prog="python -m real2sim.dataset", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("check", help="validate a dataset folder").add_argument("dir", type=Path)
    commands.add_parser("merge", help="write manifest.json and the PCN index from trees/*/samples.json, "
                                      "then check").add_argument("dir", type=Path)
    _join_arguments(commands)
    _thin_arguments(commands)
    args = parser.parse_args(argv)
    try:
        if args.command == "merge":
            merge(args.dir)
        elif args.command == "join":
            from .dataset_join import join_datasets

            manifest = join_datasets(args.dir, args.first, args.others, into=args.into, name=args.name,
                                     copy=args.copy, progress=not args.no_progress)
            print(summary_line(manifest))  # join_datasets has checked OUT
            return 0
        elif args.command == "thin":
            from .dataset_thin import thin_dataset

            record = thin_dataset(args.dir, args.source, args.voxel_mm / 1000.0, tuple(args.splits), args.seed,
                                  args.copy, not args.no_progress)
            spacing, points = record["median_spacing_mm"], record["median_points"]
            if record["views"]:
                print(f"thinned {record['views']} views by {args.voxel_mm:g} mm voxels: median point spacing "
                      f"{spacing['before']:.1f} -> {spacing['after']:.1f} mm, points {points['before']:.0f} -> "
                      f"{points['after']:.0f}")
    except (DatasetError, OSError, ValueError) as exc:
        print(f"{args.command} failed: {exc}", file=sys.stderr)
        return 1
    problems = check_dataset(args.dir)
    if problems:
        for problem in problems:
            print(problem)
        print(f"{len(problems)} problem{'s' if len(problems) != 1 else ''} in {args.dir}")
        return 1
    print(summary_line(json.loads((args.dir / MANIFEST_FILE).read_bytes())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
