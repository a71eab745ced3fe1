"""Build trees from QSM files or the embedded tall-spindle generator; with --views, scan them into a dataset.

    python headless/generate.py [--qsm FILE_OR_DIR] [--trees N] [--seed S] --out DIR
    python headless/generate.py --trees 46 --views 8 --preset orchard-tls --out data/fb
    blender -b -P headless/generate.py -- [the same arguments]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPOSITORY_ROOT = Path(__file__).resolve().parents[1]
if str(REPOSITORY_ROOT) not in sys.path:  # inside Blender the project is not installed
    sys.path.insert(0, str(REPOSITORY_ROOT))

from real2sim.config import BuildConfig  # noqa: E402
from real2sim.dataset import SAMPLES_RECORD, TREE_RECORD  # noqa: E402
from real2sim.dataset_config import PRESETS  # noqa: E402
from real2sim.radius_rules import RADIUS_RULES  # noqa: E402
from real2sim.scanner import PROFILES  # noqa: E402
from real2sim.skeleton import QSMFormatError  # noqa: E402

DEFAULT_OUT = "output"
TREE_GENERATORS = ("tall-spindle", "nozeran")  # FB trees, and the paper's NB baseline


def script_arguments(argv: list[str]) -> list[str]:
    """The script's own arguments: after '--' under Blender, after the script name under Python."""
    if "--" in argv:
        return argv[argv.index("--") + 1:]
    return argv[1:]


def parse_arguments(arguments: list[str]) -> argparse.Namespace:
    defaults = BuildConfig()
    parser = argparse.ArgumentParser(prog="headless/generate.py", description=__doc__.split("\n")[0])
    parser.add_argument("--qsm", type=Path, help="a QSM file or a folder of them; omit for the embedded default")
    parser.add_argument("--out", type=Path, default=Path(DEFAULT_OUT), help=f"output folder (default {DEFAULT_OUT})")
    parser.add_argument("--trees", type=int, default=3, help="embedded default trees to generate (default 3)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the generator and the sampling (default 0)")
    parser.add_argument("--generator", choices=TREE_GENERATORS, default=TREE_GENERATORS[0],
                        help="embedded tree generator without --qsm (default tall-spindle; nozeran: the NB baseline)")
    parser.add_argument("--radius-rule", choices=RADIUS_RULES, default=defaults.radius_rule)
    parser.add_argument("--taper-angle-deg", type=float, default=defaults.taper_angle_deg)
    parser.add_argument("--min-radius-m", type=float, default=defaults.min_radius_m)
    parser.add_argument("--bevel-resolution", type=int, default=defaults.bevel_resolution)
    parser.add_argument("--save-blend", action="store_true", help="also save each tree's scene as tree.blend")
    dataset = parser.add_argument_group("dataset (with --views)")
    dataset.add_argument("--views", type=int, help="scan every tree and write a dataset with this many partial views")
    dataset.add_argument("--preset", choices=PRESETS, default="orchard-tls")
    dataset.add_argument("--instrument", choices=sorted(PROFILES), default="riegl-vz400")
    dataset.add_argument("--angular-step-deg", type=float, help="scanner angular step (default: the instrument's)")
    dataset.add_argument("--engine", choices=("auto", "embree", "bvhtree"), default="auto", help="ray caster")
    dataset.add_argument("--name", help="dataset name, for the PCN index <name>.json (default: the --out folder name)")
    dataset.add_argument("--held-out-from-first", type=int, metavar="N",
                         help="draw val and test among the first N trees as an N-tree dataset would, and put "
                              "every later tree in train (grow the training set, keep the evaluation trees)")
    dataset.add_argument("--merge", action="store_true", help="only merge finished trees into manifest and index")
    parser.add_argument("--workers", type=int, default=1, help="processes building trees in parallel")
    parser.add_argument("--shard", help="i/n: build only every n-th tree from the i-th (cluster array jobs); "
                                        "with --views, run --merge once all shards are done")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)  # started by --workers
    parser.add_argument("--worker-part", help=argparse.SUPPRESS)  # "k/w": this worker's part of the jobs
    args = parser.parse_args(arguments)
    if args.trees < 1 or args.workers < 1:
        parser.error("--trees and --workers must be at least 1")
    args.shard = _part(parser, "--shard", args.shard)
    args.worker_part = _part(parser, "--worker-part", args.worker_part)
    if args.merge and args.views is None:
        parser.error("--merge needs --views (and the other dataset settings of the run)")
    if args.held_out_from_first is not None and args.views is None:
        parser.error("--held-out-from-first needs --views")
    return args


def _part(parser: argparse.ArgumentParser, flag: str, text: str | None) -> tuple[int, int]:
    """(i, n) from "i/n"; (0, 1), everything, when absent."""
    if text is None:
        return 0, 1
    try:
        index, count = (int(x) for x in text.split("/"))
    except ValueError:
        parser.error(f"{flag} {text!r} is not i/n")
    if not 0 <= index < count:
        parser.error(f"{flag} {text}: i must be in 0..n-1")
    return index, count


def build_config(args: argparse.Namespace) -> BuildConfig:
    return BuildConfig(
        radius_rule=args.radius_rule, taper_angle_deg=args.taper_angle_deg, min_radius_m=args.min_radius_m,
        bevel_resolution=args.bevel_resolution,
    )


def collect_jobs(args: argparse.Namespace) -> list:
    """Every tree to build, read and validated before anything is written."""
    from headless.tree_job import TreeJob
    from real2sim.nozeran_generator import generate_nozeran_tree
    from real2sim.orchard_generator import generate_tree, tree_seeds
    from real2sim.qsm import find_qsm_files, read_qsm

    if args.qsm is None:
        generate = generate_nozeran_tree if args.generator == "nozeran" else generate_tree
        jobs = []
        for k, seed in enumerate(tree_seeds(args.seed, args.trees)):
            tree = generate(f"tree_{k:03d}", seed)
            source = f"{args.generator} generator, seed {seed}"
            jobs.append(TreeJob(tree.qsm_spheres, source, args.seed, tree.true_spheres))
        return jobs
    jobs, seen = [], set()
    for path in find_qsm_files(args.qsm):
        for tree in read_qsm(path):
            if tree.tree_id in seen:  # QSM files are often all called QSM.mat: tell them apart by folder and format
                tree.tree_id = f"{path.parent.name}_{tree.tree_id}_{path.suffix.lstrip('.').lower()}"
            if tree.tree_id in seen:
                raise QSMFormatError(f"{path}: tree id {tree.tree_id!r} is already used by another input")
            seen.add(tree.tree_id)
            jobs.append(TreeJob(tree, str(path), args.seed))
    return jobs


def run(arguments: list[str]) -> int:
    args = parse_arguments(arguments)
    try:
        config = build_config(args)
        jobs = collect_jobs(args)
        dataset_run = _dataset_run(args, config) if args.views is not None else None
        if dataset_run is not None:
            dataset_run.start(jobs)  # every shard plans alike: the plan is made from all trees
    except (QSMFormatError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    if args.merge:
        return _merge(dataset_run)
    from headless.tree_job import is_finished

    for index, count in (args.shard, args.worker_part):
        jobs = jobs[index::count]
    todo = [job for job in jobs
            if not (dataset_run.is_finished(job) if dataset_run else is_finished(args.out, job, config))]
    if args.workers > 1 and len(todo) > 1:
        record = SAMPLES_RECORD if dataset_run is not None else TREE_RECORD
        status = _run_workers(args, arguments, len(jobs), len(jobs) - len(todo), record)
    else:
        status = _run_here(args, config, dataset_run, len(jobs), todo)
    if status or args.worker:
        return status
    print(f"{len(jobs)} trees in {args.out / 'trees'} ({len(todo)} built, {len(jobs) - len(todo)} already there)")
    if dataset_run is not None and args.shard == (0, 1):
        return _merge(dataset_run)
    return 0


def _run_here(args: argparse.Namespace, config: BuildConfig, dataset_run, total: int, todo: list) -> int:
    """Build (and with --views, scan) the jobs in this process, with one progress bar."""
    import bpy

    from headless.tree_job import run_tree_job
    from real2sim.progress import progress_bar

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bar = progress_bar(total, "trees", disable=args.no_progress)
    bar.update(total - len(todo))
    for job in todo:
        bar.set_postfix_str(job.spheres.tree_id)
        if dataset_run is not None:
            dataset_run.run_job(job, save_blend=args.save_blend)
        else:
            run_tree_job(job, config, args.out, save_blend=args.save_blend)
        bar.update(1)
    bar.close()
    return 0


def _dataset_run(args: argparse.Namespace, config: BuildConfig):
    from headless.dataset_run import DatasetRun, layout_for
    from real2sim.dataset_config import preset_config

    dataset = preset_config(args.preset, args.views, args.angular_step_deg, args.instrument)
    return DatasetRun(layout_for(args.out, args.name, dataset), config, dataset, args.seed, args.engine,
                      args.held_out_from_first)


def _merge(dataset_run) -> int:
    from real2sim.dataset import DatasetError, check_dataset, summary_line

    try:
        manifest = dataset_run.finish()
    except (DatasetError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    problems = check_dataset(dataset_run.layout.root)
    for problem in problems:
        print(f"error: {problem}", file=sys.stderr)
    if problems:
        return 1
    print(f"dataset {dataset_run.layout.root}: {summary_line(manifest)}")
    return 0


def _worker_command(arguments: list[str], part: str) -> list[str]:
    import bpy

    script = str(Path(__file__).resolve())
    own = [*arguments, "--worker-part", part, "--no-progress", "--workers", "1", "--worker"]
    if bpy.app.binary_path:  # inside Blender: workers are Blender processes too
        return [bpy.app.binary_path, "-b", "--factory-startup", "-P", script, "--", *own]
    return [sys.executable, script, *own]


def _run_workers(args: argparse.Namespace, arguments: list[str], total: int, finished: int, record: str) -> int:
    """Run the jobs in args.workers processes; one progress bar counts the records they write."""
    from real2sim.progress import progress_bar

    trees = args.out / "trees"
    before = record_times(trees, record)
    logs = [tempfile.TemporaryFile(mode="w+") for _ in range(args.workers)]  # a pipe could fill and stall a worker
    workers = [subprocess.Popen(_worker_command(arguments, f"{i}/{args.workers}"), stdout=subprocess.DEVNULL,
                                stderr=log) for i, log in enumerate(logs)]
    bar = progress_bar(total, "trees", disable=args.no_progress)
    bar.update(finished)
    while any(w.poll() is None for w in workers):
        time.sleep(0.5)
        done = count_new_records(trees, record, before)
        if done + finished > bar.n:
            bar.update(done + finished - bar.n)
    bar.close()
    status = 0
    for worker, log in zip(workers, logs):
        if worker.returncode != 0:
            log.seek(0)
            print(log.read().strip(), file=sys.stderr)
            status = 1
        log.close()
    return status


def record_times(trees: Path, record: str) -> dict[Path, int]:
    """{tree record path: modification time in ns} for every tree folder's record now."""
    return {path: path.stat().st_mtime_ns for path in trees.glob(f"*/{record}")}


def count_new_records(trees: Path, record: str, before: dict[Path, int]) -> int:
    """How many tree records were written (new or rewritten) since the snapshot ``before``."""
    # A snapshot, not a clock: a resumed run's old records must not count as this run's work.
    return sum(1 for path, mtime in record_times(trees, record).items() if before.get(path) != mtime)


def main() -> None:
    sys.exit(run(script_arguments(sys.argv)))


if __name__ == "__main__":
    main()
