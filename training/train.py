"""Train the joint completion and skeletonization model: CPU, one GPU, or torchrun DDP (gloo on CPU).

    python -m training.train --config tiny --data DIR --out RUN [--stage 1|2] [--init CKPT] [--resume] [--epochs N]
                             [--device auto|cuda|cpu]
    torchrun --nproc_per_node 2 -m training.train --config small --data DIR --out RUN

RUN/last.pt is written every epoch, RUN/best.pt when the validation CD-l1 improves, and
RUN/log.csv always (TensorBoard too when installed). --resume continues from RUN/last.pt
exactly: data order, augmentation and noise are reseeded from (seed, epoch) at every epoch.
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import os
import sys
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler

from training import losses
from training.config import (ConfigError, TrainingConfig, built_in_config_names, config_from_checkpoint,
                             load_config)

CHECKPOINT_FORMAT = 1
LOG_TERMS = ("cd_coarse", "cd_dense", "denoise", "repulsion", "skeleton", "gan", "variance", "discriminator",
             "surface", "balance", "interior", "skeleton_radius")
# Validation figures logged after the training terms (older logs gain the columns, empty): where the
# diameter is read, which the chamfer does not isolate. On run 41 neither of the first two picked a better
# epoch than the chamfer (docs/training.md, session 31); the skeleton's place and coverage came in session 34.
LOG_VALIDATION = ("surface_junction_offset_mm", "skeleton_radius_junction_mae_mm", "skeleton_junction_axis_offset_mm",
                  "skeleton_junction_axis_recall")
LOG_COLUMNS = ("epoch", "stage", "lr", "train_total", "train_cd_dense", "val_cd_l1_x1000", "seconds",
               *(f"train_{term}" for term in LOG_TERMS if term != "cd_dense"), *(f"val_{v}" for v in LOG_VALIDATION))


class CheckpointError(ValueError):
    """A checkpoint that does not fit the model it is loaded into; the message lists what differs."""


@dataclass
class Run:
    """The state of a training run: models, optimisers, schedule, and where it stands."""

    config: TrainingConfig
    stage: int
    model: nn.Module
    discriminator: nn.Module | None
    optimizer: torch.optim.Optimizer
    discriminator_optimizer: torch.optim.Optimizer | None
    scaler: torch.amp.GradScaler
    device: torch.device
    epoch: int = 0  # the next epoch to run
    best_val: float = math.inf


def learning_rate_factor(epoch: int, config: TrainingConfig) -> float:
    """The published schedule: max(decay^(epoch / every), floor)."""
    t = config.train
    return max(t.lr_decay ** (epoch / t.lr_decay_every_epochs), t.lr_floor)


def build_run(config: TrainingConfig, stage: int, device: torch.device) -> Run:
    """Fresh models and optimisers for a configuration."""
    from training.model import BranchCompletionModel, PointDiscriminator

    model = BranchCompletionModel(config.model).to(device)
    discriminator = PointDiscriminator(config.model).to(device) if config.uses_discriminator else None
    t = config.train
    optimizer = torch.optim.AdamW(model.parameters(), lr=t.lr, weight_decay=t.weight_decay)
    d_optimizer = (torch.optim.AdamW(discriminator.parameters(), lr=t.lr, weight_decay=t.weight_decay)
                   if discriminator is not None else None)
    scaler = torch.amp.GradScaler("cuda", enabled=device.type == "cuda" and t.amp)
    return Run(config, stage, model, discriminator, optimizer, d_optimizer, scaler, device)


def random_subset(points: torch.Tensor, count: int) -> torch.Tensor:
    """count points (B, count, 3) drawn without replacement, the same indices for every cloud; all when count is 0."""
    if count <= 0 or count >= points.shape[1]:
        return points
    index = torch.randperm(points.shape[1], device=points.device)[:count]
    return points[:, index]


def generator_losses(outputs: dict, batch: dict, run: Run, epoch: int) -> dict[str, torch.Tensor]:
    """Every weighted term of the completion network's loss, and their sum under "total"."""
    w, config = run.config.loss, run.config
    complete = batch["complete"]
    dense_for_cd, complete_for_cd = random_subset(outputs["dense"], w.cd_points), random_subset(complete, w.cd_points)
    terms = {
        "cd_coarse": w.cd_coarse * losses.chamfer_l1(outputs["coarse"], complete_for_cd),
        "cd_dense": w.cd_dense * losses.chamfer_l1(dense_for_cd, complete_for_cd),
    }
    if "denoise_pred" in outputs:
        terms["denoise"] = w.denoise * losses.denoise_loss(outputs["denoise_pred"], outputs["denoise_target"])
    if config.uses_skeleton:
        terms["repulsion"] = w.repulsion * losses.repulsion_loss(random_subset(outputs["dense"], w.repulsion_points))
        # With the radius head the published losses train the published radius, and skeleton_radius the head.
        published_radii = outputs.get("skeleton_base_radii", outputs["skeleton_radii"])
        if run.stage == 1:
            terms["skeleton"] = w.skeleton * losses.skeleton_sampling_loss(outputs["skeleton"], published_radii, complete)
        else:
            radii = (published_radii, batch["skeleton_radii"]) if w.skeleton_radii else (None, None)
            terms["skeleton"] = w.skeleton * losses.skeleton_cd_loss(outputs["skeleton"], batch["skeleton"], *radii)
            if w.skeleton_radius > 0:
                weights = None
                if w.skeleton_radius_junction_weight > 0:
                    weights = losses.junction_weights(batch["skeleton"], batch["scale"],
                                                      w.skeleton_radius_junction_reach_m,
                                                      w.skeleton_radius_junction_weight)
                trained = "skeleton_head_radii" if w.skeleton_radius_head_everywhere else "skeleton_radii"
                terms["skeleton_radius"] = w.skeleton_radius * losses.skeleton_radius_loss(
                    outputs["skeleton"], batch["skeleton"], outputs[trained], batch["skeleton_radii"], weights)
    if run.discriminator is not None and epoch >= w.gan_from_epoch:
        # Not detached: the adversarial gradient must reach the completion network (a published defect).
        fake = random_subset(outputs["dense"], w.gan_points)
        terms["gan"] = w.gan * losses.lsgan_generator_loss(run.discriminator(fake))
    if config.uses_variance and run.stage == 2 and epoch >= w.variance_from_epoch:
        radii = batch["skeleton_radii"] if w.variance_uses_radii else None
        reach = w.surface_reach if w.variance_near_only else None
        terms["variance"] = w.variance * sum(losses.variance_loss(points, batch["skeleton"], radii, reach)
                                             for points in (outputs["coarse"], outputs["dense"]))
    if w.surface > 0 and run.stage == 2:
        terms["surface"] = w.surface * sum(
            losses.surface_loss(points, batch["skeleton"], batch["skeleton_radii"], w.surface_reach)
            for points in (outputs["coarse"], dense_for_cd))
    if w.balance > 0 and run.stage == 2:
        # The dense output only: a few coarse points per centre would be pulled onto the axis.
        terms["balance"] = w.balance * losses.balance_loss(outputs["dense"], batch["skeleton"], batch["skeleton_radii"],
                                                           w.surface_reach)
    if w.interior > 0 and run.stage == 2:
        terms["interior"] = w.interior * sum(
            losses.interior_loss(points, batch["skeleton"], batch["skeleton_radii"], w.surface_reach, w.interior_margin)
            for points in (outputs["coarse"], dense_for_cd))
    terms["total"] = sum(terms.values())
    return terms


def train_step(run: Run, batch: dict, epoch: int) -> dict[str, float]:
    """One optimisation step of the discriminator (if any) and the completion network."""
    run.model.train()
    autocast = (torch.autocast("cuda", dtype=torch.float16) if run.scaler.is_enabled() else nullcontext())
    with autocast:
        # The complete cloud gives the denoising queries their target patches (AdaPoinTr's scheme).
        outputs = run.model(batch["partial"], batch["complete"], scan=batch.get("scan"),
                            push_out_of_tube=epoch >= run.config.train.dense_outside_skeleton_from_epoch)
    d_loss = None
    if run.discriminator is not None:
        run.discriminator.train()
        # Real and fake clouds of one size: otherwise density alone tells them apart when dense < complete.
        count = run.config.loss.gan_points or outputs["dense"].shape[1]
        real = random_subset(batch["complete"], count)
        fake = random_subset(outputs["dense"].detach(), count)
        with autocast:
            d_loss = losses.lsgan_discriminator_loss(run.discriminator(real), run.discriminator(fake))
        run.discriminator_optimizer.zero_grad(set_to_none=True)
        run.scaler.scale(d_loss).backward()
        run.scaler.unscale_(run.discriminator_optimizer)
        nn.utils.clip_grad_norm_(run.discriminator.parameters(), run.config.train.grad_clip)
        run.scaler.step(run.discriminator_optimizer)
    with autocast:
        terms = generator_losses(outputs, batch, run, epoch)
    run.optimizer.zero_grad(set_to_none=True)
    run.scaler.scale(terms["total"]).backward()
    run.scaler.unscale_(run.optimizer)
    nn.utils.clip_grad_norm_(run.model.parameters(), run.config.train.grad_clip)
    run.scaler.step(run.optimizer)
    run.scaler.update()
    logged = {k: float(v.detach()) for k, v in terms.items()}
    if d_loss is not None:
        logged["discriminator"] = float(d_loss.detach())
    return logged


@torch.no_grad()
def validate(run: Run, loader: DataLoader) -> dict[str, float]:
    """Means over a loader's samples, by name (nan where no sample has one): cd_l1_x1000 and LOG_VALIDATION's.

    cd_l1_x1000: the dense output's CD-l1 in normalised units, as the loss sees it, which picks
    best.pt. The junction figures are training.evaluate's, in mm (the axis recall a share); the
    skeleton's only where the model has a skeleton.
    """
    from training.evaluate import points_in_metres, skeleton_axis_fit, skeleton_radius_errors_mm, surface_offsets_mm

    run.model.eval()
    sums: dict[str, list[float]] = {}

    def add(name: str, per_sample: torch.Tensor) -> None:
        counted = per_sample[~per_sample.isnan()]
        total = sums.setdefault(name, [0.0, 0])
        total[0], total[1] = total[0] + float(counted.sum()), total[1] + len(counted)

    with torch.no_grad():  # no autograd graph of the forward pass is kept for a backward that never comes
        for batch in loader:
            batch = _to_device(batch, run.device)
            outputs = run.model(batch["partial"], scan=batch.get("scan"))
            add("cd_l1_x1000", 1000.0 * losses.chamfer_l1_per_sample(outputs["dense"], batch["complete"]))
            scale = batch["scale"][:, None]
            to_metres = lambda points: points_in_metres(points, batch)  # noqa: E731
            true_centres_m, true_radii_m = to_metres(batch["skeleton"]), batch["skeleton_radii"] * scale
            offsets = surface_offsets_mm(to_metres(outputs["dense"]), true_centres_m, true_radii_m)
            add("surface_junction_offset_mm", offsets["junction_offset_mm"])
            if run.config.uses_skeleton:
                centres_m = to_metres(outputs["skeleton"])
                errors = skeleton_radius_errors_mm(centres_m, outputs["skeleton_radii"] * scale, true_centres_m,
                                                   true_radii_m)
                add("skeleton_radius_junction_mae_mm", errors["junction_mae_mm"])
                axis_fit = skeleton_axis_fit(centres_m, true_centres_m)
                add("skeleton_junction_axis_offset_mm", axis_fit["junction_axis_offset_mm"])
                add("skeleton_junction_axis_recall", axis_fit["junction_axis_recall"])
    means = {}
    for name, (total, count) in sums.items():
        total, count = _all_reduce_sum(total, count, run.device)
        means[name] = total / count if count else math.nan
    return means


def _all_reduce_mean(values: dict[str, float], device: torch.device) -> dict[str, float]:
    """The mean over ranks of each logged value (each rank saw its own part of the batch)."""
    if not _distributed_is_on() or not values:
        return values
    keys = sorted(values)
    stacked = torch.tensor([values[k] for k in keys], device=device, dtype=torch.float64)
    torch.distributed.all_reduce(stacked)
    return {k: float(v) / torch.distributed.get_world_size() for k, v in zip(keys, stacked)}


def _to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def _all_reduce_sum(total: float, count: int, device: torch.device) -> tuple[float, int]:
    if not _distributed_is_on():
        return total, count
    values = torch.tensor([total, float(count)], device=device, dtype=torch.float64)
    torch.distributed.all_reduce(values)
    return float(values[0]), int(values[1])


# --------------------------------------------------------------------------- checkpoints

def checkpoint_state(run: Run) -> dict:
    """Everything to continue a run, in types torch.load(weights_only=True) accepts."""
    model = run.model.module if hasattr(run.model, "module") else run.model
    state = {
        "format": CHECKPOINT_FORMAT, "config": run.config.to_dict(), "stage": run.stage, "epoch": run.epoch,
        "best_val": run.best_val, "model": model.state_dict(), "optimizer": run.optimizer.state_dict(),
        "scaler": run.scaler.state_dict(), "torch_rng": torch.get_rng_state(),
    }
    if run.discriminator is not None:
        discriminator = run.discriminator.module if hasattr(run.discriminator, "module") else run.discriminator
        state["discriminator"] = discriminator.state_dict()
        state["discriminator_optimizer"] = run.discriminator_optimizer.state_dict()
    return state


def save_checkpoint(run: Run, path: Path) -> None:
    """Write a checkpoint atomically (a killed run never leaves half a file)."""
    from real2sim.atomic import atomic_write_bytes

    buffer = io.BytesIO()
    torch.save(checkpoint_state(run), buffer)
    atomic_write_bytes(path, buffer.getvalue())


def read_checkpoint(path: Path) -> dict:
    """A checkpoint's contents, loaded with weights_only=True; CheckpointError naming the file otherwise."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except Exception as error:  # unpickling errors come in many types; all mean "not our checkpoint"
        raise CheckpointError(f"{path}: not a loadable checkpoint ({error})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT or "model" not in state:
        raise CheckpointError(f"{path}: not a training checkpoint of this project (format {CHECKPOINT_FORMAT})")
    return state


def load_weights(module: nn.Module, weights: dict, source: str) -> None:
    """Load a state dict strictly; a mismatch is refused with the missing, unexpected and reshaped keys."""
    own = module.state_dict()
    missing = sorted(set(own) - set(weights))
    unexpected = sorted(set(weights) - set(own))
    reshaped = sorted(k for k in set(own) & set(weights) if own[k].shape != weights[k].shape)
    if missing or unexpected or reshaped:
        parts = [f"{label} ({len(keys)}): {', '.join(keys[:8])}{' ...' if len(keys) > 8 else ''}"
                 for label, keys in (("missing", missing), ("unexpected", unexpected), ("reshaped", reshaped)) if keys]
        raise CheckpointError(f"{source}: checkpoint does not fit the model; " + "; ".join(parts))
    module.load_state_dict(weights)


def resume(run: Run, state: dict, source: str) -> None:
    """Restore a run from a checkpoint written by checkpoint_state."""
    load_weights(run.model, state["model"], source)
    run.optimizer.load_state_dict(state["optimizer"])
    if run.discriminator is not None:
        if "discriminator" not in state:
            raise CheckpointError(f"{source}: has no discriminator, but variant {run.config.variant} needs one")
        load_weights(run.discriminator, state["discriminator"], source)
        run.discriminator_optimizer.load_state_dict(state["discriminator_optimizer"])
    run.scaler.load_state_dict(state["scaler"])
    run.epoch, run.best_val = int(state["epoch"]), float(state["best_val"])
    torch.set_rng_state(state["torch_rng"])


def initialise(run: Run, state: dict, source: str) -> None:
    """Start a new run from a checkpoint's weights: the model's, and the discriminator's where both have one.

    Optimisers, epoch and best validation start afresh. A fresh discriminator against a trained
    completion takes over within epochs (docs/training.md, runs 28-29), so one that was saved is kept.
    """
    load_weights(run.model, state["model"], source)
    if run.discriminator is not None and "discriminator" in state:
        load_weights(run.discriminator, state["discriminator"], source)


# --------------------------------------------------------------------------- the loop

def seed_epoch(config: TrainingConfig, epoch: int, rank: int) -> None:
    """Reseed torch for an epoch: a resumed run draws the same noise as an uninterrupted one."""
    torch.manual_seed(config.train.seed * 100003 + epoch * 101 + rank)


def make_loaders(data: Path, config: TrainingConfig, world: int, rank: int):
    from training.data import BranchDataset, collate

    train_set = BranchDataset(data, "train", config.model.input_points, augment=True, seed=config.train.seed,
                              rotate_about_z=config.train.rotate_about_z, thin_fraction=config.train.thin_fraction,
                              thin_voxel_m=config.train.thin_voxel_m, with_scan=config.train.circles_on_scan)
    val_set = BranchDataset(data, "val", config.model.input_points, augment=False, seed=config.train.seed,
                            with_scan=config.train.circles_on_scan)
    if len(val_set) == 0:
        val_set = BranchDataset(data, "train", config.model.input_points, augment=False, seed=config.train.seed,
                                with_scan=config.train.circles_on_scan)
    sampler = DistributedSampler(train_set, world, rank, shuffle=True, seed=config.train.seed) if world > 1 else None
    val_sampler = DistributedSampler(val_set, world, rank, shuffle=False) if world > 1 else None
    batch = max(1, config.train.batch_size // world)  # the configured batch is the global one
    train = DataLoader(train_set, batch_size=batch, shuffle=False, sampler=sampler, collate_fn=collate,
                       num_workers=config.train.num_workers, drop_last=len(train_set) >= 2 * batch)
    val = DataLoader(val_set, batch_size=batch, sampler=val_sampler, collate_fn=collate,
                     num_workers=config.train.num_workers)
    return train_set, train, val


def epoch_order(dataset_size: int, config: TrainingConfig, epoch: int) -> list[int]:
    """The single-process shuffle of an epoch, from (seed, epoch) alone."""
    generator = torch.Generator().manual_seed(config.train.seed + epoch)
    return torch.randperm(dataset_size, generator=generator).tolist()


def train(config: TrainingConfig, data: Path, out: Path, stage: int = 1, init: Path | None = None,
          resume_run: bool = False, epochs: int | None = None, progress: bool = True,
          device_type: str = "auto") -> Run:
    """Run (or continue) training on device_type ("auto": CUDA where there is one, "cuda", "cpu"); returns the run
    at its end."""
    use_cuda = uses_cuda(device_type)
    world, rank, local_rank = _distributed_setup(use_cuda)
    device = torch.device(f"cuda:{local_rank}" if use_cuda else "cpu")
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.train.seed)  # the initial weights: the same on every rank and every rerun
    run = build_run(config, stage, device)
    if resume_run:
        state = read_checkpoint(out / "last.pt")
        require_same_config(config, state["config"], out / "last.pt")
        resume(run, state, str(out / "last.pt"))
    elif init is not None:
        initialise(run, read_checkpoint(init), str(init))
    if world > 1:
        run.model = nn.parallel.DistributedDataParallel(run.model, device_ids=[local_rank] if device.type == "cuda" else None)
        if run.discriminator is not None:
            run.discriminator = nn.parallel.DistributedDataParallel(
                run.discriminator, device_ids=[local_rank] if device.type == "cuda" else None)
    train_set, train_loader, val_loader = make_loaders(data, config, world, rank)
    last_epoch = epochs if epochs is not None else config.train.epochs
    logger = _Logger(out, enabled=rank == 0)
    from real2sim.progress import progress_bar

    while run.epoch < last_epoch:
        epoch = run.epoch
        seed_epoch(config, epoch, rank)
        train_set.set_epoch(epoch)
        factor = learning_rate_factor(epoch, config)
        for optimizer in filter(None, (run.optimizer, run.discriminator_optimizer)):
            for group in optimizer.param_groups:
                group["lr"] = config.train.lr * factor
        batches = _epoch_batches(train_loader, train_set, config, epoch, world)
        bar = progress_bar(len(batches), f"epoch {epoch + 1}/{last_epoch}", disable=not (progress and rank == 0),
                           unit="batch")
        totals, start = {}, _now()
        for batch in batches:
            terms = train_step(run, _to_device(batch, device), epoch)
            for k, v in terms.items():
                totals[k] = totals.get(k, 0.0) + v / len(batches)
            bar.set_postfix_str(f"loss {terms['total']:.4f}")
            bar.update(1)
        bar.close()
        totals = _all_reduce_mean(totals, device)
        validation = validate(run, val_loader)
        val = validation["cd_l1_x1000"]
        run.epoch = epoch + 1
        if rank == 0:
            if val < run.best_val:
                run.best_val = val
                save_checkpoint(run, out / "best.pt")
            save_checkpoint(run, out / "last.pt")
            logger.write(epoch, stage, config.train.lr * factor, totals, validation, _now() - start)
    logger.close()
    if _distributed_is_on():
        # Every rank leaves together: a rank that tore its process group down while rank 0 was still
        # writing the last checkpoint was seen to abort inside gloo (SIGABRT, a CI run of the DDP test).
        torch.distributed.barrier()
    return run


def _epoch_batches(loader: DataLoader, dataset, config: TrainingConfig, epoch: int, world: int) -> list:
    if world > 1:
        loader.sampler.set_epoch(epoch)
        return list(loader)
    order = epoch_order(len(dataset), config, epoch)
    batch = loader.batch_size
    cut = len(order) - len(order) % batch if loader.drop_last else len(order)
    from training.data import collate

    return [collate([dataset[i] for i in order[s:s + batch]]) for s in range(0, cut, batch)]


def _now() -> float:
    import time

    return time.monotonic()


class _Logger:
    """CSV always; TensorBoard when installed."""

    def __init__(self, out: Path, enabled: bool) -> None:
        self.enabled, self.path, self.board = enabled, out / "log.csv", None
        if not enabled:
            return
        header = ",".join(LOG_COLUMNS) + "\n"
        if not self.path.exists():
            self.path.write_text(header)
        else:
            _upgrade_log_header(self.path, header)
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.board = SummaryWriter(str(out / "tensorboard"))
        except ImportError:
            self.board = None

    def write(self, epoch, stage, lr, totals, validation: dict, seconds) -> None:
        if not self.enabled:
            return
        terms = [f"{totals[t]:.6g}" if t in totals else "" for t in LOG_TERMS if t != "cd_dense"]
        figures = [f"{validation[v]:.6g}" if not math.isnan(validation.get(v, math.nan)) else ""
                   for v in LOG_VALIDATION]
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([epoch, stage, f"{lr:.6g}", f"{totals.get('total', 0):.6g}",
                                    f"{totals.get('cd_dense', 0):.6g}", f"{validation['cd_l1_x1000']:.6g}",
                                    f"{seconds:.2f}", *terms, *figures])
        if self.board is not None:
            for k, v in totals.items():
                self.board.add_scalar(f"train/{k}", v, epoch)
            for k, v in validation.items():
                self.board.add_scalar(f"val/{k}", v, epoch)

    def close(self) -> None:
        if self.board is not None:
            self.board.close()


def _upgrade_log_header(path: Path, header: str) -> None:
    """Give a log written by an older version the current header; its rows keep their values (new columns empty)."""
    from real2sim.atomic import atomic_write_bytes

    text = path.read_text()
    first, _, rest = text.partition("\n")
    if first + "\n" != header and header.startswith(first):
        atomic_write_bytes(path, (header + rest).encode())


def _distributed_is_on() -> bool:
    return torch.distributed.is_available() and torch.distributed.is_initialized()


DEVICE_TYPES = ("auto", "cuda", "cpu")


def uses_cuda(device_type: str) -> bool:
    """Whether device_type (one of DEVICE_TYPES) trains on CUDA; ValueError for "cuda" where torch sees none."""
    if device_type not in DEVICE_TYPES:
        raise ValueError(f"device {device_type!r} must be one of {', '.join(DEVICE_TYPES)}")
    if device_type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' asked for, but torch sees no CUDA device (a CPU build of torch, or no driver)")
    return device_type == "cuda" or (device_type == "auto" and torch.cuda.is_available())


def _distributed_setup(use_cuda: bool) -> tuple[int, int, int]:
    """(world size, rank, local rank); initialises the process group under torchrun (NCCL on CUDA, else gloo)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if use_cuda and local_rank >= torch.cuda.device_count():
        # Else set_device fails later with an unhelpful "invalid device ordinal".
        raise ValueError(f"process {local_rank} of this machine needs CUDA device {local_rank}, and torch sees "
                         f"{torch.cuda.device_count()}: start at most that many (torchrun --nproc_per_node), "
                         "or train on the CPU (--device cpu)")
    if world == 1:
        return 1, 0, 0
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if use_cuda else "gloo")
    if use_cuda:
        torch.cuda.set_device(local_rank)
    return world, torch.distributed.get_rank(), local_rank


def _flat(document: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in document.items():
        out.update(_flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return out


def require_same_config(given: TrainingConfig, saved: dict, source: Path) -> None:
    """Refuse (ConfigError listing the keys) to resume a run whose checkpoint's config differs from the given one.

    A resumed run continues exactly, so a changed setting is an error rather than silently
    mixed into a run trained without it (to change one, start a new run with --init).
    """
    # Rebuilt, not compared raw: a checkpoint older than a setting holds no key for it.
    own = config_from_checkpoint(saved, str(source))
    ours, theirs = (_flat({k: v for k, v in c.to_dict().items() if k != "source"}) for c in (given, own))
    differ = sorted(k for k in ours if ours[k] != theirs[k])
    if differ:
        listed = "; ".join(f"{k}: run {theirs[k]!r}, given {ours[k]!r}" for k in differ[:8])
        raise ConfigError(f"{source}: a resumed run keeps the config it was trained with, and the given one "
                          f"differs ({listed}{' ...' if len(differ) > 8 else ''}); to change settings, start a "
                          "new run (--init to keep the weights)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.train", description=__doc__.split("\n")[0])
    parser.add_argument("--config", required=True,
                        help=f"a TOML file or a built-in name: {', '.join(built_in_config_names())}")
    parser.add_argument("--variant", help="override the config's variant: adapointr, joint-gs, joint-gsv")
    parser.add_argument("--data", type=Path, required=True, help="a dataset folder (headless/generate.py --views)")
    parser.add_argument("--out", type=Path, required=True, help="the run folder")
    parser.add_argument("--stage", type=int, choices=(1, 2), default=1)
    parser.add_argument("--init", type=Path, help="start from this checkpoint's weights, its discriminator's too "
                        "where it has one (e.g. stage 1's best.pt)")
    parser.add_argument("--resume", action="store_true", help="continue RUN/last.pt where it stopped")
    parser.add_argument("--epochs", type=int, help="train until this many epochs in all (default: the config's)")
    parser.add_argument("--device", choices=DEVICE_TYPES, default="auto",
                        help="auto (default): CUDA where torch sees it, else the CPU; under torchrun each process "
                        "takes the CUDA device of its local rank")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    try:
        config = load_config(args.config, args.variant)
        train(config, args.data, args.out, args.stage, args.init, args.resume, args.epochs, not args.no_progress,
              args.device)
    except (ConfigError, CheckpointError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    finally:
        if _distributed_is_on():
            torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
