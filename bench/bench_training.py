"""Training speed: samples per second and peak memory of one training step, per model size, on this machine.

Each size runs in its own child process (so peak memory is its own): a synthetic batch of the
dataset's shapes (partial at the config's input size, complete 16384, skeleton 100), the
configured variant (joint-gsv: discriminator, every loss), stage 2, at the first epoch where
every loss term is on (the adversarial and variance terms start late in `small`), one warm-up
step, then timed steps. The baseline in the same run is the forward pass alone, so the ratio shows what
the losses, the discriminator and the backward pass cost. On CUDA (AMP as training has it) each timing
waits for the device's queued work, and the peak is the allocator's (torch.cuda.max_memory_allocated),
not the process's resident set.

    python bench/bench_training.py [--sizes tiny small paper] [--batch 2] [--steps 3] [--device auto|cuda|cpu]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def synthetic_batch(config, batch: int, device) -> dict:
    """A random training batch of the dataset's shapes: partial (B, input_points, 3), complete 16384, skeleton 100."""
    import torch

    sample = {
        "partial": torch.rand(batch, config.model.input_points, 3) * 2 - 1,
        "complete": torch.rand(batch, 16384, 3) * 2 - 1,
        "skeleton": torch.rand(batch, 100, 3) * 2 - 1, "skeleton_radii": torch.rand(batch, 100) * 0.05,
    }
    return {k: v.to(device) for k, v in sample.items()}


def measure(size: str, batch: int, steps: int, device_type: str) -> dict:
    import torch

    from training.config import load_config
    from training.train import build_run, train_step, uses_cuda

    torch.manual_seed(0)
    config = load_config(size)
    on_cuda = uses_cuda(device_type)
    run = build_run(config, 2, torch.device("cuda" if on_cuda else "cpu"))
    sample = synthetic_batch(config, batch, run.device)
    epoch = max(config.loss.gan_from_epoch, config.loss.variance_from_epoch)

    def seconds_each(work) -> float:
        start = time.perf_counter()
        for _ in range(steps):
            work()
        if on_cuda:  # the timer stops when the device has done the queued work, not when Python has queued it
            torch.cuda.synchronize()
        return (time.perf_counter() - start) / steps

    terms = train_step(run, sample, epoch=epoch)
    step_s = seconds_each(lambda: train_step(run, sample, epoch=epoch))
    run.model.eval()
    with torch.no_grad():
        forward_s = seconds_each(lambda: run.model(sample["partial"]))
    if on_cuda:
        peak_mib, memory = torch.cuda.max_memory_allocated() / 2**20, "GPU allocated"
    else:
        peak_mib, memory = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "RSS"
    name = torch.cuda.get_device_name() if on_cuda else f"{torch.get_num_threads()} threads"
    return {"size": size, "batch": batch, "train_samples_per_s": batch / step_s,
            "forward_samples_per_s": batch / forward_s, "ratio": forward_s / step_s, "peak_mib": peak_mib,
            "memory": memory, "amp": run.scaler.is_enabled(), "device": f"{run.device} ({name})", "epoch": epoch,
            "terms": sorted(terms)}


def main() -> None:
    from training.train import DEVICE_TYPES, uses_cuda

    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", nargs="+", default=["tiny", "small", "paper"])
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--device", choices=DEVICE_TYPES, default="auto",
                        help="auto (default): CUDA where torch sees it")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args.child, args.batch, args.steps, args.device)))
        return
    try:
        uses_cuda(args.device)  # here, not in each child, whose error would hide behind the subprocess's
    except ValueError as error:
        parser.error(str(error))
    print("| size | device | batch | train samples/s | forward-only samples/s | train/forward time | peak (MiB) |")
    print("|---|---|---|---|---|---|---|")
    timed_terms = []
    for size in args.sizes:
        out = subprocess.run([sys.executable, __file__, "--child", size, "--batch", str(args.batch), "--steps",
                              str(args.steps), "--device", args.device], capture_output=True, text=True,
                             check=True).stdout
        r = json.loads(out.strip().splitlines()[-1])
        print(f"| {size} | {r['device']}{', AMP' if r['amp'] else ''} | {r['batch']} | {r['train_samples_per_s']:.3f} | "
              f"{r['forward_samples_per_s']:.3f} | {1 / r['ratio']:.1f}x | {r['peak_mib']:.0f} {r['memory']} |")
        timed_terms.append(f"{size} at epoch {r['epoch']}: {', '.join(r['terms'])}")
    print("\nloss terms timed: " + "; ".join(timed_terms))


if __name__ == "__main__":
    main()
