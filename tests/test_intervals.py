"""Intervals that cover: simulated experiments with a known truth, and hand-computed cases.

Each simulated experiment draws the seeds of a run as i.i.d. noisy learning curves (50
checkpoints: a shared mean curve, a per-seed level and per-checkpoint evaluation noise), computes
the book's statistic and its nominal 95 % interval, and counts how often the interval holds the
true value; the book's intervals must do so in 90 to 99 % of 1000 experiments, at 3 and at 9
seeds. The construction the book used before -- a percentile bootstrap of the maximum over
checkpoints of the IQM curve, resampling whole seed curves -- is measured the same way and fails.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from dimreturn.analysis import aggregate as ag
from dimreturn.analysis import intervals as iv

T = 50
STEPS = np.arange(1, T + 1) * 1000.0
BUDGET = STEPS[-1]
EXPERIMENTS = 1000
COVERAGE = (0.90, 0.99)


def mean_curve(scale: float = 1.0) -> np.ndarray:
    """The true (population) curve: rises to ``scale`` and saturates."""
    return scale * (1.0 - np.exp(-np.arange(1, T + 1) / 8.0))


def draw(rng, experiments: int, seeds: int, curve: np.ndarray, level: float = 0.08, noise: float = 0.05,
         df: float | None = None) -> np.ndarray:
    """(experiments, seeds, T) learning curves: ``curve`` + a per-seed level + per-checkpoint noise,
    both symmetric around 0 (normal, or Student's t with ``df``), so the population IQM at each
    checkpoint is ``curve`` itself."""
    shape = (experiments, seeds)
    z = rng.standard_normal(shape) if df is None else rng.standard_t(df, shape)
    return curve + level * z[..., None] + noise * rng.standard_normal((*shape, T))


def coverage(intervals, truth) -> float:
    return float(np.mean([i.lo <= t <= i.hi for i, t in zip(intervals, np.broadcast_to(truth, len(intervals)))]))


def bootstrap_max_interval(curves: np.ndarray, rng, reps: int = 400) -> tuple[float, float]:
    """The construction the book replaced: percentile bootstrap CI of max_t IQM_seeds, whole seed
    curves resampled with replacement (rliable's StratifiedBootstrap with one task)."""
    n = curves.shape[0]
    idx = rng.integers(0, n, (reps, n))
    maxima = ag.iqm(curves[idx], axis=1).max(axis=-1)
    lo, hi = np.percentile(maxima, [2.5, 97.5])
    return float(lo), float(hi)


@pytest.mark.parametrize("seeds", [3, 9])
def test_the_bootstrap_of_the_maximum_does_not_cover_the_true_maximum(seeds):
    rng = np.random.default_rng(seeds)
    curve = mean_curve()
    truth = curve.max()  # the maximum over checkpoints of the population IQM curve
    runs = draw(rng, 500, seeds, curve)
    cis = [bootstrap_max_interval(r, rng) for r in runs]
    point = np.array([ag.iqm(r, axis=0).max() for r in runs])
    covered = np.mean([lo <= truth <= hi for lo, hi in cis])
    assert covered < COVERAGE[0]
    assert np.mean(point > truth) > 0.75  # the maximum of noisy checkpoints overshoots
    assert np.mean([lo > truth for lo, _ in cis]) > 1 - COVERAGE[0]  # and the interval sits above the truth


@pytest.mark.parametrize("seeds", [3, 9])
@pytest.mark.parametrize("df", [None, 5.0])
def test_the_end_of_training_score_interval_covers(seeds, df):
    rng = np.random.default_rng(10 * seeds + int(df or 0))
    curve = mean_curve()
    truth = curve[-ag.final_window(T):].mean()
    runs = draw(rng, EXPERIMENTS, seeds, curve, df=df)
    cis = [iv.iqm_interval(ag.end_scores(r)) for r in runs]
    assert COVERAGE[0] <= coverage(cis, truth) <= COVERAGE[1]


@pytest.mark.parametrize("seeds", [3, 9])
def test_the_score_interval_over_two_envs_covers(seeds):
    rng = np.random.default_rng(seeds + 100)
    curves = [mean_curve(1.0), mean_curve(0.6)]
    truth = np.mean([c[-ag.final_window(T):].mean() for c in curves])
    a = draw(rng, EXPERIMENTS, seeds, curves[0], level=0.05)
    b = draw(rng, EXPERIMENTS, seeds, curves[1], level=0.15)
    cis = [iv.iqm_interval(np.stack([ag.end_scores(x), ag.end_scores(y)], axis=1)) for x, y in zip(a, b)]
    assert COVERAGE[0] <= coverage(cis, truth) <= COVERAGE[1]


@pytest.mark.parametrize("seeds", [3, 9])
def test_the_difference_interval_covers_the_true_gain(seeds):
    rng = np.random.default_rng(seeds + 200)
    long, short = mean_curve(1.1), mean_curve(1.0)  # H = 5 against H = 0: a true gain of 0.1 at the end
    w = ag.final_window(T)
    truth = long[-w:].mean() - short[-w:].mean()
    x = draw(rng, EXPERIMENTS, seeds, long, level=0.1)
    y = draw(rng, EXPERIMENTS, seeds, short, level=0.05)
    cis = [iv.difference(ag.end_scores(a), ag.end_scores(b)) for a, b in zip(x, y)]
    assert COVERAGE[0] <= coverage(cis, truth) <= COVERAGE[1]


@pytest.mark.parametrize("seeds", [3, 9])
def test_the_learning_speed_interval_covers(seeds):
    # each seed learns at its own pace (a symmetric spread of time constants); the truth, the
    # population IQM of the per-seed first crossing, from 200 000 seeds
    rng = np.random.default_rng(seeds + 300)
    t = np.arange(1, T + 1)

    def curves(shape):
        tau = 8.0 + 1.5 * rng.standard_normal(shape)
        return 1.15 * (1 - np.exp(-t / tau[..., None])) + 0.03 * rng.standard_normal((*shape, T))
    population = ag.reach_percent(curves((200_000,)), STEPS, BUDGET)
    truth = scipy.stats.trim_mean(population, 0.25) if seeds > 3 else population.mean()
    runs = curves((EXPERIMENTS, seeds))
    cis = [iv.iqm_interval(ag.reach_percent(r, STEPS, BUDGET)) for r in runs]
    assert COVERAGE[0] <= coverage(cis, truth) <= COVERAGE[1]


@pytest.mark.parametrize("seeds", [3, 9])
def test_the_ratio_interval_covers(seeds):
    # gradient statistics: each seed's peak std, log-normal; H = 10 has 3 times the median of H = 0
    rng = np.random.default_rng(seeds + 400)
    x = 3.0 * np.exp(0.5 * rng.standard_normal((EXPERIMENTS, seeds)))
    y = np.exp(0.3 * rng.standard_normal((EXPERIMENTS, seeds)))
    cis = [iv.log_ratio(a, b) for a, b in zip(x, y)]
    assert COVERAGE[0] <= coverage(cis, 3.0) <= COVERAGE[1]


def test_the_paired_checkpoint_ratio_interval_covers():
    # target variance at the longest over the shortest H, per checkpoint of one run: 50 log-normal
    # ratios around 100
    rng = np.random.default_rng(500)
    ratios = 100.0 * np.exp(0.4 * rng.standard_normal((EXPERIMENTS, T)))
    cis = [iv.iqm_interval(np.log(r)).exp() for r in ratios]
    assert COVERAGE[0] <= coverage(cis, 100.0) <= COVERAGE[1]


def test_the_percentile_bootstrap_of_three_seeds_undercovers():
    # why the book's intervals over seeds are t-intervals: the same end-of-training scores, the
    # percentile bootstrap of their IQM (rliable's default) at 3 seeds
    rng = np.random.default_rng(600)
    curve = mean_curve()
    truth = curve[-ag.final_window(T):].mean()
    scores = np.array([ag.end_scores(r) for r in draw(rng, EXPERIMENTS, 3, curve)])
    idx = rng.integers(0, 3, (400, 3))
    boot = scores[:, idx].mean(axis=-1)
    lo, hi = np.percentile(boot, [2.5, 97.5], axis=1)
    assert np.mean((lo <= truth) & (truth <= hi)) < COVERAGE[0]


# ----- hand-computed cases ---------------------------------------------------------------------
def test_three_seeds_give_students_t_interval():
    i = iv.iqm_interval(np.array([1.0, 2.0, 3.0]))
    # mean 2, sd 1, se 1 / sqrt(3), t(0.975, 2) = 4.3027
    assert (i.estimate, i.df) == (2.0, 2.0)
    assert [i.lo, i.hi] == pytest.approx([2 - 4.302653 / np.sqrt(3), 2 + 4.302653 / np.sqrt(3)], rel=1e-6)


def test_nine_seeds_give_yuens_trimmed_interval():
    x = np.array([0.0, 1, 2, 3, 4, 5, 6, 7, 100])
    i = iv.iqm_interval(x)
    # IQM: cut 2 each end -> mean(2..6) = 4; winsorized [2,2,2,3,4,5,6,6,6], var 3.25;
    # d = 8 * 3.25 / (5 * 4) = 1.3; df = 4, t(0.975, 4) = 2.776445
    assert i.estimate == pytest.approx(4.0) and i.df == pytest.approx(4.0)
    assert i.se == pytest.approx(np.sqrt(1.3))
    assert i.hi - i.estimate == pytest.approx(2.776445 * np.sqrt(1.3), rel=1e-6)


@pytest.mark.parametrize("n, m", [(3, 3), (9, 9), (9, 5), (4, 6)])
def test_difference_is_yuens_two_sample_test(n, m):
    rng = np.random.default_rng(n * m)
    x, y = rng.normal(1.0, 0.3, n), rng.normal(0.8, 0.2, m)
    mine = iv.difference(x, y)
    ref = scipy.stats.ttest_ind(x, y, trim=0.25, equal_var=False)
    ci = ref.confidence_interval(0.95)
    assert [mine.lo, mine.hi] == pytest.approx([ci.low, ci.high], rel=1e-10)
    assert mine.df == pytest.approx(ref.df, rel=1e-10)


def test_difference_over_envs_averages_the_per_env_differences():
    x = np.array([[1.0, 5.0], [2.0, 6.0], [3.0, 7.0]])
    y = np.array([[0.0, 5.0], [1.0, 5.0], [2.0, 5.0]])
    d = iv.difference(x, y)
    # env 1: 2 - 1 = 1, se^2 = 1/3 + 1/3; env 2: 6 - 5 = 1, se^2 = 1/3 + 0; weights 1/2
    assert d.estimate == pytest.approx(1.0)
    assert d.se == pytest.approx(np.sqrt((2 / 3 + 1 / 3) / 4))
    # Welch-Satterthwaite: (sum a)^2 / sum a^2 / 2 with a = (1/12, 1/12, 1/12, 0)
    assert d.df == pytest.approx((3 / 12) ** 2 / (3 * (1 / 12) ** 2 / 2))
    with pytest.raises(ValueError, match="same envs"):
        iv.difference(x, y[:, :1])


def test_seeds_needed_by_hand():
    # one part, spread 0.2, distance 0.1. At 22 seeds the IQM cuts 5 from each end (a = 5/22,
    # z = 0.7479, phi(z) = 0.3014): w = 0.5455 - 0.4508 + 0.2543 = 0.3490, keeps 12, half-width
    # t(0.975, 11) * 0.2 * sqrt(21 * 0.3490 / (12 * 11)) = 2.201 * 0.04713 = 0.1037; at 23 (a = 5/23,
    # z = 0.7806, phi(z) = 0.2942): w = 0.3708, keeps 13, 2.179 * 0.2 * sqrt(22 * 0.3708 / 156) = 0.0997
    assert iv.winsorized_fraction(22) == pytest.approx(0.3490, abs=1e-3)
    assert iv.half_width(0.2, 1.0, 22) == pytest.approx(0.1037, abs=2e-4)
    assert iv.half_width(0.2, 1.0, 23) == pytest.approx(0.0997, abs=2e-4)
    assert iv.seeds_needed(0.2, 1.0, 0.1) == 23
    # spread 0.05, distance 0.1: 3 seeds give 4.303 * 0.05 / sqrt(3) = 0.124; 4 seeds keep 2 (df 1:
    # 0.43), 5 keep 3 (0.113), 6 keep 4: 3.182 * 0.05 * sqrt(5 * 0.3161 / 12) = 0.0577
    assert iv.half_width(0.05, 1.0, 3) == pytest.approx(4.302653 * 0.05 / np.sqrt(3))
    assert iv.seeds_needed(0.05, 1.0, 0.1) == 6
    # an estimate on the margin is settled by no number of seeds
    assert iv.seeds_needed(0.05, 1.0, 0.0) is None
    assert iv.seeds_needed(1.0, 1.0, 1e-3) is None  # beyond MOST_SEEDS
    assert iv.winsorized_fraction(3) == 1.0 and iv.winsorized_fraction(1000) == pytest.approx(0.2988, abs=1e-4)


def test_seeds_needed_clears_the_margin_in_simulation():
    # a true gap of 0.2 against a margin of 0.1, seed spread 0.1 per run: at the seeds the power
    # calculation asks for, the interval clears the margin in about half the experiments (the
    # estimate itself varies), and far more often than at 3 seeds
    rng = np.random.default_rng(700)
    spread = np.sqrt(2) * 0.1  # two runs, each 0.1
    n = iv.seeds_needed(spread, 2.0, 0.1)
    cleared = {k: np.mean([iv.difference(0.2 + 0.1 * rng.standard_normal(k), 0.1 * rng.standard_normal(k)).lo > 0.1
                           for _ in range(400)]) for k in (3, n)}
    assert 0.35 <= cleared[n] <= 0.75 and cleared[3] < 0.15


def test_distance_to_the_nearest_bound():
    i = iv.Interval(0.25, 0.0, 0.5, 0.1, 2.0, 0.1, 1.0)
    assert iv.distance_to(i, [0.1]) == pytest.approx(0.15)
    assert iv.distance_to(i, [-0.1, 0.1]) == pytest.approx(0.15)
    assert iv.distance_to(i, [0.2, 0.3]) == pytest.approx(0.05)
    assert i.exp().estimate == pytest.approx(np.exp(0.25)) and i.covers(0.3) and not i.above(0.1)
