"""Trait measuring time: measure_branch with the circle fits' RANSAC start scored all trials at once (ours)
against one trial at a time (the baseline, tests/geometry_reference.circle_consensus_loop), in one run.

    python bench/bench_traits.py --data DATASET [--split val] [--branches 12] [--views 1]

Every view of the first ``--branches`` samples of the split is measured with the Sim2Real report's
`tiny` trait options (as the report and bench_trait_accuracy do), once with each start, the two
alternating per cloud so that a noisy machine slows both alike. The two must give the same traits;
the bench stops if they do not.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def main() -> None:
    from geometry_reference import circle_consensus_loop

    import real2sim.traits as traits
    from real2sim.io_points import read_points
    from training.sim2real_report import _traits_of, load_report_config, test_branches

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--branches", type=int, default=12)
    parser.add_argument("--views", type=int, default=1)
    args = parser.parse_args()
    options = load_report_config("tiny").traits
    branches = test_branches(args.data, options, args.split)[:args.branches]
    vectorised = traits._circle_consensus
    seconds = {"one trial at a time": 0.0, "all trials at once": 0.0}
    points = 0
    for branch in branches:
        for view in range(args.views):
            cloud = read_points(branch.partial_paths[view])
            points += len(cloud)
            rows = {}
            for name, consensus in (("one trial at a time", circle_consensus_loop), ("all trials at once", vectorised)):
                traits._circle_consensus = consensus
                start = time.perf_counter()
                rows[name] = _traits_of((cloud, branch.trunk_centres_m, branch.trunk_radii_m, options)).row()
                seconds[name] += time.perf_counter() - start
            traits._circle_consensus = vectorised
            if len({repr(row) for row in rows.values()}) != 1:
                sys.exit(f"{branch.sample_id} view {view}: the two starts gave different traits: {rows}")
    clouds = len(branches) * args.views
    print(f"{clouds} clouds of {args.split} ({points / clouds:.0f} points on average), identical traits")
    for name, total in seconds.items():
        print(f"{name:>20}: {total:6.1f} s, {total / clouds:.2f} s a cloud")
    print(f"ratio (one at a time / all at once): {seconds['one trial at a time'] / seconds['all trials at once']:.2f}x")


if __name__ == "__main__":
    main()
