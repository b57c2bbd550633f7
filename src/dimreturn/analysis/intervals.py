"""Confidence intervals over seeds that cover at 3 seeds, differences that are tests, and the seeds
that would settle a comparison.

The unit of replication is the seed: one seed's score per env is one independent draw. The
aggregate of the book (Agarwal et al., 2021) is the IQM over seeds, :func:`~dimreturn.analysis.
aggregate.iqm` (25 % trimmed mean, ``int(0.25 n)`` cut from each end), and the mean of it over
envs. Its interval here is Yuen's trimmed-mean t-interval (Tukey & McLaughlin, 1963; Yuen, 1974):

- per env, the IQM of the n seeds, with squared standard error
  ``d = (n - 1) s_w^2 / (h (h - 1))`` where ``g = int(0.25 n)``, ``h = n - 2 g`` seeds are kept
  and ``s_w^2`` is the variance (ddof 1) of the seeds winsorized at the g-th value from each end;
  ``h - 1`` degrees of freedom. With 2 or 3 seeds nothing is trimmed and this is Student's t
  interval of the mean, exact for normal seeds at any n;
- across envs (and for the difference of two runs, each env's IQM of one run minus the other's),
  the weighted sum of independent parts: ``se^2 = sum w^2 d``, degrees of freedom by
  Welch-Satterthwaite, ``(sum w^2 d)^2 / sum (w^2 d)^2 / (h - 1)``.

A percentile bootstrap over 3 seeds draws from at most 10 distinct resamples and its nominal 95 %
interval covers the truth far less often (tests/test_intervals.py measures both); the t quantile
at 2 degrees of freedom, 4.30, is what makes 3 seeds honest, and their intervals are wide.

:func:`seeds_needed` turns a measured spread into the seeds per run at which the interval's
half-width would fall below the distance between the estimate and the margin it has to clear,
the spread and the estimate staying as measured, and the seeds spread normally (the IQM of many
seeds trims a quarter at each end, and the interval then uses the winsorized variance).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.stats

#: Fraction trimmed at each end by the IQM (as :data:`dimreturn.analysis.aggregate.IQM_TRIM`).
TRIM = 0.25
#: The most seeds per run :func:`seeds_needed` looks at.
MOST_SEEDS = 1000


@dataclass(frozen=True)
class Interval:
    """An estimate with its two-sided ``confidence`` interval; ``se`` and ``df`` are the
    t-interval's standard error and degrees of freedom. ``spread`` and ``components`` describe
    the between-seed spread for :func:`seeds_needed`: ``spread^2 = sum w^2 s^2`` over the parts
    (``s^2`` each part's plain variance over seeds), ``components = (sum w^2 s^2)^2 / sum (w^2
    s^2)^2`` (how many parts of equal weight it is worth)."""

    estimate: float
    lo: float
    hi: float
    se: float
    df: float
    spread: float
    components: float
    confidence: float = 0.95

    def covers(self, value: float) -> bool:
        return bool(self.lo <= value <= self.hi)

    def above(self, value: float) -> bool:
        """The whole interval lies above ``value``."""
        return bool(self.lo > value)

    def below(self, value: float) -> bool:
        """The whole interval lies below ``value``."""
        return bool(self.hi < value)

    def exp(self) -> "Interval":
        """The interval of exp(estimate): a ratio from a difference of logs."""
        return Interval(float(np.exp(self.estimate)), float(np.exp(self.lo)), float(np.exp(self.hi)), self.se,
                        self.df, self.spread, self.components, self.confidence)


def kept(n: int | np.ndarray) -> np.ndarray:
    """Seeds the IQM keeps out of ``n``: ``n - 2 int(0.25 n)``."""
    n = np.asarray(n)
    return n - 2 * (TRIM * n).astype(int)


def yuen(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per column of ``x`` (seeds first): the IQM, its squared standard error ``d`` (from the
    winsorized variance ``s_w^2``, module docstring), the plain between-seed variance ``s^2``
    (ddof 1) and the seeds kept ``h``. Returns arrays of ``x.shape[1:]``."""
    x = np.sort(np.asarray(x, dtype=float), axis=0)
    n = x.shape[0]
    g = int(TRIM * n)
    h = n - 2 * g
    centre = x[g:n - g].mean(axis=0)
    wins = np.clip(x, x[g], x[n - 1 - g])
    sw2 = wins.var(axis=0, ddof=1) if n > 1 else np.full(x.shape[1:], np.nan)
    d = (n - 1) * sw2 / (h * (h - 1)) if h > 1 else np.full(x.shape[1:], np.nan)
    s2 = x.var(axis=0, ddof=1) if n > 1 else np.full(x.shape[1:], np.nan)
    return centre, d, s2, np.full(x.shape[1:], h)


def _combine(parts: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]],
             confidence: float) -> Interval:
    """Interval of ``sum w * centre`` over independent parts ``(centre, d, s2, h, w)``."""
    est = sum(w * c for c, _, _, _, w in parts)
    var = np.array([w * w * d for _, d, _, _, w in parts], float)
    dof = np.array([h - 1 for _, _, _, h, _ in parts], float)
    sw = np.array([w * w * s for _, _, s, _, w in parts], float)
    se2 = var.sum()
    se = float(np.sqrt(se2))
    with np.errstate(invalid="ignore", divide="ignore"):
        df = float(se2 ** 2 / np.sum(var ** 2 / dof)) if se2 > 0 else np.inf
        components = float(sw.sum() ** 2 / np.sum(sw ** 2)) if sw.sum() > 0 else 1.0
    if not np.isfinite(se):
        return Interval(float(est), np.nan, np.nan, np.nan, np.nan, np.nan, np.nan, confidence)
    half = float(scipy.stats.t.ppf(0.5 + confidence / 2, df)) * se if se > 0 else 0.0
    return Interval(float(est), float(est - half), float(est + half), se, df, float(np.sqrt(sw.sum())), components,
                    confidence)


def iqm_interval(scores: np.ndarray, confidence: float = 0.95) -> Interval:
    """The mean over envs of the IQM over seeds of ``scores`` (seeds, envs), with its
    ``confidence`` interval (module docstring). A 1-D array is one env."""
    s = np.asarray(scores, float)
    s = s[:, None] if s.ndim == 1 else s
    w = 1.0 / s.shape[1]
    return _combine([(*yuen(s[:, j]), w) for j in range(s.shape[1])], confidence)


def difference(x: np.ndarray, y: np.ndarray, confidence: float = 0.95) -> Interval:
    """The mean over envs of ``IQM(x) - IQM(y)`` for two independent runs' (seeds, envs) scores
    (the same envs, in the same order), with its ``confidence`` interval: a test of ``x = y`` at
    level ``1 - confidence`` that rejects when the interval excludes 0, and of ``x - y`` against
    any margin the same way. With one env it is Yuen's two-sample trimmed t-interval
    (:func:`scipy.stats.ttest_ind` with ``trim=0.25, equal_var=False``)."""
    x, y = (np.asarray(a, float) for a in (x, y))
    x, y = (a[:, None] if a.ndim == 1 else a for a in (x, y))
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"x has {x.shape[1]} envs, y {y.shape[1]}: a difference needs the same envs")
    w = 1.0 / x.shape[1]
    parts = []
    for j in range(x.shape[1]):
        parts.append((*yuen(x[:, j]), w))
        parts.append((*yuen(y[:, j]), -w))
    return _combine(parts, confidence)


def log_ratio(x: np.ndarray, y: np.ndarray, confidence: float = 0.95) -> Interval:
    """``exp(IQM(log x) - IQM(log y))`` with its interval: the ratio of two runs' positive
    scores (with 2 or 3 seeds, the ratio of their geometric means), from :func:`difference` on
    the logs."""
    x, y = (np.asarray(a, float) for a in (x, y))
    if (x <= 0).any() or (y <= 0).any():
        raise ValueError("a ratio on the log scale needs positive values")
    return difference(np.log(x), np.log(y), confidence).exp()


def winsorized_fraction(n: int | np.ndarray) -> np.ndarray:
    """``s_w^2 / s^2`` of normal seeds at ``n`` per run, IQM-winsorized at ``g = int(0.25 n)``
    from each end, i.e. at the fraction ``a = g / n``: ``(1 - 2a) - 2 z phi(z) + 2 a z^2`` with
    ``z`` the normal's ``1 - a`` quantile (1 where nothing is cut; 0.2988 at a = 0.25)."""
    a = (TRIM * np.asarray(n)).astype(int) / np.asarray(n, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        z = scipy.stats.norm.ppf(1 - a)
        w = (1 - 2 * a) - 2 * z * scipy.stats.norm.pdf(z) + 2 * a * z ** 2
    return np.where(a > 0, w, 1.0)


def half_width(spread: float, components: float, n: int | np.ndarray, confidence: float = 0.95) -> np.ndarray:
    """Half-width of the interval at ``n`` seeds per run, the seeds normal with the measured
    ``spread`` (as :class:`Interval` has it): ``t(df) * spread * sqrt((n - 1) w / (h (h - 1)))``,
    ``df = (h - 1) * components``, ``h`` the seeds the IQM keeps of ``n`` and ``w`` their
    :func:`winsorized_fraction` (Yuen's standard error with the winsorized variance expected of
    normal seeds)."""
    n = np.asarray(n)
    h = kept(n).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        se = spread * np.sqrt((n - 1) * winsorized_fraction(n) / (h * (h - 1)))
        return np.where(h > 1, scipy.stats.t.ppf(0.5 + confidence / 2, (h - 1) * components) * se, np.inf)


def seeds_needed(spread: float, components: float, distance: float, confidence: float = 0.95,
                 most: int = MOST_SEEDS) -> int | None:
    """The fewest seeds per run (at most ``most``; None beyond) at which the interval's
    half-width (:func:`half_width`) is below ``distance``, the gap between the estimate and the
    bound it has to clear. None for a non-positive distance or an unknown spread (the estimate
    sits on the bound: no number of seeds settles it while it stays there)."""
    if not (np.isfinite(spread) and np.isfinite(distance)) or distance <= 0:
        return None
    n = np.arange(2, most + 1)
    ok = np.flatnonzero(half_width(spread, components, n, confidence) < distance)
    return int(n[ok[0]]) if ok.size else None


def distance_to(interval: Interval, bounds: Sequence[float]) -> float:
    """How far the estimate lies from the nearest of ``bounds`` (the margins a verdict is decided
    against): the half-width below which the interval would clear every one of them."""
    return float(min(abs(interval.estimate - b) for b in bounds))
