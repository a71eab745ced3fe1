"""The bundled model's circles fitted to the whole scan (format 3) against the resample alone: latency, memory.

    python bench/bench_scan_input.py [--model M.onnx] [--baseline-model B.onnx] [--points 2048 4096 8192]
                                     [--batches 1 16] [--threads 2] [--repeats 3]

One process, one onnxruntime session of the model (default: the bundled onnx_export/models/branch_completion.onnx). For each scan size and
batch, the same normalised partials run twice: with the resample as the scan (what the graph computed
before format 3, the baseline) and with the whole scan of that many points (ours). With --baseline-model
the baseline is that model (a second session) on the same whole scan instead: the cost of what one
export's graph adds over another's. Latency: the median of the timed runs after one warm-up, per branch,
and ours over the baseline. Memory: the process's peak resident set (VmHWM) after each row; it only
rises, so a row that adds nothing to it needed no more.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from onnx_export.runtime import MAX_SCAN_POINTS, BranchCompleter, default_model_path  # noqa: E402


def tube_scan(points: int, seed: int) -> np.ndarray:
    """(points, 3) metres: the scanned half of a 60 cm branch, 25 mm thick at its base, 12 mm at its tip."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(0.0, 0.6, points)
    angle = rng.uniform(-0.5 * np.pi, 0.5 * np.pi, points)
    radius = 0.0125 * (1 - 0.5 * t / 0.6) + rng.normal(0.0, 0.0005, points)
    return np.column_stack([t, radius * np.cos(angle), 0.4 * t + radius * np.sin(angle)])


def peak_resident_mb() -> float:
    """The process's peak resident set (VmHWM), MB; nan where /proc is not there."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def timed(run, repeats: int) -> float:
    """Median seconds of `repeats` calls of run() after one warm-up."""
    run()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=default_model_path())
    parser.add_argument("--baseline-model", type=Path, default=None)
    parser.add_argument("--points", type=int, nargs="+", default=[2048, 4096, MAX_SCAN_POINTS])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    completer = BranchCompleter(args.model, threads=args.threads)
    baseline_completer = None
    if args.baseline_model is not None:
        baseline_completer = BranchCompleter(args.baseline_model, threads=args.threads)
    for model in (completer, baseline_completer):
        if model is not None and not model.takes_scan:
            print(f"{model.path}: the model takes no scan input (format {model.format_version})")
            return 1
    baseline_name = "resample" if baseline_completer is None else "baseline"
    against = "" if baseline_completer is None else f" against {baseline_completer.path.name}, the same scans"
    print(f"{completer.path.name}{against}, {args.threads} threads; latency per branch (ms), peak resident set "
          f"after the row")
    print(f"{'scan points':>11} {'batch':>5} {baseline_name:>9} {'whole scan':>10} {'ratio':>6} {'peak MB':>8}")
    for points in args.points:
        for batch in args.batches:
            prepared = [completer.prepare(tube_scan(points, seed)) for seed in range(batch)]
            partial = np.stack([x for x, _ in prepared])
            scan = np.stack([completer.prepare_scan(tube_scan(points, seed), norm)
                             for seed, (_, norm) in enumerate(prepared)])
            if baseline_completer is None:
                baseline = timed(lambda: completer.run_normalised(partial), args.repeats) / batch
            else:
                baseline = timed(lambda: baseline_completer.run_normalised(partial, scan), args.repeats) / batch
            ours = timed(lambda: completer.run_normalised(partial, scan), args.repeats) / batch
            print(f"{scan.shape[1]:>11} {batch:>5} {1000 * baseline:>9.1f} {1000 * ours:>10.1f} "
                  f"{ours / baseline:>6.2f} {peak_resident_mb():>8.0f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
