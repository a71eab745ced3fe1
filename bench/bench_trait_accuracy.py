"""Trait accuracy of one exported model against the raw partials, on one split of a dataset (the report's rows).

    python bench/bench_trait_accuracy.py --model MODEL.onnx --data DATASET [--split test|val] [--views 1] [--workers 2]
                                         [--mirrors 1-4]

Runs the Sim2Real report's measurement (training.sim2real_report) for its rows in one process: the
raw partial (baseline), the model's completion, the scan with the completion where the scan cannot
measure ("scan first", derived from the two), and the ground-truth complete cloud (the
characterizer's floor), with the report's `tiny` budget trait options, pruning rules and completion
reading (the median over 4 mirrored completions; ``--mirrors 1`` reads the completion alone), and prints
the table and the model-to-baseline ratios of diameter and angle MAE (below 1: the model helps).
Choices between models or settings are made on `--split val`; the test split only reports them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    from onnx_export.runtime import CompletionReading
    from real2sim.trait_metrics import error_summary
    from training.sim2real_report import (BASELINE, Row, load_report_config, markdown_table, measure_rows,
                                          score_row, test_branches, true_decisions)

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--split", default="test", help="the split whose branches are measured (default test)")
    parser.add_argument("--views", type=int, default=1, help="views per test branch to measure (default 1)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime threads")
    parser.add_argument("--mirrors", type=int, help="mirrored completions per view whose traits' median is read "
                                                    "(default: the tiny budget's [completion] mirrors)")
    args = parser.parse_args()
    config = load_report_config("tiny")
    reading = config.completion if args.mirrors is None else CompletionReading(args.mirrors)
    branches = test_branches(args.data, config.traits, args.split)
    truth = true_decisions(branches, config.pruning)
    model_row = Row(f"model {args.model.name}", "model")
    rows = (BASELINE, model_row, Row(f"{model_row.name}, scan first", "scan-first", completes=model_row.name),
            Row("Ground truth (complete)", "complete"))
    start = time.perf_counter()
    by_row = measure_rows(rows, branches, args.views, {model_row.name: args.model}, config.traits, args.threads,
                          args.workers, reading)
    print(f"[bench] measured in {time.perf_counter() - start:.0f} s", flush=True)
    measured = [by_row[row.name] for row in rows]
    scores = [score_row(row, m, truth, args.views, config.pruning) for row, m in zip(rows, measured)]
    print(markdown_table(scores))
    baseline = scores[0]
    for model in scores[1:3]:
        print(f"{model.row} / baseline: diameter MAE {model.diameter_mm.mae / baseline.diameter_mm.mae:.2f}, "
              f"angle MAE {model.crotch_angle_deg.mae / baseline.crotch_angle_deg.mae:.2f}, "
              f"CD-l1 {model.cd_l1_x1000 / baseline.cd_l1_x1000:.2f}")
    # The raw scan cannot measure some branches that a completion can; the ratio above then
    # compares different sets, so the same ratio on the branches both measured follows.
    for trait in ("diameter_mm", "crotch_angle_deg"):
        both = [(b, m) for b, m in zip(measured[0], measured[1])
                if getattr(b.traits, trait) is not None and getattr(m.traits, trait) is not None]
        truth_values = [getattr(b.branch.truth, trait) for b, _ in both]
        base_mae, model_mae = (error_summary([getattr(pair[i].traits, trait) for pair in both], truth_values).mae
                               for i in (0, 1))
        print(f"{trait} on the {len(both)} cases both measured: MAE baseline {base_mae:.2f}, model {model_mae:.2f}, "
              f"ratio {model_mae / base_mae if base_mae else float('nan'):.2f}")


if __name__ == "__main__":
    main()
