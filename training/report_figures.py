"""The Sim2Real report's figures (matplotlib, headless): trait scatter, error histograms, pruning map.

Each function takes the report's measurements and writes one PNG, returning its path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

# The paper's Figure 5 colours: branches to cut red, to shorten orange, to keep green.
DECISION_COLOURS = {"cut": "#d62728", "shorten": "#ff9f1c", "keep": "#2ca02c"}


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise ImportError("the report's figures need matplotlib: pip install 'real2sim-branches[report]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(".tmp.png")
    figure.savefig(partial, dpi=110, bbox_inches="tight")
    partial.replace(path)
    return path


def _pairs(measurements, trait: str) -> tuple[np.ndarray, np.ndarray]:
    pairs = [(getattr(m.branch.truth, trait), getattr(m.traits, trait)) for m in measurements]
    pairs = [(t, p) for t, p in pairs if t is not None and p is not None]
    return (np.array(pairs, dtype=float).reshape(-1, 2).T if pairs else (np.zeros(0), np.zeros(0)))


def trait_scatter(measurements: dict, trait: str, label: str, folder: Path) -> Path:
    """Predicted against true trait values, one panel per row; writes folder/<trait>_scatter.png."""
    plt = _pyplot()
    rows = list(measurements)
    columns = 3
    panel_rows = int(np.ceil(len(rows) / columns))
    figure, axes = plt.subplots(panel_rows, columns, figsize=(12, 0.5 + 3.5 * panel_rows), squeeze=False)
    every = np.concatenate([np.concatenate(_pairs(m, trait)) for m in measurements.values()] + [np.zeros(0)])
    low, high = (float(every.min()), float(every.max())) if len(every) else (0.0, 1.0)
    for ax, row in zip(axes.flat, rows):
        truth, measured = _pairs(measurements[row], trait)
        ax.plot([low, high], [low, high], color="0.6", lw=1)
        ax.scatter(truth, measured, s=10, alpha=0.7)
        mae = np.mean(np.abs(measured - truth)) if len(truth) else float("nan")
        ax.set_title(f"{row}\nMAE {mae:.2f}, {len(truth)}/{len(measurements[row])} measured", fontsize=9)
        ax.set_xlim(low, high)
        ax.set_ylim(low, high)
        ax.set_xlabel(f"true {label}", fontsize=8)
        ax.set_ylabel(f"measured {label}", fontsize=8)
    for ax in list(axes.flat)[len(rows):]:
        ax.axis("off")
    figure.tight_layout()
    path = _save(figure, folder / f"{trait}_scatter.png")
    plt.close(figure)
    return path


def error_histograms(measurements: dict, trait: str, label: str, folder: Path) -> Path:
    """Histograms of measured minus true trait, one outline per row; writes folder/<trait>_errors.png."""
    plt = _pyplot()
    errors = {row: np.subtract(*_pairs(m, trait)[::-1]) for row, m in measurements.items()}
    every = np.concatenate(list(errors.values()) + [np.zeros(1)])
    limit = max(float(np.percentile(np.abs(every), 98)), 1e-6)
    bins = np.linspace(-limit, limit, 41)
    figure, ax = plt.subplots(figsize=(8, 4.5))
    for row, error in errors.items():
        ax.hist(np.clip(error, -limit, limit), bins=bins, histtype="step", lw=1.5, label=f"{row} ({len(error)})")
    ax.axvline(0.0, color="0.5", lw=1)
    ax.set_xlabel(f"{label}, measured - true (clipped at the 98th percentile)")
    ax.set_ylabel("branch views")
    ax.legend(fontsize=8)
    figure.tight_layout()
    path = _save(figure, folder / f"{trait}_errors.png")
    plt.close(figure)
    return path


def draw_pruning_map(ax, trunk_centres_m: np.ndarray, trunk_radii_m: np.ndarray, branch_clouds_m: list[np.ndarray],
                     decisions: list, title: str) -> None:
    """One side view (x, z) of a tree: trunk, branch clouds coloured by decision, cut points as black crosses (metres)."""
    ax.fill_betweenx(trunk_centres_m[:, 2], trunk_centres_m[:, 0] - trunk_radii_m, trunk_centres_m[:, 0] + trunk_radii_m,
                     color="0.55", zorder=1)
    for cloud, decision in zip(branch_clouds_m, decisions):
        ax.scatter(cloud[:, 0], cloud[:, 2], s=0.3, color=DECISION_COLOURS[decision.action], zorder=2, rasterized=True)
    cuts = [d.cut_point_m for d in decisions if d.cut_point_m is not None]
    if cuts:
        cuts = np.array(cuts)
        ax.scatter(cuts[:, 0], cuts[:, 2], marker="x", s=40, color="black", lw=1.5, zorder=3)
    counts = {a: sum(d.action == a for d in decisions) for a in DECISION_COLOURS}
    ax.set_title(f"{title}\n" + ", ".join(f"{n} {a}" for a, n in counts.items()), fontsize=9)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)", fontsize=8)
    ax.set_ylabel("z (m)", fontsize=8)


def pruning_map(branches: list, measurements: dict, decisions: dict, truth: dict, folder: Path,
                rows: tuple[str, ...] = ("Baseline (raw partial)", "Joint-GSV-FB")) -> Path:
    """The paper's Figure 5 for the first test tree, view 0: truth, then each named row; writes pruning_map.png."""
    plt = _pyplot()
    tree_id = branches[0].tree_id
    tree = [b for b in branches if b.tree_id == tree_id]
    origin = {b.branch_id: b.origin_m for b in tree}
    trunk = tree[0].trunk_centres_m + tree[0].origin_m
    radii = tree[0].trunk_radii_m
    panels = [("ground truth (complete clouds, true traits)", "Ground truth (complete)", truth)]
    panels += [(f"{row} (view 0)", row, decisions[row][0]) for row in rows if row in measurements]
    figure, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 6.5), squeeze=False)
    for ax, (title, cloud_row, tree_decisions) in zip(axes.flat, panels):
        chosen = [m for m in measurements[cloud_row] if m.branch.tree_id == tree_id and m.view == 0]
        clouds = [m.cloud_m + origin[m.branch.branch_id] for m in chosen]
        picked = [tree_decisions[tree_id][m.branch.branch_id] for m in chosen]
        shifted = [_shifted(d, origin[d.branch_id]) for d in picked]
        draw_pruning_map(ax, trunk, radii, clouds, shifted, title)
    figure.suptitle(f"Pruning map, tree {tree_id}: red cut, orange shorten, green keep; x = cut point", fontsize=10)
    figure.tight_layout()
    path = _save(figure, folder / "pruning_map.png")
    plt.close(figure)
    return path


def _shifted(decision, origin_m: np.ndarray):
    from dataclasses import replace

    return decision if decision.cut_point_m is None else replace(decision, cut_point_m=decision.cut_point_m + origin_m)
