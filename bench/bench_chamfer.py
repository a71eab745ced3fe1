"""Chamfer distance: the naive full-matrix one, the chunked brute-force search and the KD-tree search, in the same run.

All compute PoinTr's CD-l1 per sample, forward and backward (gradients to both clouds):

- naive: the full B x N x M ``square_distances`` matrix (|a|^2 + |b|^2 - 2ab, in autograd),
  min over each axis, sqrt. Its backward keeps B x N x M tensors alive.
- chunked: ``training.ops.chamfer_distance(search="brute")`` (index search in chunks of
  ``--chunk`` rows without autograd, then distances of the selected pairs recomputed with
  autograd).
- kdtree: ``training.ops.chamfer_distance(search="kdtree")`` (the same, the index found by a
  scipy KD-tree per sample; CPU only). On CPU this is what ``search="auto"`` runs.

Measured per configuration, in a fresh child process each, on random clouds in the unit
cube (float32): median wall time of ``--repeats`` forward+backward calls after one warm-up,
and peak memory of the call above what was held before it:
- CUDA: ``torch.cuda.max_memory_allocated`` minus ``memory_allocated`` before (allocator
  bytes, not reserved).
- CPU: peak resident set size of the child (``resource`` ru_maxrss, i.e. VmHWM) minus its
  resident size just before the first call (inputs allocated, torch imported). tracemalloc
  is not used: it sees only Python's allocator, not tensor storage.
A naive configuration whose estimated need (5 B x N x M values) exceeds half the available
memory is skipped rather than run into the OOM killer.

    python bench/bench_chamfer.py [--device cpu|cuda] [--sizes 2048 8192 16384] [--batches 1 4]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def naive_chamfer_l1(a, b):
    import torch

    from training.ops import square_distances

    d = square_distances(a, b)  # (B, N, M), all of it in the autograd graph
    ab = d.min(dim=2).values
    ba = d.min(dim=1).values
    # Same zero-safe sqrt as the chunked version, so only the search differs.
    root = lambda x: torch.where(x > 0, torch.sqrt(torch.where(x > 0, x, torch.ones_like(x))), torch.zeros_like(x))  # noqa: E731
    return (root(ab).mean(1) + root(ba).mean(1)) / 2


def vm_rss_bytes() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def child(method: str, batch: int, n: int, device: str, chunk: int, repeats: int) -> dict:
    import torch

    from training.ops import chamfer_distance

    gen = torch.Generator().manual_seed(batch * 100003 + n)
    a = torch.rand(batch, n, 3, generator=gen).to(device).requires_grad_(True)
    b = torch.rand(batch, n, 3, generator=gen).to(device).requires_grad_(True)
    search = "kdtree" if method == "kdtree" else "brute"
    fn = naive_chamfer_l1 if method == "naive" else (lambda x, y: chamfer_distance(x, y, "l1", chunk, search))
    cuda = device.startswith("cuda")

    def sync():
        if cuda:
            torch.cuda.synchronize()

    if cuda:
        sync()
        torch.cuda.reset_peak_memory_stats()
        before = torch.cuda.memory_allocated()
    else:
        before = vm_rss_bytes()
    times = []
    for i in range(repeats + 1):
        a.grad = b.grad = None
        sync()
        t0 = time.perf_counter()
        value = fn(a, b)
        value.sum().backward()
        sync()
        if i:
            times.append(time.perf_counter() - t0)
    if cuda:
        peak = torch.cuda.max_memory_allocated() - before
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - before
    return {
        "time_s": statistics.median(times),
        "peak_bytes": peak,
        "value": value.detach().cpu().tolist(),
        "grad_a_sum": float(a.grad.abs().sum()),
    }


def mem_available() -> int:
    with open("/proc/meminfo") as fh:
        for line in fh:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return 1 << 62


def run_one(method, batch, n, args) -> dict | None:
    cmd = [sys.executable, __file__, "--child", method, str(batch), str(n),
           "--device", args.device, "--chunk", str(args.chunk), "--repeats", str(args.repeats_for(n))]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        print(f"  {method} B={batch} N={n} failed (rc {proc.returncode}): {proc.stderr[-500:]}", file=sys.stderr)
        return None
    return json.loads(proc.stdout.strip().splitlines()[-1])


def fmt_mem(x, missing="skipped"):
    return missing if x is None else f"{x / 2**20:,.0f} MiB"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda if available)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[2048, 8192, 16384])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--chunk", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=None, help="timed calls (default 5, 2 from N=8192)")
    parser.add_argument("--child", nargs=3, metavar=("METHOD", "B", "N"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.device is None:
        import torch

        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    args.repeats_for = lambda n: args.repeats or (5 if n < 8192 else 2)
    if args.child:
        method, batch, n = args.child[0], int(args.child[1]), int(args.child[2])
        print(json.dumps(child(method, batch, n, args.device, args.chunk, args.repeats_for(n))))
        return

    import torch

    what = ("torch.cuda.max_memory_allocated above the start" if args.device.startswith("cuda")
            else "peak RSS (ru_maxrss) above the RSS before the call, per fresh child process")
    print(f"device {args.device}, torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"float32, CD-l1 forward+backward, chunk {args.chunk}; memory = {what}\n")
    cpu = not args.device.startswith("cuda")
    print("| B | N = M | naive time | chunked time | kdtree time | naive/chunked | chunked/kdtree "
          "| naive peak | chunked peak | kdtree peak | max abs diff to chunked |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    budget = torch.cuda.get_device_properties(0).total_memory if not cpu else mem_available()
    for batch in args.batches:
        for n in args.sizes:
            chunked = run_one("chunked", batch, n, args)
            if chunked is None:
                continue
            need = 5 * batch * n * n * 4
            naive = run_one("naive", batch, n, args) if need < budget / 2 else None
            tree = run_one("kdtree", batch, n, args) if cpu else None
            time_of = lambda r: "-" if r is None else f"{r['time_s']:.3f} s"  # noqa: E731
            ratio = lambda x, y: "-" if x is None or y is None else f"{x['time_s'] / y['time_s']:.2f}"  # noqa: E731
            diff = max((abs(x - y) for r in (naive, tree) if r is not None
                        for x, y in zip(r["value"], chunked["value"])), default=0.0)
            naive_time = time_of(naive) if naive is not None else f"skipped (needs ~{need / 2**30:.0f} GiB)"
            print(f"| {batch} | {n} | {naive_time} | {time_of(chunked)} | {time_of(tree)} | {ratio(naive, chunked)} "
                  f"| {ratio(chunked, tree)} | {fmt_mem(naive and naive['peak_bytes'])} "
                  f"| {fmt_mem(chunked['peak_bytes'])} | {fmt_mem(tree and tree['peak_bytes'], '-')} | {diff:.2e} |",
                  flush=True)


if __name__ == "__main__":
    main()
