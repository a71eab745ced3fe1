"""Join branch datasets (DESIGN 4.2) into one: the first keeps its splits, the others' trees join one split.

    python -m real2sim.dataset join OUT FIRST OTHER... [--into train|val|test|own] [--name NAME] [--copy]

What a join is for: more training trees for a model while its validation and test trees stay
those of an earlier dataset, so the new model's readings compare with the old ones branch by
branch. ``--into own`` keeps every source's splits instead.

* Every source must pass :func:`real2sim.dataset.check_dataset`; all must have the same view
  count and taxonomy.
* The first source's tree and sample ids are kept. Every other source's ids get the prefix
  ``<its dataset name>_`` (``tree_003`` of dataset ``s300`` becomes ``s300_tree_003``, its
  sample ``tree_003_b007`` becomes ``s300_tree_003_b007``), so ids never collide and a sample
  id stays ``<tree id>_b<branch>``.
* Sample files and the tree folders' scans are hard links (``--copy`` copies), so a join costs
  no disk and leaves the sources untouched; the files that name a tree (``samples.json``,
  ``tree.json``, the skeletal-sphere CSVs) are rewritten with its new id and split.
* OUT gets a plan first (``dataset.json``, whose ``parameters.join`` records every source: its
  path, name, seed, parameters and prefix), then each tree, then the product's own merge and
  check. A join stopped part way resumes when run again with the same arguments: finished
  trees are skipped. ``seed`` is null, since the trees come from several generator runs.

Standard library over :mod:`real2sim.dataset` (so it runs inside Blender too).
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path

from .atomic import atomic_write_bytes, place_file
from .dataset import (
    MANIFEST_FILE,
    PLAN_FILE,
    SAMPLES_RECORD,
    SPLITS,
    TREE_RECORD,
    DatasetError,
    DatasetLayout,
    check_dataset,
    merge,
    read_plan,
    write_plan,
    write_samples_record,
)
from .progress import progress_bar

__all__ = ["JOIN_SPLITS", "join_datasets"]

JOIN_SPLITS = (*SPLITS, "own")  # "own": every source keeps its own splits
_SHOWN_PROBLEMS = 5  # of a source that fails the check; `python -m real2sim.dataset check` lists them all


@dataclass(frozen=True)
class _Source:
    """One dataset to join: where it is, its manifest, and how its ids and splits change."""

    root: Path
    manifest: dict
    prefix: str  # "" for the first source
    into: str | None  # None: the trees keep their splits

    @property
    def layout(self) -> DatasetLayout:
        m = self.manifest
        return DatasetLayout(self.root, m["name"], m["taxonomy_id"], m["taxonomy_name"])

    def new_split(self, tree: dict) -> str:
        return self.into or tree["split"]


def _read_source(root: Path) -> dict:
    """The manifest of a valid dataset at ``root``; DatasetError naming the folder and its first problems."""
    problems = check_dataset(root)
    if problems:
        shown = "\n".join(f"  {p}" for p in problems[:_SHOWN_PROBLEMS])
        more = f"\n  ... and {len(problems) - _SHOWN_PROBLEMS} more" if len(problems) > _SHOWN_PROBLEMS else ""
        raise DatasetError(f"{root}: cannot be joined, it has {len(problems)} problem(s) "
                           f"(python -m real2sim.dataset check {root} lists them):\n{shown}{more}")
    return json.loads((root / MANIFEST_FILE).read_bytes())


def _sources(first: Path, others: list[Path], into: str) -> list[_Source]:
    """The sources with their prefixes; DatasetError when their views or taxonomies differ."""
    if into not in JOIN_SPLITS:
        raise ValueError(f"into {into!r} must be one of {', '.join(JOIN_SPLITS)}")
    if not others:
        raise ValueError("a join needs at least two datasets: FIRST and one OTHER")
    roots = [Path(first), *map(Path, others)]
    resolved = [r.resolve() for r in roots]
    doubled = sorted({str(r) for r in roots if resolved.count(r.resolve()) > 1})
    if doubled:
        raise ValueError(f"a dataset is named twice: {', '.join(doubled)}")
    manifests = [_read_source(root) for root in roots]
    sources = [_Source(roots[0], manifests[0], "", None)]
    sources += [_Source(root, m, f"{m['name']}_", None if into == "own" else into)
                for root, m in zip(roots[1:], manifests[1:])]
    head = sources[0]
    problems = [f"{s.root}: {s.manifest['views']} views per sample, {head.root} has {head.manifest['views']}"
                for s in sources[1:] if s.manifest["views"] != head.manifest["views"]]
    problems += [f"{s.root}: taxonomy {s.manifest['taxonomy_id']!r}, {head.root} has {head.manifest['taxonomy_id']!r}"
                 for s in sources[1:] if s.manifest["taxonomy_id"] != head.manifest["taxonomy_id"]]
    if problems:
        raise DatasetError("\n".join(problems))
    return sources


def _joined_trees(sources: list[_Source]) -> list[tuple[_Source, dict, str, str]]:
    """(source, tree record, new tree id, new split) of every tree; DatasetError when two new ids collide."""
    trees, owner = [], {}
    for source in sources:
        for tree in source.manifest["trees"]:
            new_id = source.prefix + tree["tree_id"]
            if new_id in owner:
                raise DatasetError(f"{source.root}: tree {tree['tree_id']} would be {new_id}, which {owner[new_id]} "
                                   f"already has (the prefix of a source's ids is its dataset name)")
            owner[new_id] = source.root
            trees.append((source, tree, new_id, source.new_split(tree)))
    return trees


def _source_record(source: _Source) -> dict:
    m = source.manifest
    counts = {s: sum(len(t["samples"]) for t in m["trees"] if t["split"] == s) for s in SPLITS}
    return {"path": str(source.root), "name": m["name"], "seed": m["seed"], "parameters": m["parameters"],
            "generator_version": m.get("generator_version"), "prefix": source.prefix,
            "into": source.into or "own", "trees": len(m["trees"]), "samples": counts}


def _plan(sources: list[_Source], trees: list, into: str) -> dict:
    split = {s: sorted(new_id for _, _, new_id, new_split in trees if new_split == s) for s in SPLITS}
    return {"views": sources[0].manifest["views"], "seed": None, "split": split,
            "parameters": {"join": {"into": into, "sources": [_source_record(s) for s in sources]}}}


def _renamed_csv(text: str, old_id: str, new_id: str) -> str:
    """A CSV with a tree_id column, its rows of ``old_id`` renamed to ``new_id``; other cells kept as written."""
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or "tree_id" not in rows[0]:
        return text
    column = rows[0].index("tree_id")
    for row in rows[1:]:
        if len(row) > column and row[column] == old_id:
            row[column] = new_id
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerows(rows)
    return out.getvalue()


def _join_tree_folder(source_folder: Path, target_folder: Path, old_id: str, new_id: str, copy: bool) -> None:
    """Every file of a tree folder but samples.json; a renamed tree's tree.json and CSVs say ``new_id``."""
    for path in sorted(source_folder.rglob("*")):
        if not path.is_file() or path.name == SAMPLES_RECORD:
            continue
        target = target_folder / path.relative_to(source_folder)
        names_the_tree = path.parent == source_folder and (path.name == TREE_RECORD or path.suffix == ".csv")
        if not names_the_tree or old_id == new_id:
            place_file(path, target, copy)
            continue
        if path.name == TREE_RECORD:
            record = json.loads(path.read_bytes())
            text = json.dumps({**record, "tree_id": new_id}, indent=1)  # headless.tree_job's formatting
        else:
            text = _renamed_csv(path.read_text(encoding="utf-8"), old_id, new_id)
        target.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(target, text.encode("utf-8"))


def _join_tree(source: _Source, tree: dict, new_id: str, new_split: str, out: DatasetLayout, copy: bool) -> None:
    """One tree's samples and folder into OUT; its samples.json last, which marks the tree done."""
    src, old_split = source.layout, tree["split"]
    samples = []
    for old_sid in tree["samples"]:
        sid = source.prefix + old_sid
        for path in sorted(src.partial_folder(old_split, old_sid).iterdir()):
            place_file(path, out.partial_folder(new_split, sid) / path.name, copy)
        place_file(src.complete_path(old_split, old_sid), out.complete_path(new_split, sid), copy)
        place_file(src.skeleton_path(old_split, old_sid), out.skeleton_path(new_split, sid), copy)
        samples.append(sid)
    _join_tree_folder(src.tree_folder(tree["tree_id"]), out.tree_folder(new_id), tree["tree_id"], new_id, copy)
    record = {k: v for k, v in tree.items() if k not in ("tree_id", "split", "samples")}
    write_samples_record(out, new_id, {"tree_id": new_id, "split": new_split, "samples": samples, **record})


def _start(out: DatasetLayout, plan: dict) -> None:
    """Write OUT's plan, or check that the plan already there is this join's (a resumed run)."""
    root = out.root
    if root.exists() and any(root.iterdir()):
        if not (root / PLAN_FILE).is_file():
            raise DatasetError(f"{root}: not empty and holds no {PLAN_FILE}; join into a new or empty folder")
        written = read_plan(root)
        fresh = {**written, **_plan_fields(out, plan)}
        if written != fresh:
            raise DatasetError(f"{root}/{PLAN_FILE} is another dataset's or another join's plan; join into a new "
                               f"folder, or delete {root} to start this join again")
        return
    write_plan(out, plan)


def _plan_fields(out: DatasetLayout, plan: dict) -> dict:
    """The fields of OUT's plan that a join decides, as :func:`real2sim.dataset.write_plan` writes them."""
    return {"name": out.name, "taxonomy_id": out.taxonomy_id, "taxonomy_name": out.taxonomy_name,
            "views": plan["views"], "seed": plan["seed"], "parameters": json.loads(json.dumps(plan["parameters"])),
            "split": plan["split"]}


def join_datasets(out, first, others, into: str = "train", name: str | None = None, copy: bool = False,
                  progress: bool = True) -> dict:
    """Join datasets ``first`` and ``others`` (folders) into the new folder ``out``; returns OUT's manifest.

    ``into``: the split of every other source's trees (train, val or test), or "own" to keep
    theirs. ``name``: OUT's dataset name (its PCN index <name>.json), by default OUT's folder name.
    """
    sources = _sources(Path(first), list(others), into)
    out = Path(out)
    head = sources[0].manifest
    layout = DatasetLayout(out, name or out.name, head["taxonomy_id"], head["taxonomy_name"])
    trees = _joined_trees(sources)
    _start(layout, _plan(sources, trees, into))
    bar = progress_bar(len(trees), f"join -> {out}", disable=not progress)
    try:
        for source, tree, new_id, new_split in trees:
            if not layout.samples_record_path(new_id).is_file():  # done by an earlier, stopped run
                _join_tree(source, tree, new_id, new_split, layout, copy)
            bar.update(1)
    finally:
        bar.close()
    manifest = merge(out)
    problems = check_dataset(out)
    if problems:
        raise DatasetError(f"{out}: the joined dataset fails its check:\n" + "\n".join(problems))
    return manifest
