"""Evaluate a checkpoint on a dataset split, in metres: completion CD, F-score, surface offset, skeleton CD and radius error.

    python -m training.evaluate --checkpoint RUN/best.pt --data DIR --split test --out FILE.json

Every view of every sample is completed (the partial normalised as in training, the output
inverted back to metres). FILE.json holds the summary and one record per sample and view.
The surface offset is what the diameters depend on, which the chamfer distance does not
isolate: how far the dense points near the primary branch (within SURFACE_REACH_RADII radii of its
true axis) lie from its true surface, as a mean absolute and a mean signed value (negative:
the completion reads the branch thin); null for a view with no point near the axis. The same
for the partial (the model's 2048 input points) says whether the completion's surface is better
than the scan's. Each skeleton radius is compared with its nearest true centre's, as an absolute
and a signed mean in mm, and each skeleton centre's distance from the true axis is averaged in mm
(skeleton_axis_offset_mm), with the share of the true axis that a skeleton centre lies within
FSCORE_THRESHOLD_M of (skeleton_axis_recall). All are also reported over the first JUNCTION_REACH_M
of the true axis from the junction only (junction_ in their names; null where nothing lies there):
the stretch the diameter is read from. A model whose skeleton radii are the scan's circles
([model] skeleton_scan_circle) has them fitted to each view's own points, as the runtime fits them,
not to its 2048-point resample (whose repeats let a sparse view's few points pass the circles' floor).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

from training import ops
from training.config import JUNCTION_REACH_M, SURFACE_REACH_RADII, ConfigError, config_from_checkpoint

FSCORE_THRESHOLD_M = 0.01  # 1 cm: the scale of a branch diameter error that changes a pruning decision


@torch.no_grad()
def evaluate(checkpoint: Path, data: Path, split: str, batch_size: int = 8) -> dict:
    """Per-sample metrics and their means for one split; all distances in metres (x 1000 where named)."""
    from training.data import BranchDataset, collate
    from training.model import BranchCompletionModel
    from training.train import load_weights, read_checkpoint

    state = read_checkpoint(checkpoint)
    config = config_from_checkpoint(state["config"], str(checkpoint))
    model = BranchCompletionModel(config.model)
    load_weights(model, state["model"], str(checkpoint))
    model.eval()
    circles_on_scan = config.model.skeleton_scan_circle
    dataset = BranchDataset(data, split, config.model.input_points, augment=False, seed=config.train.seed,
                            with_scan=circles_on_scan)
    records = []
    for view in range(dataset.views):
        dataset.fixed_view = view
        for start in range(0, len(dataset), batch_size):
            batch = collate([dataset[i] for i in range(start, min(start + batch_size, len(dataset)))])
            records += _batch_records(model, batch, view, config.uses_skeleton)
    return {"checkpoint": str(checkpoint), "split": split, "samples": len(dataset), "views": dataset.views,
            "circles_on_scan": circles_on_scan, "fscore_threshold_m": FSCORE_THRESHOLD_M,
            "surface_reach_radii": SURFACE_REACH_RADII,
            "summary": _means(records), "records": records}


def points_in_metres(points: torch.Tensor, batch: dict) -> torch.Tensor:
    """(B, N, 3) points normalised as the batch's partials -> (B, N, 3) metres: the normalisation inverted."""
    return points * batch["scale"][:, None, None] + batch["center"][:, None, :]


def _batch_records(model, batch: dict, view: int, with_skeleton: bool) -> list[dict]:
    outputs = model(batch["partial"], scan=batch.get("scan"))
    to_metres = lambda points: points_in_metres(points, batch)  # noqa: E731
    dense, complete = to_metres(outputs["dense"]), to_metres(batch["complete"])
    true_skeleton, true_radii = to_metres(batch["skeleton"]), batch["skeleton_radii"] * batch["scale"][:, None]
    metrics = {
        "cd_l1_x1000": 1000 * ops.chamfer_distance(dense, complete, norm="l1"),
        "cd_l2_x1000": 1000 * ops.chamfer_distance(dense, complete, norm="l2"),
        "fscore": ops.fscore(dense, complete, FSCORE_THRESHOLD_M),
    }
    for name, points in (("surface", dense), ("partial_surface", to_metres(batch["partial"]))):
        metrics.update({f"{name}_{key}": value for key, value in
                        surface_offsets_mm(points, true_skeleton, true_radii).items()})
    if with_skeleton:
        skeleton = to_metres(outputs["skeleton"])
        radii = outputs["skeleton_radii"] * batch["scale"][:, None]
        metrics["skeleton_cd_l1_x1000"] = 1000 * ops.chamfer_distance(skeleton, true_skeleton, norm="l1")
        metrics.update({f"skeleton_radius_{key}": value for key, value in
                        skeleton_radius_errors_mm(skeleton, radii, true_skeleton, true_radii).items()})
        metrics.update({f"skeleton_{key}": value for key, value in
                        skeleton_axis_fit(skeleton, true_skeleton).items()})
    value = lambda v: None if math.isnan(v) else v  # noqa: E731
    return [{"sample_id": batch["sample_id"][i], "view": view, **{k: value(float(v[i])) for k, v in metrics.items()}}
            for i in range(len(dense))]


def surface_offsets_mm(points_m: torch.Tensor, centres_m: torch.Tensor, radii_m: torch.Tensor) -> dict:
    """(B, N, 3) points, (B, S, 3) true centres from the junction, (B, S) radii (m) -> (B,) offsets (mm) by name.

    offset_mm and bias_mm: the mean |offset| and mean signed offset from the true surface of the
    points near the true axis; junction_offset_mm and junction_bias_mm: the same over those whose
    nearest centre lies within JUNCTION_REACH_M of the junction along the axis. nan where none is.
    """
    offsets_m, near = ops.surface_offsets(points_m, centres_m, radii_m, SURFACE_REACH_RADII)
    _, nearest = ops.nearest_neighbour(points_m, centres_m)
    at_junction = near & (torch.gather(ops.arc_length_from_first(centres_m), 1, nearest) <= JUNCTION_REACH_M)
    return {"offset_mm": 1000 * _masked_mean(offsets_m.abs(), near), "bias_mm": 1000 * _masked_mean(offsets_m, near),
            "junction_offset_mm": 1000 * _masked_mean(offsets_m.abs(), at_junction),
            "junction_bias_mm": 1000 * _masked_mean(offsets_m, at_junction)}


def skeleton_radius_errors_mm(centres_m: torch.Tensor, radii_m: torch.Tensor, true_centres_m: torch.Tensor,
                              true_radii_m: torch.Tensor) -> dict:
    """(B, S, 3)/(B, S) skeleton and (B, T, 3)/(B, T) true skeleton from the junction (m) -> (B,) errors (mm) by name.

    Each radius minus its nearest true centre's: mae_mm and bias_mm (negative: too thin) over the
    skeleton; junction_mae_mm and junction_bias_mm over the points matched within JUNCTION_REACH_M
    of the junction along the true axis (nan where none is).
    """
    _, nearest = ops.nearest_neighbour(centres_m, true_centres_m)
    error_mm = 1000 * (radii_m - torch.gather(true_radii_m, 1, nearest))
    at_junction = torch.gather(ops.arc_length_from_first(true_centres_m), 1, nearest) <= JUNCTION_REACH_M
    return {"mae_mm": error_mm.abs().mean(dim=1), "bias_mm": error_mm.mean(dim=1),
            "junction_mae_mm": _masked_mean(error_mm.abs(), at_junction),
            "junction_bias_mm": _masked_mean(error_mm, at_junction)}


def skeleton_axis_fit(centres_m: torch.Tensor, true_centres_m: torch.Tensor) -> dict:
    """(B, S, 3) skeleton and (B, T, 3) true skeleton from the junction (m) -> (B,) figures by name.

    axis_offset_mm: the mean distance of the skeleton's centres from the true axis (the local axis of
    ops.axis_offsets), over the centres within one true centre spacing along it, so that those past its
    ends do not count and those on a sub-branch beside it do. axis_recall: the share of the true centres
    that have a skeleton centre closer than FSCORE_THRESHOLD_M, the F-score's recall: a skeleton bunched
    on part of the branch sits on the axis and still misses the rest. junction_axis_offset_mm and
    junction_axis_recall: the same over the centres whose nearest true centre (for the recall: the true
    centres) lie within JUNCTION_REACH_M of the junction along the axis (offset nan where none is).
    """
    any_radius = torch.ones(true_centres_m.shape[:2], dtype=true_centres_m.dtype, device=true_centres_m.device)
    perp_vector, nearest, along_axis = ops.axis_offsets(centres_m, true_centres_m, any_radius, math.inf)
    offset_mm = 1000 * perp_vector.norm(dim=-1)
    true_at_junction = ops.arc_length_from_first(true_centres_m) <= JUNCTION_REACH_M
    at_junction = along_axis & torch.gather(true_at_junction, 1, nearest)
    to_skeleton_m, _ = ops.nearest_neighbour(true_centres_m, centres_m)
    covered = (to_skeleton_m < FSCORE_THRESHOLD_M).to(offset_mm.dtype)
    return {"axis_offset_mm": _masked_mean(offset_mm, along_axis),
            "junction_axis_offset_mm": _masked_mean(offset_mm, at_junction),
            "axis_recall": covered.mean(dim=1), "junction_axis_recall": _masked_mean(covered, true_at_junction)}


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B,) mean of values (B, N) where mask (B, N) holds; nan in a row where it holds nowhere."""
    counted = mask.sum(1).to(values.dtype)
    total = torch.where(mask, values, torch.zeros_like(values)).sum(1)
    return torch.where(counted > 0, total / counted.clamp_min(1), torch.nan)


def _means(records: list[dict]) -> dict:
    """Each metric's mean over the records that have it (a null surface offset is left out)."""
    keys = [k for k in records[0] if k not in ("sample_id", "view")] if records else []
    summary = {}
    for key in keys:
        values = [r[key] for r in records if r[key] is not None]
        summary[key] = sum(values) / len(values) if values else None
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.evaluate", description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--split", default="test", choices=("train", "val", "test"))
    parser.add_argument("--out", type=Path, required=True, help="JSON file for the summary and per-sample records")
    args = parser.parse_args(argv)
    from real2sim.atomic import atomic_write_bytes
    from training.train import CheckpointError

    try:
        result = evaluate(args.checkpoint, args.data, args.split)
    except (ConfigError, CheckpointError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out, json.dumps(result, indent=1).encode())
    print(json.dumps(result["summary"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
