"""Training speed: samples per second and peak memory of one training step, per model size, on this machine.

Each size runs in its own child process (so peak memory is its own): a synthetic batch of the
dataset's shapes (partial at the config's input size, complete 16384, skeleton 100), the
configured variant (joint-gsv: discriminator, every loss), stage 2, at the first epoch where
every loss term is on (the adversarial and variance terms start late in `small`), one warm-up
step, then timed steps. The baseline in the same run is the forward pass alone, so the ratio shows what
the losses, the discriminator and the backward pass cost.

    python bench/bench_training.py [--sizes tiny small paper] [--batch 2] [--steps 3]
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


def measure(size: str, batch: int, steps: int) -> dict:
    import torch

    from training.config import load_config
    from training.train import build_run, train_step

    torch.manual_seed(0)
    config = load_config(size)
    run = build_run(config, 2, torch.device("cuda" if torch.cuda.is_available() else "cpu"))
    sample = synthetic_batch(config, batch, run.device)
    epoch = max(config.loss.gan_from_epoch, config.loss.variance_from_epoch)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    terms = train_step(run, sample, epoch=epoch)
    start = time.perf_counter()
    for _ in range(steps):
        train_step(run, sample, epoch=epoch)
    step_s = (time.perf_counter() - start) / steps
    run.model.eval()
    with torch.no_grad():
        start = time.perf_counter()
        for _ in range(steps):
            run.model(sample["partial"])
        forward_s = (time.perf_counter() - start) / steps
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"size": size, "batch": batch, "train_samples_per_s": batch / step_s, "forward_samples_per_s": batch / forward_s,
            "ratio": forward_s / step_s, "peak_rss_mib": peak_mib, "rss_before_mib": before / 1024,
            "device": str(run.device), "threads": torch.get_num_threads(), "epoch": epoch, "terms": sorted(terms)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", nargs="+", default=["tiny", "small", "paper"])
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args.child, args.batch, args.steps)))
        return
    print("| size | device | batch | train samples/s | forward-only samples/s | train/forward time | peak RSS (MiB) |")
    print("|---|---|---|---|---|---|---|")
    timed_terms = []
    for size in args.sizes:
        out = subprocess.run([sys.executable, __file__, "--child", size, "--batch", str(args.batch), "--steps",
                              str(args.steps)], capture_output=True, text=True, check=True).stdout
        r = json.loads(out.strip().splitlines()[-1])
        print(f"| {size} | {r['device']} ({r['threads']} threads) | {r['batch']} | {r['train_samples_per_s']:.3f} | "
              f"{r['forward_samples_per_s']:.3f} | {1 / r['ratio']:.1f}x | {r['peak_rss_mib']:.0f} |")
        timed_terms.append(f"{size} at epoch {r['epoch']}: {', '.join(r['terms'])}")
    print("\nloss terms timed: " + "; ".join(timed_terms))


if __name__ == "__main__":
    main()
