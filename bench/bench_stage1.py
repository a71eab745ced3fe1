"""Does stage 1 on the project's own corpus help stage 2? Scratch against pretrained, same seed, same stage-2 steps.

In one process: (a) stage 2 from scratch on a branch dataset; (b) for each corpus, stage 1 on
it, then stage 2 on the branch dataset initialised from stage 1's best.pt (``--init``). Every
stage-2 run has the same config, seed, data order and number of steps. Printed: each run's
validation CD-l1 x 1000 per epoch (training's own, normalised units) and the test CD-l1 x 1000
in metres of its best.pt (chosen on val) over every test view, and its ratio to scratch.
A corpus folder without a manifest is made first (real2sim.stage1_corpus); --reuse scores
runs already finished in --out instead of training them again.

    python bench/bench_stage1.py --data /work/data/fb16 --corpus /work/data/s1_branches [/work/data/s1_mixed]
                                 [--config tiny] [--stage1-epochs 1] [--stage2-epochs 2] [--out /tmp/bench_stage1]
"""

from __future__ import annotations

import argparse
import csv
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _steps(data: Path, split: str, batch: int) -> int:
    from training.data import BranchDataset

    n = len(BranchDataset(data, split, 16))
    return n // batch if n >= 2 * batch else -(-n // batch)  # training.train drops the last partial batch


def _val_curve(run: Path) -> list[float]:
    with open(run / "log.csv") as f:
        return [float(row["val_cd_l1_x1000"]) for row in csv.DictReader(f)]


def _test_cd_l1_mm(checkpoint: Path, data: Path, split: str = "test", batch_size: int = 8) -> float:
    """Mean CD-l1 x 1000 in metres of a checkpoint's dense output over every view of a split (as training.evaluate).

    Only CD-l1: training.evaluate's three chamfer-type metrics against 16384 points cost
    about 7 s per 8 clouds on this CPU, more than the stage-2 run they score.
    """
    import torch

    from training import ops
    from training.config import config_from_checkpoint
    from training.data import BranchDataset, collate
    from training.model import BranchCompletionModel
    from training.train import load_weights, read_checkpoint

    state = read_checkpoint(checkpoint)
    config = config_from_checkpoint(state["config"], str(checkpoint))
    model = BranchCompletionModel(config.model)
    load_weights(model, state["model"], str(checkpoint))
    model.eval()
    dataset = BranchDataset(data, split, config.model.input_points, augment=False, seed=config.train.seed)
    total, count = 0.0, 0
    with torch.no_grad():
        for view in range(dataset.views):
            dataset.fixed_view = view
            for start in range(0, len(dataset), batch_size):
                batch = collate([dataset[i] for i in range(start, min(start + batch_size, len(dataset)))])
                scale, center = batch["scale"][:, None, None], batch["center"][:, None, :]
                dense = model(batch["partial"])["dense"] * scale + center  # back to metres
                complete = batch["complete"] * scale + center
                total += float(ops.chamfer_distance(dense, complete, norm="l1").sum())
                count += len(dense)
    return 1000.0 * total / count


def _train(config, data: Path, out: Path, stage: int, epochs: int, init: Path | None = None,
           reuse: bool = False) -> float:
    from training.train import train

    if reuse and (out / "best.pt").exists() and len(_val_curve(out)) == epochs:
        return float("nan")
    shutil.rmtree(out, ignore_errors=True)  # a fresh run, not a continuation of an older bench's
    start = time.monotonic()
    train(config, data, out, stage=stage, init=init, epochs=epochs, progress=False)
    return time.monotonic() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="the stage-2 branch dataset")
    parser.add_argument("--corpus", type=Path, nargs="+", required=True,
                        help="stage-1 corpora, one pretrained run each")
    parser.add_argument("--corpus-samples", type=int, default=1024, help="size of a corpus that has to be made")
    parser.add_argument("--corpus-views", type=int, default=4)
    parser.add_argument("--generic-fraction", type=float, default=0.0, help="for a corpus that has to be made")
    parser.add_argument("--config", default="tiny")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stage1-epochs", type=int, default=1)
    parser.add_argument("--stage2-epochs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("/tmp/bench_stage1"))
    parser.add_argument("--threads", type=int, default=1, help="torch threads (on a shared 2-core CPU, 2 stall)")
    parser.add_argument("--reuse", action="store_true", help="score finished runs in --out instead of training again")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)

    from real2sim.stage1_corpus import Stage1CorpusConfig, write_corpus
    from training.config import load_config

    base = load_config(args.config)
    config = replace(base, train=replace(base.train, seed=args.seed))
    for corpus in args.corpus:
        if not (corpus / "manifest.json").exists():
            start = time.monotonic()
            write_corpus(corpus, Stage1CorpusConfig(samples=args.corpus_samples, views=args.corpus_views,
                                                    generic_fraction=args.generic_fraction), args.seed)
            print(f"made {corpus} in {time.monotonic() - start:.0f} s", flush=True)
    batch = config.train.batch_size
    stage2_steps = args.stage2_epochs * _steps(args.data, "train", batch)
    print(f"config {args.config} ({config.variant}), seed {args.seed}, {torch.get_num_threads()} torch threads, "
          f"stage 2: {args.stage2_epochs} epochs = {stage2_steps} steps of batch {batch} on {args.data}", flush=True)

    rows = []
    seconds = _train(config, args.data, args.out / "scratch", 2, args.stage2_epochs, reuse=args.reuse)
    rows.append(("scratch", "-", 0, 0.0, seconds, args.out / "scratch"))
    print(f"scratch: {seconds:.0f} s, val curve {_val_curve(args.out / 'scratch')}", flush=True)
    for k, corpus in enumerate(args.corpus):
        stage1 = args.out / f"stage1_{k}"
        stage1_seconds = _train(config, corpus, stage1, 1, args.stage1_epochs, reuse=args.reuse)
        stage1_steps = args.stage1_epochs * _steps(corpus, "train", batch)
        run = args.out / f"pretrained_{k}"
        seconds = _train(config, args.data, run, 2, args.stage2_epochs, init=stage1 / "best.pt", reuse=args.reuse)
        rows.append((f"stage 1 on {corpus.name}", str(corpus), stage1_steps, stage1_seconds, seconds, run))
        print(f"{corpus.name}: stage 1 {stage1_seconds:.0f} s ({stage1_steps} steps, corpus val curve "
              f"{_val_curve(stage1)}), stage 2 {seconds:.0f} s, val curve {_val_curve(run)}", flush=True)

    scores = [(min(_val_curve(row[-1])), _test_cd_l1_mm(row[-1] / "best.pt", args.data)) for row in rows]
    print()
    print("| run | stage-1 steps | stage-1 s | stage-2 s | val CD-l1 x1000 per epoch (normalised) | best val "
          "| test CD-l1 x1000 (metres, best.pt) | test / scratch |")
    print("|---|---|---|---|---|---|---|---|")
    for (name, _, steps1, s1, s2, run), (val, test) in zip(rows, scores):
        curve = ", ".join(f"{v:.1f}" for v in _val_curve(run))
        print(f"| {name} | {steps1} | {s1:.0f} | {s2:.0f} | {curve} | {val:.1f} | {test:.3f} | "
              f"{test / scores[0][1]:.3f} |")


if __name__ == "__main__":
    main()
