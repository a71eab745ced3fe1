"""The branch dataset for training: one PCN-layout split read item by item (DESIGN 4.2, 4.3).

Each item is one branch sample: one of its V partial views (chosen per epoch), resampled to
2048 points, the 16384-point complete cloud and the 100 skeletal spheres, all normalised with
:func:`real2sim.normalization.normalization_from_partial` of the resampled partial, the one
normalisation the runtime uses too (never one computed from the complete cloud).

Randomness comes from ``np.random.default_rng((seed, epoch, index))`` alone, so the view, the
resampled subset and the mirror of item ``index`` in ``epoch`` are the same in every DDP rank,
every DataLoader worker and a resumed run. Call :meth:`BranchDataset.set_epoch` at the start
of each epoch (with ``persistent_workers=True`` the workers hold their own copy of the
dataset, so the epoch set in the main process does not reach them: use non-persistent
workers, or recreate the loader each epoch).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from real2sim.dataset import MANIFEST_FILE, PLAN_FILE, SPLITS, DatasetError, read_layout
from real2sim.io_points import read_points
from real2sim.normalization import normalization_from_partial
# Resampling and the scan subset: the ONNX runtime's rules too.
from real2sim.sampling import padded_scans, resample_indices, scan_subset_indices, voxel_thin_indices
from training.config import TrainSettings

__all__ = ["BranchDataset", "resample_indices", "collate", "INPUT_POINTS", "COMPLETE_POINTS", "SKELETON_POINTS"]

INPUT_POINTS = 2048
COMPLETE_POINTS = 16384
SKELETON_POINTS = 100


def _views_of(root: Path) -> int | None:
    """The dataset's view count V from its manifest (else its plan); None when neither says."""
    for name in (MANIFEST_FILE, PLAN_FILE):
        path = root / name
        if path.is_file():
            try:
                views = json.loads(path.read_bytes()).get("views")
            except (OSError, ValueError, AttributeError):
                continue
            if isinstance(views, int) and not isinstance(views, bool) and views >= 1:
                return views
    return None


class BranchDataset(Dataset):
    """Samples of one split of the dataset at ``root`` (OUT of DESIGN 4.2), read from disk per item.

    ``__getitem__(i)`` returns float32 tensors in normalised coordinates:

    - ``partial`` (points, 3): one view, resampled (see :func:`resample_indices`);
    - ``complete`` (16384, 3); ``skeleton`` (100, 3) sphere centres; ``skeleton_radii`` (100,);
    - ``center`` (3,) metres and ``scale`` () metres: metres = normalised * scale + center
      (radii: * scale), the :class:`~real2sim.normalization.Normalization` of the partial;
    - ``view`` () int64, the view read; ``sample_id`` str;
    - with ``with_scan``, ``scan`` (S, 3): the view's own points (at most MAX_SCAN_POINTS of
      real2sim.sampling, a random subset of more), augmented and normalised as ``partial``: what the
      runtime fits a format 3 model's circles to (collate pads a batch's with SCAN_PADDING).

    View: one of the V views, uniformly at random per (seed, epoch, index). Augmentation
    (``augment``, default: on for the train split only): one mirror shared by partial, complete
    and skeleton, negating x with probability ``mirror_prob`` and independently y with
    probability ``mirror_prob``; z is never flipped (z is up: gravity shapes branches). The
    mirror acts in metres before normalising, so ``center``/``scale`` invert to the mirrored
    metres. With ``rotate_about_z`` the augmented item is then turned about the vertical axis
    through the junction by an angle uniform in [0, 360) degrees, drawn after the mirror so that
    the view, subset and mirror stay those of an item without it. With ``thin_fraction`` > 0 that
    share of augmented items has its view thinned, before resampling, to one random point per voxel
    of an edge drawn log-uniformly from ``thin_voxel_m`` (metres), from a stream of its own, so that
    an item that is not thinned is the item without it. Nothing is cached: each item reads its files
    (memory stays flat with dataset size).
    """

    def __init__(self, root, split: str = "train", points: int = INPUT_POINTS, *, seed: int = 0,
                 augment: bool | None = None, mirror_prob: float = 0.5, rotate_about_z: bool = False,
                 views: int | None = None, thin_fraction: float = 0.0,
                 thin_voxel_m: tuple[float, float] = TrainSettings.thin_voxel_m, with_scan: bool = False) -> None:
        if split not in SPLITS:
            raise ValueError(f"split {split!r} must be one of {', '.join(SPLITS)}")
        if int(points) < 1:
            raise ValueError(f"points must be >= 1, got {points}")
        if not 0.0 <= float(mirror_prob) <= 1.0:
            raise ValueError(f"mirror_prob must be in [0, 1], got {mirror_prob}")
        TrainSettings(thin_fraction=thin_fraction, thin_voxel_m=thin_voxel_m)  # the one check of both
        self.root = Path(root)
        self.layout = read_layout(self.root)
        self.split = split
        self.points = int(points)
        self.seed = int(seed)
        self.augment = (split == "train") if augment is None else bool(augment)
        self.mirror_prob = float(mirror_prob)
        self.rotate_about_z = bool(rotate_about_z)
        self.thin_fraction = float(thin_fraction)
        self.thin_voxel_m = (float(thin_voxel_m[0]), float(thin_voxel_m[1]))
        self.with_scan = bool(with_scan)
        self.views = views if views is not None else _views_of(self.root)  # None: count the files per item
        self.sample_ids = self._read_index()
        self.epoch = 0
        self.fixed_view: int | None = None  # evaluation sets it to visit every view in turn

    def _read_index(self) -> list[str]:
        path = self.layout.index_path
        try:
            index = json.loads(path.read_bytes())
        except FileNotFoundError:
            raise DatasetError(f"{path}: PCN index missing (run `python -m real2sim.dataset merge {self.root}`)") \
                from None
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{path}: not readable JSON ({exc})") from None
        entries = [e for e in index if isinstance(e, dict) and e.get("taxonomy_id") == self.layout.taxonomy_id] \
            if isinstance(index, list) else []
        if len(entries) != 1 or not isinstance(entries[0].get(self.split), list):
            raise DatasetError(f"{path}: no '{self.split}' list for taxonomy {self.layout.taxonomy_id!r}")
        return [str(s) for s in entries[0][self.split]]

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose views, subsets and mirrors items are drawn with."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.sample_ids)

    def _key(self, index: int) -> list[int]:
        return [self.seed, self.epoch, index]

    def _rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng(self._key(index))

    def _view_count(self, sid: str) -> int:
        if self.views is not None:
            return self.views
        folder = self.layout.partial_folder(self.split, sid)
        count = sum(1 for e in os.scandir(folder) if e.name.endswith(".pcd") and e.name[:-4].isdigit())
        if count < 1:
            raise DatasetError(f"{folder}: no partial views")
        return count

    def __getitem__(self, index: int) -> dict:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        index = index % len(self)
        sid = self.sample_ids[index]
        rng = self._rng(index)
        # Draw order is fixed (view, subset, mirror) so augment on/off picks the same view and subset.
        view = int(rng.integers(self._view_count(sid)))
        if self.fixed_view is not None:
            view = self.fixed_view
        partial = read_points(self.layout.partial_path(self.split, sid, view))
        if len(partial) < 1:
            raise DatasetError(f"{self.layout.partial_path(self.split, sid, view)}: holds no points")
        if self.augment and self.thin_fraction > 0:
            partial = self._thinned(partial, index)
        scan = None
        if self.with_scan:
            scan = partial[scan_subset_indices(len(partial), np.random.default_rng([*self._key(index), _SCAN_STREAM]))]
        partial = partial[resample_indices(len(partial), self.points, rng)]
        complete_path = self.layout.complete_path(self.split, sid)
        complete = read_points(complete_path)
        if complete.shape != (COMPLETE_POINTS, 3):
            raise DatasetError(f"{complete_path}: shape {complete.shape}, expected ({COMPLETE_POINTS}, 3)")
        skeleton_path = self.layout.skeleton_path(self.split, sid)
        with np.load(skeleton_path, allow_pickle=False) as npz:
            centers = np.asarray(npz["centers"], dtype=np.float64)
            radii = np.asarray(npz["radii"], dtype=np.float64)
        if centers.shape != (SKELETON_POINTS, 3) or radii.shape != (SKELETON_POINTS,):
            raise DatasetError(f"{skeleton_path}: centers {centers.shape} / radii {radii.shape}, expected "
                               f"({SKELETON_POINTS}, 3) / ({SKELETON_POINTS},)")
        flips = rng.random(2) < self.mirror_prob
        if self.augment and flips.any():
            sign = np.array([-1.0 if flips[0] else 1.0, -1.0 if flips[1] else 1.0, 1.0])  # never z
            partial, complete, centers = partial * sign, complete * sign, centers * sign
            scan = None if scan is None else scan * sign
        if self.augment and self.rotate_about_z:
            turn = _about_z(rng.uniform(0.0, 2.0 * np.pi))
            partial, complete, centers = partial @ turn.T, complete @ turn.T, centers @ turn.T
            scan = None if scan is None else scan @ turn.T
        norm = normalization_from_partial(partial)
        f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
        item = {
            "partial": f32(norm.apply(partial)),
            "complete": f32(norm.apply(complete)),
            "skeleton": f32(norm.apply(centers)),
            "skeleton_radii": f32(norm.scale_radii(radii)),
            "center": f32(norm.center_m),
            "scale": torch.tensor(norm.scale_m, dtype=torch.float32),
            "view": torch.tensor(view, dtype=torch.int64),
            "sample_id": sid,
        }
        if scan is not None:
            item["scan"] = f32(norm.apply(scan))
        return item

    def _thinned(self, partial: np.ndarray, index: int) -> np.ndarray:
        rng = np.random.default_rng([*self._key(index), _THIN_STREAM])
        if rng.random() >= self.thin_fraction:
            return partial
        voxel_m = float(np.exp(rng.uniform(*np.log(self.thin_voxel_m))))
        return partial[voxel_thin_indices(partial, voxel_m, rng)]


# The thinning's and the scan subset's own draws: the item stream's view, subset and mirror stay as they were.
_THIN_STREAM, _SCAN_STREAM = 1, 2


def _about_z(angle_rad: float) -> np.ndarray:
    """Rotation (3, 3) by angle_rad about +z."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def collate(items: list[dict]) -> dict:
    """Batch items of :class:`BranchDataset`: tensors stacked on a new first axis (``scan`` padded to the longest
    with SCAN_PADDING points, which weigh 0 in every circle), ``sample_id`` a list of str."""
    if not items:
        raise ValueError("cannot collate an empty batch")
    out = {}
    for key in items[0]:
        values = [item[key] for item in items]
        if key == "scan":
            out[key] = torch.from_numpy(padded_scans([v.numpy() for v in values]))
        else:
            out[key] = torch.stack(values) if isinstance(values[0], torch.Tensor) else list(values)
    return out
