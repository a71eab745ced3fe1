"""Furthest point sampling: the torch loop (traced into ONNX) against the numpy loop (CPU training), in one run.

``training.ops.furthest_point_sample`` runs its count-step loop in numpy on CPU tensors outside a
trace, and in torch ops otherwise. Both pick the same indices (checked here, and by the tests).
Each shape is timed as the median of ``--repeats`` calls of each loop, the two alternating so
that a noisy machine slows both alike, on random float32 clouds. ``--step`` also times one
``small`` training step (the given variant, bench_training's random batch of 8) with each loop.

    python bench/bench_fps.py [--threads 2] [--repeats 7] [--step joint-gsv]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# (B, N, count): the small model's grouper and queries, and the discriminator's first level.
SHAPES = [(8, 2048, 256), (8, 2048, 64), (8, 256, 128), (8, 4096, 128)]


def alternate(calls: dict, repeats: int) -> dict[str, float]:
    """Median seconds of each zero-argument call, run in turn repeats times after one warm-up each."""
    for call in calls.values():
        call()
    times = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            start = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def time_step(variant: str, repeats: int) -> dict[str, float]:
    """Median seconds of a small training step with the numpy FPS loop and with the torch one."""
    import torch

    from bench_training import synthetic_batch
    from training import ops
    from training.config import load_config
    from training.train import build_run, train_step

    config = load_config("small", variant)
    torch.manual_seed(0)
    run = build_run(config, 2, torch.device("cpu"))
    batch = synthetic_batch(config, 8, run.device)
    in_numpy = ops._fps_in_numpy

    def step(use_numpy: bool):
        ops._fps_in_numpy = in_numpy if use_numpy else (lambda points: False)
        try:
            train_step(run, batch, epoch=config.loss.gan_from_epoch)
        finally:
            ops._fps_in_numpy = in_numpy

    return alternate({"torch": lambda: step(False), "numpy": lambda: step(True)}, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--step", metavar="VARIANT", help="also time a small training step: adapointr, joint-gs, "
                                                          "joint-gsv")
    args = parser.parse_args()
    import torch

    from training import ops

    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, float32, median of {args.repeats}\n")
    print("| B | N | count | torch loop | numpy loop | torch/numpy | same picks |")
    print("|---|---|---|---|---|---|---|")
    for batch, n, count in SHAPES:
        points = torch.rand(batch, n, 3, generator=torch.Generator().manual_seed(n + count))
        times = alternate({"torch": lambda: ops._furthest_point_sample_torch(points, count),
                           "numpy": lambda: ops._furthest_point_sample_numpy(points, count)}, args.repeats)
        same = torch.equal(ops._furthest_point_sample_torch(points, count),
                           ops._furthest_point_sample_numpy(points, count))
        print(f"| {batch} | {n} | {count} | {times['torch'] * 1e3:.1f} ms | {times['numpy'] * 1e3:.1f} ms "
              f"| {times['torch'] / times['numpy']:.1f} | {same} |", flush=True)
    if args.step:
        times = time_step(args.step, max(3, args.repeats // 2))
        print(f"\nsmall {args.step} training step (B = 8): torch FPS {times['torch']:.2f} s, numpy FPS "
              f"{times['numpy']:.2f} s, ratio {times['torch'] / times['numpy']:.2f}")


if __name__ == "__main__":
    main()
