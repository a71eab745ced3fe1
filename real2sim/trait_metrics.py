"""Scores of measured branch traits and pruning decisions against the truth (numpy in, numbers out)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ErrorSummary:
    """Errors of one trait over the cases where it was measured; ``measured`` of ``cases`` had a value."""

    cases: int
    measured: int
    mae: float
    mape_percent: float
    rmse: float
    bias: float

    @property
    def measured_fraction(self) -> float:
        return self.measured / self.cases if self.cases else 0.0


def error_summary(measured: list, truth: list) -> ErrorSummary:
    """MAE, MAPE (%), RMSE and mean signed error of measured vs true values (None = not measured), same units."""
    if len(measured) != len(truth):
        raise ValueError(f"{len(measured)} measurements for {len(truth)} true values")
    pairs = [(float(m), float(t)) for m, t in zip(measured, truth) if m is not None and t is not None]
    if not pairs:
        return ErrorSummary(len(truth), 0, float("nan"), float("nan"), float("nan"), float("nan"))
    m, t = np.array(pairs).T
    error = m - t
    nonzero = t != 0
    mape = float(100.0 * np.mean(np.abs(error[nonzero] / t[nonzero]))) if nonzero.any() else float("nan")
    return ErrorSummary(len(truth), len(pairs), float(np.mean(np.abs(error))), mape,
                        float(np.sqrt(np.mean(error ** 2))), float(np.mean(error)))


@dataclass(frozen=True)
class Agreement:
    """How a reading follows the truth: measured ~ intercept + slope x true by least squares, and Pearson's r.

    A slope under 1 is proportional bias: a reading with slope 0.5 gains only half a millimetre per
    millimetre of true diameter, which no mean error shows (it reads thin branches thick and thick ones thin).
    All nan where fewer than two cases were measured or the true values do not vary; r nan where the
    measured values do not vary.
    """

    cases: int
    slope: float
    intercept: float
    r: float


def agreement(measured: np.ndarray, truth: np.ndarray) -> Agreement:
    """Least-squares slope and intercept of measured (k,) on truth (k,), same units, and their correlation."""
    m, t = np.asarray(measured, dtype=np.float64), np.asarray(truth, dtype=np.float64)
    if m.shape != t.shape or m.ndim != 1:
        raise ValueError(f"measured and truth must be (k,) alike, got {m.shape} and {t.shape}")
    if len(m) < 2 or np.ptp(t) == 0:
        return Agreement(len(m), float("nan"), float("nan"), float("nan"))
    dt, dm = t - t.mean(), m - m.mean()
    slope = float(dt @ dm / (dt @ dt))
    r = float(dt @ dm / np.sqrt((dt @ dt) * (dm @ dm))) if dm.any() else float("nan")
    return Agreement(len(m), slope, float(m.mean() - slope * t.mean()), r)


@dataclass(frozen=True)
class CutScore:
    """Cut decisions against the true ones: counts and precision / recall (0 when their denominator is 0)."""

    true_positive: int
    predicted: int
    actual: int

    @property
    def precision(self) -> float:
        return self.true_positive / self.predicted if self.predicted else 0.0

    @property
    def recall(self) -> float:
        return self.true_positive / self.actual if self.actual else 0.0


def cut_score(predicted_cuts: list[set], true_cuts: list[set]) -> CutScore:
    """Pool, over trees, the branch ids predicted cut against those truly cut (one set per tree each)."""
    if len(predicted_cuts) != len(true_cuts):
        raise ValueError(f"{len(predicted_cuts)} predicted trees for {len(true_cuts)} true ones")
    hits = sum(len(p & t) for p, t in zip(predicted_cuts, true_cuts))
    return CutScore(hits, sum(map(len, predicted_cuts)), sum(map(len, true_cuts)))


@dataclass(frozen=True)
class PairedDifference:
    """Mean of a paired difference (a - b) over cases, and its 95 % interval from resampling whole trees."""

    mean: float
    low: float
    high: float
    cases: int
    trees: int


def tree_bootstrap_difference(a: np.ndarray, b: np.ndarray, trees: np.ndarray, resamples: int = 2000,
                              seed: int = 0, level: float = 0.95) -> PairedDifference:
    """Mean of a - b over cases (k,) with the percentile interval of ``level`` from tree-clustered bootstrap resamples.

    Cases of one tree are not independent (its branches share a scan and a grower's habit), so each resample
    draws whole trees (trees (k,), any labels) with replacement and weights every case of a drawn tree once per draw.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    trees = np.asarray(trees)
    if not a.shape == b.shape == trees.shape or a.ndim != 1:
        raise ValueError(f"a, b and trees must be (k,) alike, got {a.shape}, {b.shape}, {trees.shape}")
    if len(a) == 0:
        raise ValueError("no cases to compare")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    labels, tree_of_case = np.unique(trees, return_inverse=True)
    difference_sum = np.bincount(tree_of_case, weights=a - b, minlength=len(labels))
    case_count = np.bincount(tree_of_case, minlength=len(labels)).astype(np.float64)
    draws = np.random.default_rng(seed).integers(0, len(labels), size=(resamples, len(labels)))
    times_drawn = np.zeros((resamples, len(labels)))
    np.add.at(times_drawn, (np.arange(resamples)[:, None], draws), 1.0)
    means = (times_drawn @ difference_sum) / (times_drawn @ case_count)
    low, high = np.percentile(means, [50 * (1 - level), 50 * (1 + level)])
    return PairedDifference(float(np.mean(a - b)), float(low), float(high), len(a), len(labels))
