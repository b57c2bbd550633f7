"""Beyond the paper's figures, from the same records: how sure, at what cost, where the return stops.

Plain functions of the tidy learning-curve table of :mod:`dimreturn.analysis.aggregate`, with
its conventions (families, normalization by the H = 0 baseline's best IQM, diverged seeds
scored 0, stratified bootstrap seeded by :func:`~dimreturn.analysis.aggregate.interval_estimate`).

- **Per-seed final score** (:func:`final_scores`): the paper's final performance takes, per env,
  the maximum over logged steps of the IQM over seeds; it has no per-seed score of its own, and
  a score read at the step where that IQM peaks would carry the same choice made on the data.
  The per-seed score here is each seed's end-of-training score
  (:func:`~dimreturn.analysis.aggregate.end_scores`: its mean normalized return over the last
  10 % of checkpoints), so the IQM over seeds of these scores is the ``score`` column of
  ``final_performance(..., per_env=True)``.
- **How sure** (Agarwal et al., 2021, rliable): :func:`improvement_table`, the probability of
  improvement ``P(X > Y)`` of each H over H = 0 and over the previous H of the grid, averaged
  over envs (the tasks), with a stratified-bootstrap CI that resamples the two runs' seeds
  independently within each env (``rliable.library.get_interval_estimates`` with a list of
  score arrays); :func:`performance_profiles`, the fraction of (seed, env) scores above a
  normalized score tau (``rliable.library.create_performance_profile``, score distributions).
  Both statistics are vectorized re-implementations of rliable's, equal to it on the same
  scores (the tests call rliable directly), because the bootstrap calls them ``reps`` times.
- **At what cost** (:func:`cost_table`): final performance per (method, H) against the
  measured run time per seed-transition, ``run_s / (seeds * total_steps)`` from each record's
  provenance (compile time apart: :func:`dimreturn.analysis.tidy.timing_records`), and, where
  the timing table has a ``flops_per_update`` column, against the FLOPs of one update counted on
  its jaxpr from the run's config (:mod:`dimreturn.campaign.flops`: XLA's own count takes each loop body
  once, so a rollout of H simulator steps would count as one).
- **Where it stops** (:func:`saturating_horizon`): per env and method, the smallest H that the
  best H does not beat (the 95 % interval of the difference of their end-of-training scores
  reaches 0), and what that says about the paper's claim (peak at most H = 5; actor expansion
  worse for long horizons; DQN no gain).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import pandas as pd

from dimreturn.analysis import aggregate as ag
from dimreturn.analysis import intervals as iv
from dimreturn.analysis.labels import FAILS, HOLDS, UNSETTLED, ci_cell, method_label
from dimreturn.config import parse_method

#: Comparisons of :func:`improvement_table`: against H = 0 and against the previous H of the grid.
COMPARISONS = ("over H=0", "over previous H")
#: ``env`` value of the rows aggregated over envs in :func:`saturating_horizon`.
ALL_ENVS = "all"
#: The paper's claim: every SAC variant peaks at most at this horizon (section 3.1).
PAPER_PEAK = 5


# ----- per-seed final scores ------------------------------------------------------------------
def final_scores(table: pd.DataFrame, methods: Sequence[str] | None = None, *, baseline: ag.Selector = None,
                 metric: str = "eval_return", diverged: str = "zero", envs: Sequence[str] | None = None,
                 horizons: Sequence[int] | None = None) -> pd.DataFrame:
    """Per env, method, H and seed: the seed's end-of-training score
    (:func:`~dimreturn.analysis.aggregate.end_scores`; see the module docstring), ``step`` the
    first step of the window it averages. Diverged seeds follow ``diverged``.

    Columns: env, method, horizon, key, step, seed, score."""
    ag.check_rule(diverged, ("zero", "last"))
    frames = []
    for rc in ag.run_curves(table, methods, metric=metric, normalized=True, baseline=baseline,
                            diverged=diverged, envs=envs, horizons=horizons):
        seeds = np.sort(table.loc[table["env"] == rc.env, "seed"].unique())
        frames.append(pd.DataFrame(dict(env=rc.env, method=rc.method, horizon=rc.horizon, key=rc.key,
                                        step=rc.steps[-ag.final_window(rc.steps.size)], seed=seeds,
                                        score=ag.end_scores(rc.values))))
    columns = ["env", "method", "horizon", "key", "step", "seed", "score"]
    return pd.concat(frames, ignore_index=True)[columns] if frames else pd.DataFrame(columns=columns)


def _matrix(scores: pd.DataFrame, method: str, horizon: int, envs: Sequence[str]) -> np.ndarray:
    """(seeds, envs) scores of one run of ``scores`` (:func:`final_scores`); all envs must have
    the same number of seeds (the stratified bootstrap resamples a rectangle)."""
    d = scores[(scores["method"] == method) & (scores["horizon"] == horizon)]
    cols = [d.loc[d["env"] == e, "score"].to_numpy(float) for e in envs]
    if len({c.size for c in cols}) > 1:
        raise ValueError(f"(method={method}, H={horizon}): the stratified bootstrap needs the same number of "
                         f"seeds in every env, got {dict(zip(envs, (c.size for c in cols)))}")
    return np.stack(cols, axis=1)


def _envs_of(scores: pd.DataFrame, method: str, horizon: int) -> list[str]:
    d = scores[(scores["method"] == method) & (scores["horizon"] == horizon)]
    return list(dict.fromkeys(d["env"]))


def _horizons_of(scores: pd.DataFrame, method: str) -> list[int]:
    return sorted(int(h) for h in scores.loc[scores["method"] == method, "horizon"].unique())


# ----- how sure: probability of improvement -----------------------------------------------------
def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """``P(X > Y)`` averaged over tasks, from (runs_x, tasks) and (runs_y, tasks) scores: per task,
    the fraction of pairs (x_i, y_j) with x_i > y_j, ties counting one half -- the Mann-Whitney
    U statistic over ``runs_x * runs_y``, as :func:`rliable.metrics.probability_of_improvement`
    (Agarwal et al., 2021) computes it, vectorized."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    a, b = x[:, None, :], y[None, :, :]
    return float(((a > b) + 0.5 * (a == b)).mean(axis=(0, 1)).mean())


def _references(grid: Sequence[int]) -> list[tuple[int, int, str]]:
    """(H, reference H, comparison) for each H > 0 of ``grid``: H = 0 and the previous H."""
    out = []
    for i, h in enumerate(grid):
        if h > 0 and 0 in grid:
            out.append((h, 0, COMPARISONS[0]))
        if h > 0 and i > 0:
            out.append((h, grid[i - 1], COMPARISONS[1]))
    return out


def improvement_table(table: pd.DataFrame, methods: Sequence[str] | None = None, *, reps: int = 2000,
                      seed: int = 0, confidence: float = 0.95, baseline: ag.Selector = None,
                      metric: str = "eval_return", diverged: str = "zero", envs: Sequence[str] | None = None,
                      formatted: bool = False) -> pd.DataFrame:
    """How sure is a gain: per method and H > 0, the probability of improvement (rliable,
    Agarwal et al. 2021; :func:`probability_of_improvement`) of H over H = 0 and of H over the
    previous H of the grid, on the per-seed final normalized scores (:func:`final_scores`),
    averaged over the envs both runs have, with a ``confidence`` stratified-bootstrap CI
    (the two runs' seeds resampled independently within each env, ``reps`` resamples, numpy's
    global RNG seeded with ``seed``). 0.5 means no difference; above 0.5, H tends to win.

    Columns: method, horizon, reference, comparison, estimate, lo, hi, n_envs, n_seeds. With
    ``formatted``: rows (method, comparison), columns H, 'estimate (lo–hi)' strings."""
    scores = final_scores(table, methods, baseline=baseline, metric=metric, diverged=diverged, envs=envs)
    rows, memo = [], {}
    for method in dict.fromkeys(scores["method"]):
        for h, ref, comparison in _references(_horizons_of(scores, method)):
            if (method, h, ref) not in memo:  # over H=0 and over the previous H coincide at the first H
                shared = [e for e in _envs_of(scores, method, h) if e in _envs_of(scores, method, ref)]
                if not shared:
                    continue
                x, y = _matrix(scores, method, h, shared), _matrix(scores, method, ref, shared)
                point, interval = ag.interval_estimate(
                    [x, y], lambda a, b: np.array([probability_of_improvement(a, b)]), reps=reps, seed=seed,
                    confidence=confidence)
                memo[(method, h, ref)] = dict(estimate=float(point[0]), lo=float(interval[0, 0]),
                                              hi=float(interval[1, 0]), n_envs=len(shared),
                                              n_seeds=min(x.shape[0], y.shape[0]))
            if (method, h, ref) in memo:
                rows.append(dict(method=method, horizon=h, reference=ref, comparison=comparison,
                                 **memo[(method, h, ref)]))
    out = pd.DataFrame(rows, columns=["method", "horizon", "reference", "comparison", "estimate", "lo", "hi",
                                      "n_envs", "n_seeds"])
    if not formatted:
        return out
    text = out.assign(method=out["method"].map(method_label),
                      value=[ci_cell(r.estimate, r.lo, r.hi) for r in out.itertuples()])
    wide = text.pivot_table(index=["method", "comparison"], columns="horizon", values="value", aggfunc="first",
                            sort=False)
    wide.columns.name = "H"
    return wide.fillna("–")


# ----- how sure: performance profiles -----------------------------------------------------------
def profile_taus(scores: pd.DataFrame, n: int = 101) -> np.ndarray:
    """Default thresholds of :func:`performance_profiles`: ``n`` values from 0 to 1.1 times the
    largest score (at least to 1.1, past the baseline's best IQM)."""
    finite = scores["score"].to_numpy(float)
    finite = finite[np.isfinite(finite)]
    top = max(1.0, float(finite.max()) if finite.size else 1.0)
    return np.linspace(0.0, 1.1 * top, n)


def score_distribution(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """Fraction of the (runs, tasks) ``scores`` above each tau, as
    :func:`rliable.library.score_distributions` (the default performance profile of
    :func:`rliable.library.create_performance_profile`), vectorized."""
    return (np.asarray(scores, float)[..., None] > np.asarray(taus, float)).mean(axis=(0, 1))


def performance_profiles(table: pd.DataFrame, methods: Sequence[str] | None = None, *,
                         taus: Sequence[float] | None = None, reps: int = 2000, seed: int = 0,
                         confidence: float = 0.95, baseline: ag.Selector = None, metric: str = "eval_return",
                         diverged: str = "zero", envs: Sequence[str] | None = None,
                         horizons: Sequence[int] | None = None) -> pd.DataFrame:
    """Performance profiles (rliable, Agarwal et al. 2021): per method and H, the fraction of
    (seed, env) per-seed final normalized scores (:func:`final_scores`) above each threshold tau
    (default :func:`profile_taus`, shared by all runs), with a ``confidence`` stratified
    bootstrap CI per tau (seeds resampled within each env), as
    ``rliable.library.create_performance_profile`` computes it.

    Columns: method, horizon, tau, fraction, lo, hi, n_envs, n_seeds."""
    scores = final_scores(table, methods, baseline=baseline, metric=metric, diverged=diverged, envs=envs,
                          horizons=horizons)
    columns = ["method", "horizon", "tau", "fraction", "lo", "hi", "n_envs", "n_seeds"]
    if scores.empty:
        return pd.DataFrame(columns=columns)
    taus = profile_taus(scores) if taus is None else np.asarray(taus, float)
    frames, memo = [], {}
    for (method, h), d in scores.groupby(["method", "horizon"], sort=False):
        run_envs = list(dict.fromkeys(d["env"]))
        ident = tuple(sorted(set(d["key"].astype(str) + d["env"])))
        if ident not in memo:  # the shared H = 0 baseline is bootstrapped once
            m = _matrix(scores, method, h, run_envs)
            memo[ident] = (*ag.interval_estimate(m, lambda s: score_distribution(s, taus), reps=reps, seed=seed,
                                                 confidence=confidence), m.shape[0])
        point, interval, n_seeds = memo[ident]
        frames.append(pd.DataFrame(dict(method=method, horizon=int(h), tau=taus, fraction=point, lo=interval[0],
                                        hi=interval[1], n_envs=len(run_envs), n_seeds=n_seeds)))
    return pd.concat(frames, ignore_index=True)[columns]


# ----- at what cost -----------------------------------------------------------------------------
#: Cost axes of :func:`cost_table`: column -> axis label.
COSTS = {"seconds_per_transition": "run time per seed-transition (s)",
         "flops_per_update": "FLOPs of one update"}


def seconds_per_transition(timing: pd.DataFrame) -> pd.Series:
    """Measured run time per seed and collected transition, ``run_s / (seeds * total_steps)``
    (compile time excluded), from :func:`dimreturn.analysis.tidy.timing_records` rows."""
    return timing["run_s"].astype(float) / (timing["seeds"].astype(float) * timing["total_steps"].astype(float))


def available_costs(timing: pd.DataFrame) -> list[str]:
    """The cost columns of :data:`COSTS` that ``timing`` can give: run time always, FLOPs only
    where a ``flops_per_update`` column has a finite value."""
    out = ["seconds_per_transition"]
    if "flops_per_update" in timing and np.isfinite(timing["flops_per_update"].to_numpy(float)).any():
        out.append("flops_per_update")
    return out


def cost_table(table: pd.DataFrame, timing: pd.DataFrame, methods: Sequence[str] | None = None, *,
               confidence: float = 0.95, baseline: ag.Selector = None,
               metric: str = "eval_return", diverged: str = "zero", across: str = "mean",
               envs: Sequence[str] | None = None) -> pd.DataFrame:
    """At what cost: per method and H, final performance (as
    :func:`~dimreturn.analysis.aggregate.final_performance`: the paper's statistic, and the
    end-of-training score with its interval) next to its cost, the
    mean over the same envs of :func:`seconds_per_transition` and, where ``timing`` has them, of
    ``flops_per_update`` and ``model_flops_per_update`` (the dynamics model's part of it:
    :func:`dimreturn.campaign.flops.with_flops`). Runs are matched to ``timing`` rows by record ``key``;
    an env whose run has no timing row is left out of the cost mean (``n_timed`` counts the
    others).

    Columns: method, horizon, estimate, score, score_lo, score_hi, n_envs, seconds_per_transition,
    flops_per_update, model_flops_per_update, n_timed, device (the machines that measured the
    times)."""
    if "key" not in timing or "key" not in table:
        raise ValueError("matching runs to their timings needs a 'key' column in both tables")
    perf = ag.final_performance(table, methods, confidence=confidence, baseline=baseline, metric=metric,
                                diverged=diverged, across=across, envs=envs)
    t = timing.assign(seconds_per_transition=seconds_per_transition(timing))
    for col in ("flops_per_update", "model_flops_per_update"):
        if col not in t:
            t = t.assign(**{col: np.nan})
    t = t.drop_duplicates("key").set_index("key")
    fam = ag.with_baseline(table, list(perf["method"].unique()), baseline)
    fam = fam if envs is None else fam[fam["env"].isin(envs)]
    keys = fam.groupby(["method", "horizon"])["key"].unique()
    rows = []
    for method, h in zip(perf["method"], perf["horizon"]):
        timed = [k for k in keys.get((method, h), []) if k in t.index]
        sub = t.loc[timed]
        rows.append(dict(seconds_per_transition=float(sub["seconds_per_transition"].mean()) if timed else np.nan,
                         flops_per_update=float(sub["flops_per_update"].mean()) if timed else np.nan,
                         model_flops_per_update=float(sub["model_flops_per_update"].mean()) if timed else np.nan,
                         n_timed=len(timed), device=", ".join(sorted(sub["device"].astype(str).unique()))
                         if timed and "device" in sub else ""))
    costs = pd.DataFrame(rows, index=perf.index,
                         columns=["seconds_per_transition", "flops_per_update", "model_flops_per_update",
                                  "n_timed", "device"])
    return pd.concat([perf.drop(columns=["n_seeds", "gain", "gain_lo", "gain_hi"]), costs], axis=1)


# ----- where it stops ---------------------------------------------------------------------------
def _paper_verdict(method: str, grid: Sequence[int], saturating: int, degrades: bool) -> tuple[str, str]:
    """(the paper's claim for ``method``, HOLDS | FAILS | UNSETTLED) -- see
    :func:`saturating_horizon`."""
    longest = max(grid)
    expansion = parse_method(method)[1]
    if ag.method_agent(method) == "dqn":
        return "no gain from longer horizons", (HOLDS if saturating == 0 else FAILS)
    if expansion == "actor":
        claim = "stops before H = 5, or gets worse for long horizons"
        if degrades or saturating < min(longest, PAPER_PEAK):
            return claim, HOLDS
        return claim, (UNSETTLED if saturating == longest and longest <= PAPER_PEAK else FAILS)
    claim = "stops by about H = 5"
    if saturating < longest:
        return claim, (HOLDS if saturating <= PAPER_PEAK else FAILS)
    return claim, (FAILS if longest > PAPER_PEAK else UNSETTLED)


def _difference(x: tuple[list[str], np.ndarray, bool], y: tuple[list[str], np.ndarray, bool],
                confidence: float) -> iv.Interval:
    """:func:`~dimreturn.analysis.intervals.difference` of two :func:`~dimreturn.analysis.aggregate.score_matrices`
    entries, ``y``'s envs put in ``x``'s order."""
    order = [y[0].index(e) for e in x[0]]
    return iv.difference(x[1], y[1][:, order], confidence)


def saturating_horizon(table: pd.DataFrame, methods: Sequence[str] | None = None, *, confidence: float = 0.95,
                       baseline: ag.Selector = None, metric: str = "eval_return", diverged: str = "zero",
                       across: str = "mean", envs: Sequence[str] | None = None) -> pd.DataFrame:
    """Where the return stops: per env and method (and, for a method run in more than one env,
    aggregated over its envs as ``env = 'all'``, at the horizons it ran in every one of them:
    ``complete`` cells), the smallest H of the grid that the best H does not beat. The best H
    has the highest end-of-training score (:func:`~dimreturn.analysis.aggregate.final_performance`'s
    ``score``: IQM over seeds, mean over envs); H does not lose to it when the ``confidence``
    interval of ``score(H) - score(best)`` (:func:`dimreturn.analysis.intervals.difference`)
    reaches 0. H = 0 counts: a saturating H of 0 means no horizon is told apart from the
    baseline. ``degrades``: the longest H loses to the best (that interval lies below 0). The
    paper's statistic (max over training of the IQM, ``across`` envs) is given beside each as a
    point estimate (``*_estimate``).

    ``claim`` and ``verdict`` compare with the paper (section 3): for critic expansion and
    Retrace "stops by about H = 5" (holds when the saturating H is at most 5 and below the
    grid's longest; not settled when it is the longest and that is at most 5); for actor
    expansion "stops before H = 5, or gets worse for long horizons" (holds when it degrades or
    saturates below min(5, longest)); for DQN "no gain from longer horizons" (holds when the
    saturating H is 0).

    Columns: env, method, horizons, best, best_estimate, best_score, best_lo, best_hi, saturating,
    saturating_estimate, saturating_score, baseline_estimate, longest, longest_estimate,
    longest_score, longest_lo, longest_hi (the interval of longest minus best), degrades, claim,
    verdict, n_seeds."""
    kw = dict(confidence=confidence, baseline=baseline, metric=metric, diverged=diverged)
    methods = list(methods) if methods is not None else ag.present_methods(table)
    present = ag.with_baseline(table, methods, baseline)
    env_list = list(dict.fromkeys(present["env"] if envs is None else [e for e in envs if e in set(present["env"])]))
    skw = dict(baseline=baseline, metric=metric, diverged=diverged)
    parts = [(e, ag.final_performance(table, methods, envs=[e], **kw), ag.score_matrices(table, methods, envs=[e], **skw))
             for e in env_list]
    if len(env_list) > 1:  # over the horizons each method ran in all of its envs, where it has several
        both = ag.final_performance(table, methods, envs=env_list, across=across, **kw)
        several = both.groupby("method")["n_envs"].transform("max") > 1
        parts.append((ALL_ENVS, both[both["complete"].astype(bool) & several],
                      ag.score_matrices(table, methods, envs=env_list, **skw)))
    rows = []
    for env, d, matrices in parts:
        for method, m in d.groupby("method", sort=False):
            m = m.sort_values("horizon").set_index("horizon")
            grid = [int(h) for h in m.index]
            if max(grid) == 0:  # no expansion run of this method here: nothing to compare
                continue
            best = int(m["score"].idxmax())
            b = m.loc[best]
            against = {h: _difference(matrices[(method, h)], matrices[(method, best)], confidence) for h in grid}
            saturating = min([h for h in grid if against[h].hi >= 0] + [best])
            longest = grid[-1]
            degrades = bool(against[longest].hi < 0)
            claim, verdict = _paper_verdict(method, grid, saturating, degrades)
            rows.append(dict(env=env, method=method, horizons=", ".join(map(str, grid)), best=best,
                             best_estimate=b["estimate"], best_score=b["score"], best_lo=b["score_lo"],
                             best_hi=b["score_hi"], saturating=saturating,
                             saturating_estimate=m.loc[saturating, "estimate"],
                             saturating_score=m.loc[saturating, "score"],
                             baseline_estimate=m.loc[0, "estimate"] if 0 in m.index else np.nan, longest=longest,
                             longest_estimate=m.loc[longest, "estimate"], longest_score=m.loc[longest, "score"],
                             longest_lo=against[longest].lo, longest_hi=against[longest].hi, degrades=degrades,
                             claim=claim, verdict=verdict, n_seeds=int(m["n_seeds"].min())))
    out = pd.DataFrame(rows, columns=["env", "method", "horizons", "best", "best_estimate", "best_score", "best_lo",
                                      "best_hi", "saturating", "saturating_estimate", "saturating_score",
                                      "baseline_estimate", "longest", "longest_estimate", "longest_score",
                                      "longest_lo", "longest_hi", "degrades", "claim", "verdict", "n_seeds"])
    out.attrs["confidence"] = confidence
    return out
