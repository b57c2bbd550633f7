"""Learning curves to the paper's statistics: the rliable protocol (Agarwal et al., 2021).

Plain functions of a tidy table, one row per (run, seed, step) with columns ``env, agent,
expansion, model, horizon, particles, gamma, budget, method, key, seed, step`` and metric
columns (``eval_return``, ...). A *run* is one config (one ``key``); its seeds share logging
steps. Every function says which axis it reduces over.

Conventions (the paper leaves them open; these are ours, stated once here):

- **Families.** H = 0 runs are stored once per agent (``method='sac'``, ``expansion='none'``);
  they are the baseline *and* the H = 0 member of every method's family ('sac-ce-oracle',
  'sac-retrace', ...). :func:`with_baseline` makes that explicit by copying the baseline rows
  under each method's label.
- **IQM** is the 25 % trimmed mean (:func:`scipy.stats.trim_mean`, as
  :func:`rliable.metrics.aggregate_iqm`); with 4 seeds it is the mean of the middle two, with 2
  or 3 seeds it is the plain mean.
- **Normalization** (arXiv 2412.20537, Sec. 3, "Diminishing Returns on Continuous Control Tasks"): per env, every seed's return is divided by
  ``C_env = max_t IQM_seeds(R_baseline[seed, t])``, the largest IQM across seeds, over the logged
  steps, of the baseline run (default: the same agent at H = 0). So the baseline's best IQM is
  exactly 1 in every env. A non-positive ``C_env`` raises: dividing by it would flip the order
  of scores or blow them up.
- **Diverged seeds** (a seed with no rows past its termination step, i.e. whose last row is
  before the env's last logged step; a seed id present elsewhere in the env but with no rows at
  all in a run counts as diverged at step 0). A diverged agent has NaN parameters and no working
  policy, so by default (``diverged='zero'``) it scores **return 0** at every step after its
  termination: the seed stays in the sample (no survivor bias) and counts as a failure. IQM
  trims the lowest quarter, so this moves an aggregate only when more than a quarter of the
  seeds have died. ``diverged='last'`` carries its last logged value forward instead (an
  optimistic bound). Curves are *drawn* only while at least ``min_alive`` (default half) of the
  seeds are alive, so, as in the paper's figure, a run whose seeds mostly terminate shows a
  curve that ends. ``diverged='drop'`` (display only: :func:`env_curves`) takes IQM and
  percentiles over the surviving seeds; gradient statistics use it, since a dead seed has no
  gradient.
- **Aggregated curves** put envs with different budgets on one axis: training progress in %
  of each env's budget (``step / budget_steps[env]``). Each seed's curve is linearly
  interpolated onto a common grid of ``n_points`` progress values (default: the fewest logging
  points of any env, from the latest first logging point to the end), then the IQM over all
  (seed, env) pairs at each grid point gets a 95 % stratified-bootstrap CI
  (:func:`rliable.library.get_interval_estimates`, resampling seeds within each env,
  independently per grid point, as rliable does for sample-efficiency curves).
- **Final performance** per env: ``max_t IQM_seeds(normalized return)`` (the paper's statistic);
  across envs: the mean (or IQM) of the per-env values. It is a point estimate with no interval:
  a maximum over noisy checkpoints is biased upward, and so is every resample of it.
- **End-of-training score** per seed (:func:`end_scores`): the seed's mean normalized return
  over the last :data:`FINAL_WINDOW` (10 %) of its checkpoints. Seeds are independent draws of
  it, so the IQM over seeds has an interval that covers (Yuen's trimmed-mean t-interval,
  :mod:`dimreturn.analysis.intervals`), and so has the difference of two runs' IQMs: the
  statistic that *tests* "H gains over H = 0", "oracle beats NN", "Retrace matches CE (NN)".
  Across envs: the mean of the per-env IQMs, whatever ``across`` is.
- **Learning speed** per env: the first logged step at which ``IQM_seeds(normalized return) >=
  1`` (the baseline's best IQM), in % of that env's budget; a run that never gets there scores
  :data:`NEVER_REACHED` = 125 %. The value is censored (the true time is unknown, only
  > 100 %), so 125 is a marker, not an estimate: figures draw everything above 100 % as "not
  reached". Across envs: the mean of the per-env percentages (so one env that never reaches
  pushes the aggregate up by 25/n_envs points above its reached time, at most). A point
  estimate, paired with each seed's own first crossing (:func:`reach_percent`), which has an
  interval.
- **The same envs at every H.** A method is aggregated over *its* envs, those where it ran some
  H > 0: the baseline's runs in other envs are left out of its H = 0 (so its H = 0 and H > 0
  average the same envs), and a horizon run in only some of them is aggregated over those
  and marked ``complete = False``: it averages fewer envs than the method's other horizons and
  is not comparable with them (a budget that cuts the grid per env makes such cells; figures
  draw them apart, and the findings compare only complete ones).
- **Reproducibility.** rliable 1.2.0 draws bootstrap indices from numpy's *global* RNG
  (``np.random.choice`` in ``StratifiedBootstrap.update_indices``) and ignores its
  ``random_state`` argument; :func:`interval_estimate` seeds the global RNG with ``seed``
  before each estimate (each curve or point independently, so adding a method does not change
  another's CI) and restores the caller's RNG state afterwards.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd
from rliable import library as rly

from dimreturn.analysis import intervals as iv
from dimreturn.analysis.labels import family_label
from dimreturn.config import CONTINUOUS_METHODS
from dimreturn.config import method_name, parse_method

#: Columns that identify a run when a table has no ``key`` column.
RUN_COLUMNS = ("env", "agent", "expansion", "model", "horizon", "particles", "gamma", "budget", "method")
#: How a diverged seed is scored after its termination (see the module docstring).
DIVERGED_RULES = ("zero", "last", "drop")
#: Learning-speed value (in % of the budget) of a run that never reaches the baseline's best IQM.
NEVER_REACHED = 125.0
#: Fraction trimmed at each end by the IQM.
IQM_TRIM = iv.TRIM
#: Fraction of a run's checkpoints, at its end, over which each seed's end-of-training score is
#: averaged (:func:`end_scores`).
FINAL_WINDOW = 0.1

Selector = Mapping[str, Any] | Callable[[pd.DataFrame], pd.Series] | None


# ----- small statistics --------------------------------------------------------------------
def iqm(x: np.ndarray, axis: int | None = 0) -> np.ndarray:
    """Interquartile mean of ``x`` along ``axis`` (None: all elements): the mean after cutting
    ``int(0.25 * n)`` values from each end, as :func:`scipy.stats.trim_mean` (and so
    :func:`rliable.metrics.aggregate_iqm`) computes it; sort-based, for speed in the bootstrap."""
    x = np.asarray(x, dtype=float)
    if axis is None:
        x, axis = x.ravel(), 0
    n = x.shape[axis]
    cut = int(IQM_TRIM * n)
    s = np.sort(x, axis=axis)
    return np.take(s, np.arange(cut, n - cut), axis=axis).mean(axis=axis)


def nan_iqm(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """IQM along ``axis`` over the finite entries only (NaN where a slice has none).

    Same trimming as :func:`iqm` applied to each slice's finite values: with k finite values,
    ``int(0.25 * k)`` are cut from each end."""
    x = np.moveaxis(np.asarray(x, dtype=float), axis, 0)
    x = np.where(np.isfinite(x), x, np.nan)
    s = np.sort(x, axis=0)  # NaN last
    k = np.isfinite(s).sum(axis=0)
    cut = (IQM_TRIM * k).astype(int)
    i = np.arange(s.shape[0]).reshape((-1,) + (1,) * (s.ndim - 1))
    keep = (i >= cut) & (i < k - cut)
    total = np.where(keep, np.nan_to_num(s), 0.0).sum(axis=0)
    n = keep.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, total / np.maximum(n, 1), np.nan)


def ipr(x: np.ndarray, coverage: float = 0.9, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Inter-percentile range along ``axis``: the (1-coverage)/2 and (1+coverage)/2 quantiles
    (5th and 95th percentiles for the paper's 90 % IPR), NaN-aware."""
    q = 50.0 * (1.0 - coverage)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices stay NaN
        lo, hi = np.nanpercentile(np.asarray(x, dtype=float), [q, 100.0 - q], axis=axis)
    return lo, hi


def iqm_over_time(scores: np.ndarray) -> np.ndarray:
    """IQM over runs x tasks at each time step of a (runs, tasks, T) array -> (T,).

    Equal to ``[rliable.metrics.aggregate_iqm(scores[..., t]) for t in range(T)]`` (rliable's
    sample-efficiency statistic), in one vectorized call."""
    return iqm(scores.reshape(-1, scores.shape[-1]), axis=0)


def interval_estimate(scores: np.ndarray | Sequence[np.ndarray], statistic: Callable[..., np.ndarray],
                      *, reps: int = 2000, seed: int = 0, confidence: float = 0.95
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Point estimate and percentile stratified-bootstrap CI of ``statistic`` (rliable).

    ``scores`` is a (runs, tasks, ...) array -- runs are resampled with replacement within each
    task -- or a list of such arrays resampled independently (``statistic(*scores)``).
    numpy's global RNG is seeded with ``seed`` (rliable 1.2.0 draws from it and ignores
    ``random_state``) and restored afterwards. Returns ``(point, interval)`` with
    ``interval[0]`` the lower and ``interval[1]`` the upper bounds."""
    state = np.random.get_state()
    try:
        np.random.seed(seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            point, interval = rly.get_interval_estimates(
                {"x": scores}, statistic, reps=reps, confidence_interval_size=confidence)
    finally:
        np.random.set_state(state)
    return np.asarray(point["x"]), np.asarray(interval["x"])


# ----- selecting runs ----------------------------------------------------------------------
def method_agent(method: str) -> str:
    """The agent of a method label: 'sac-ce-oracle' -> 'sac', 'dqn-retrace' -> 'dqn'."""
    return parse_method(method)[0]


def default_baseline(agent: str) -> dict[str, Any]:
    """The paper's baseline selector for ``agent``: the same agent at H = 0 (no expansion)."""
    return {"agent": agent, "expansion": "none", "horizon": 0}


def _mask(table: pd.DataFrame, selector: Selector) -> pd.Series:
    if selector is None:
        return pd.Series(True, index=table.index)
    if callable(selector):
        return pd.Series(selector(table), index=table.index).astype(bool)
    mask = pd.Series(True, index=table.index)
    for col, value in selector.items():
        if col not in table:
            raise ValueError(f"baseline selector names column '{col}', which the table lacks")
        mask &= table[col].isna() if value is None else (table[col] == value)
    return mask


def select(table: pd.DataFrame, **filters: Any) -> pd.DataFrame:
    """Rows matching ``filters`` (column=value, or column=list of values), keeping the H = 0
    baseline rows whenever they match the filters on env, agent, gamma and budget.

    E.g. ``select(table, particles=30)`` keeps the 30-particle runs and their (1-particle)
    H = 0 baseline."""
    def match(cols):
        m = pd.Series(True, index=table.index)
        for col, v in filters.items():
            if col in cols:
                m &= table[col].isin(v) if isinstance(v, (list, tuple, set)) else table[col] == v
        return m
    base = (table["horizon"] == 0) & match({"env", "agent", "gamma", "budget"})
    return table[match(set(filters)) | base]


def _run_keys(table: pd.DataFrame) -> pd.Series:
    if "key" in table:
        return table["key"].astype(str)
    cols = [c for c in RUN_COLUMNS if c in table]
    return table[cols].astype(str).agg("|".join, axis=1)


def baseline_rows(table: pd.DataFrame, agent: str = "sac", baseline: Selector = None) -> pd.DataFrame:
    """Rows of the baseline run(s): ``baseline`` (a column->value mapping or a row predicate),
    by default :func:`default_baseline` of ``agent``."""
    return table[_mask(table, baseline if baseline is not None else default_baseline(agent))]


def present_methods(table: pd.DataFrame, agent: str | None = None, expansion: str | None = None) -> list[str]:
    """Expansion methods (H > 0) present in ``table``, in the paper's row order; ``agent`` and
    ``expansion`` ('critic', 'actor', 'retrace') keep only theirs."""
    found = table.loc[table["horizon"] > 0, "method"].dropna().unique().tolist()
    if agent is not None:
        found = [m for m in found if method_agent(m) == agent]
    if expansion is not None:
        found = [m for m in found if parse_method(m)[1] == expansion]
    rank = {f"{method_agent(m)}-{s}": i for m in found for i, s in enumerate(CONTINUOUS_METHODS)}
    return sorted(found, key=lambda m: (method_agent(m), rank.get(m, len(CONTINUOUS_METHODS)), m))


def with_baseline(table: pd.DataFrame, methods: Sequence[str], baseline: Selector = None) -> pd.DataFrame:
    """The rows of each method's family, labelled by the method: its own runs (H > 0) plus the
    baseline run as its H = 0 member (unless the table stores an H = 0 run under that label).

    A method equal to an agent name ('sac') is the baseline itself."""
    parts = []
    for method in methods:
        agent = method_agent(method)
        base = baseline_rows(table, agent, baseline)
        if method == agent:
            parts.append(base.assign(method=method))
            continue
        own = table[table["method"] == method]
        if not (own["horizon"] == 0).any():
            parts.append(base.assign(method=method))
        parts.append(own)
    if not parts:
        return table.iloc[:0]
    return pd.concat(parts, ignore_index=True)


def budget_steps(table: pd.DataFrame, override: Mapping[str, int] | None = None) -> dict[str, int]:
    """Budget (collected transitions) per env: the last logged step of the env in ``table``
    (the step of a run's final evaluation), unless ``override`` gives it."""
    steps = table.groupby("env")["step"].max().astype(int).to_dict()
    steps.update(dict(override or {}))
    return steps


# ----- curves of one run -------------------------------------------------------------------
@dataclass
class RunCurves:
    """One run in one env on a step grid: ``values[seed, t]`` (already filled after divergence
    by the rule), ``alive[seed, t]`` and, per seed, ``last_alive`` (step of its last row, or
    +inf for a seed that ran to the end)."""

    env: str
    method: str
    horizon: int
    key: str
    steps: np.ndarray
    values: np.ndarray
    alive: np.ndarray
    last_alive: np.ndarray

    def at(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values and alive mask interpolated (linearly, per seed) onto the steps ``x``."""
        vals = np.stack([np.interp(x, self.steps, v) for v in self.values])
        return vals, x[None, :] <= self.last_alive[:, None]


def check_rule(diverged: str, allowed=DIVERGED_RULES) -> None:
    """Raise :class:`ValueError` unless ``diverged`` (how a diverged seed counts) is one of ``allowed``."""
    if diverged not in allowed:
        raise ValueError(f"diverged = {diverged!r}; allowed: {', '.join(allowed)}")


def _curves(rows: pd.DataFrame, grid: np.ndarray, metric: str, seed_ids: np.ndarray,
            end_step: int, diverged: str, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(values[S, T], alive[S, T], last_alive[S]) of one run on ``grid`` (see module doc)."""
    values = np.full((seed_ids.size, grid.size), np.nan if diverged == "drop" else 0.0)
    alive = np.zeros((seed_ids.size, grid.size), bool)
    last_alive = np.full(seed_ids.size, -np.inf)
    by_seed = dict(tuple(rows.groupby("seed")))
    for i, s in enumerate(seed_ids):
        r = by_seed.get(s)
        if r is None:  # no rows at all: diverged before its first log
            continue
        r = r.sort_values("step")
        last_row = r["step"].iloc[-1]
        terminated = last_row < end_step
        ok = np.isfinite(r[metric].to_numpy(float))
        if not ok.any():
            continue
        st, v = r["step"].to_numpy(float)[ok], r[metric].to_numpy(float)[ok] / scale
        within = grid <= last_row if terminated else np.ones(grid.size, bool)
        values[i, within] = np.interp(grid[within], st, v)
        if terminated and diverged == "last":
            values[i, ~within] = v[-1]
        alive[i] = within
        last_alive[i] = last_row if terminated else np.inf
    return values, alive, last_alive


def normalization_constants(table: pd.DataFrame, agent: str = "sac", *, baseline: Selector = None,
                            metric: str = "eval_return", diverged: str = "zero") -> pd.Series:
    """Per env: ``C_env = max over logged steps t of IQM over seeds of metric[seed, t]`` of the
    baseline run (default: ``agent`` at H = 0). Raises when an env's baseline matches several
    runs, or when ``C_env <= 0`` or is not finite."""
    check_rule(diverged, ("zero", "last"))
    rows = baseline_rows(table, agent, baseline)
    if rows.empty:
        raise ValueError(f"no baseline rows ({baseline or default_baseline(agent)}) in the table")
    desc = baseline if baseline is not None and not callable(baseline) else default_baseline(agent)
    out = {}
    end = table.groupby("env")["step"].max()
    for env, r in rows.groupby("env"):
        keys = _run_keys(r).unique()
        if len(keys) > 1:
            raise ValueError(f"env '{env}': the baseline {desc} matches {len(keys)} runs ({', '.join(keys)}); "
                             "narrow it with the baseline selector (e.g. add gamma or budget)")
        grid = np.sort(r["step"].unique()).astype(float)
        seed_ids = np.sort(table.loc[table["env"] == env, "seed"].unique())
        values, _, _ = _curves(r, grid, metric, seed_ids, end[env], diverged)
        c = float(np.max(iqm(values, axis=0)))
        if not np.isfinite(c) or c <= 0:
            raise ValueError(
                f"env '{env}': the baseline {desc} has max IQM {metric} = {c:.4g} <= 0 (or not finite); "
                "normalizing by it would flip the order of scores or blow them up. Choose another "
                "baseline (baseline=...) or shift the returns to be positive before normalizing.")
        out[env] = c
    return pd.Series(out, name=f"max IQM {metric}")


class _Constants:
    """Normalization constants per agent, computed once per call."""

    def __init__(self, table, baseline, metric, diverged):
        self.table, self.baseline, self.metric, self.diverged = table, baseline, metric, diverged
        self.cache: dict[str, pd.Series] = {}

    def __call__(self, method: str, env: str) -> float:
        agent = method_agent(method) if self.baseline is None else "__given__"
        if agent not in self.cache:
            self.cache[agent] = normalization_constants(
                self.table, method_agent(method), baseline=self.baseline, metric=self.metric,
                diverged=self.diverged)
        if env not in self.cache[agent].index:
            raise ValueError(f"env '{env}' has no baseline run "
                             f"({self.baseline or default_baseline(method_agent(method))}) to normalize by")
        return float(self.cache[agent][env])


def normalize(table: pd.DataFrame, *, baseline: Selector = None, metric: str = "eval_return",
              out: str = "normalized_return", diverged: str = "zero") -> pd.DataFrame:
    """A copy of ``table`` with ``out = metric / C_env`` (see :func:`normalization_constants`);
    each agent by its own H = 0 baseline unless ``baseline`` selects one for all rows."""
    const = _Constants(table, baseline, metric, diverged if diverged != "drop" else "zero")
    result = table.copy()
    scale = pd.Series(np.nan, index=table.index)
    for (agent, env), idx in table.groupby(["agent", "env"]).groups.items():
        scale[idx] = const(agent, env)
    result[out] = table[metric].to_numpy(float) / scale.to_numpy()
    return result


def run_curves(table: pd.DataFrame, methods: Sequence[str] | None = None, *,
               metric: str = "eval_return", normalized: bool = False, baseline: Selector = None,
               diverged: str = "zero", envs: Sequence[str] | None = None,
               horizons: Sequence[int] | None = None) -> list[RunCurves]:
    """Every (env, method, H) run of the methods' families as seed x step matrices on the env's
    step grid (the union of logged steps in that env), filled after divergence by ``diverged``;
    divided by ``C_env`` when ``normalized``. Seeds: every seed id logged in the env."""
    check_rule(diverged)
    methods = list(methods) if methods is not None else (present_methods(table) or
                                                         sorted(table["agent"].unique()))
    fam = with_baseline(table, methods, baseline)
    if envs is not None:
        fam = fam[fam["env"].isin(envs)]
    if horizons is not None:
        fam = fam[fam["horizon"].isin(horizons)]
    const = _Constants(table, baseline, metric, "zero" if diverged == "drop" else diverged)
    end = table.groupby("env")["step"].max()
    grids = {e: np.sort(g.unique()).astype(float) for e, g in table.groupby("env")["step"]}
    seed_ids = {e: np.sort(g.unique()) for e, g in table.groupby("env")["seed"]}
    out = []
    for (method, horizon, env), rows in fam.groupby(["method", "horizon", "env"], sort=False):
        keys = _run_keys(rows).unique()
        if len(keys) > 1:
            cols = [c for c in RUN_COLUMNS if c in rows and rows[c].nunique(dropna=False) > 1]
            raise ValueError(f"{len(keys)} runs for (env={env}, method={method}, H={horizon}); they differ in "
                             f"{cols or 'key'}: filter the table first (e.g. select(table, particles=1))")
        scale = const(method, env) if normalized else 1.0
        values, alive, last = _curves(rows, grids[env], metric, seed_ids[env], end[env], diverged, scale)
        out.append(RunCurves(env, method, int(horizon), keys[0], grids[env], values, alive, last))
    return out


def env_curves(table: pd.DataFrame, methods: Sequence[str] | None = None, *,
               metric: str = "eval_return", normalized: bool = False, coverage: float = 0.9,
               baseline: Selector = None, diverged: str = "zero", envs: Sequence[str] | None = None,
               horizons: Sequence[int] | None = None) -> pd.DataFrame:
    """Per env, method and H, at each logged step: the IQM over seeds and the ``coverage``
    inter-percentile range over seeds (90 % IPR: 5th-95th percentiles) of ``metric``.

    Columns: env, method, horizon, step, iqm, lo, hi, alive (fraction of seeds alive)."""
    frames = []
    for rc in run_curves(table, methods, metric=metric, normalized=normalized, baseline=baseline,
                         diverged=diverged, envs=envs, horizons=horizons):
        centre = nan_iqm(rc.values) if diverged == "drop" else iqm(rc.values, axis=0)
        lo, hi = ipr(rc.values, coverage)
        frames.append(pd.DataFrame(dict(env=rc.env, method=rc.method, horizon=rc.horizon, step=rc.steps,
                                        iqm=centre, lo=lo, hi=hi, alive=rc.alive.mean(axis=0))))
    if not frames:
        return pd.DataFrame(columns=["env", "method", "horizon", "step", "iqm", "lo", "hi", "alive"])
    return pd.concat(frames, ignore_index=True)


def _groups(curves: list[RunCurves]) -> dict[tuple[str, int], tuple[list[RunCurves], bool]]:
    """(method, H) -> (its runs in the method's envs, whether it has a run in each of them); the
    method's envs are those with a run at H > 0, or every env of a baseline-only family (see
    "The same envs at every H" above)."""
    expanded: dict[str, set[str]] = {}
    for rc in curves:
        if rc.horizon > 0:
            expanded.setdefault(rc.method, set()).add(rc.env)
    own = {m: expanded.get(m) or {rc.env for rc in curves if rc.method == m} for m in {rc.method for rc in curves}}
    groups: dict[tuple[str, int], list[RunCurves]] = {}
    for rc in curves:
        if rc.env in own[rc.method]:
            groups.setdefault((rc.method, rc.horizon), []).append(rc)
    return {(m, h): (runs, {rc.env for rc in runs} == own[m]) for (m, h), runs in groups.items()}


def _same_seed_count(method: str, horizon: int, runs: list[RunCurves]) -> int:
    counts = {rc.env: rc.values.shape[0] for rc in runs}
    if len(set(counts.values())) > 1:
        raise ValueError(f"(method={method}, H={horizon}): aggregating across envs needs the same number "
                         f"of seeds in every env (stratified bootstrap), got {counts}")
    return next(iter(counts.values()))


def progress_grid(curves: list[RunCurves], budget: Mapping[str, int], n_points: int | None = None) -> np.ndarray:
    """Common grid of training progress (fraction of each env's budget) for aggregated curves:
    ``n_points`` (default: the fewest logged steps of any env) evenly spaced values from the
    latest first logging point to the earliest last one."""
    by_env = {rc.env: rc.steps / budget[rc.env] for rc in curves}
    start = max(f[0] for f in by_env.values())
    stop = min(f[-1] for f in by_env.values())
    n = n_points or min(f.size for f in by_env.values())
    return np.linspace(start, stop, n)


def aggregate_curves(table: pd.DataFrame, methods: Sequence[str] | None = None, *, reps: int = 2000,
                     seed: int = 0, confidence: float = 0.95, baseline: Selector = None,
                     metric: str = "eval_return", diverged: str = "zero", n_points: int | None = None,
                     budget: Mapping[str, int] | None = None, envs: Sequence[str] | None = None,
                     horizons: Sequence[int] | None = None) -> pd.DataFrame:
    """Aggregated learning curves across envs: at each point of a common progress grid, the
    IQM of the normalized return over all (seed, env) pairs, with a ``confidence`` stratified
    bootstrap CI (rliable ``get_interval_estimates`` with the per-step ``aggregate_iqm``,
    ``reps`` resamples, numpy's global RNG seeded with ``seed``).

    Columns: method, horizon, progress (% of budget), iqm, lo, hi, alive (fraction of (seed,
    env) pairs alive), n_envs, n_seeds, complete (the cell covers every env of its method)."""
    check_rule(diverged, ("zero", "last"))
    curves = run_curves(table, methods, metric=metric, normalized=True, baseline=baseline,
                        diverged=diverged, envs=envs, horizons=horizons)
    if not curves:
        return pd.DataFrame(columns=["method", "horizon", "progress", "iqm", "lo", "hi", "alive",
                                     "n_envs", "n_seeds", "complete"])
    budget = budget_steps(table, budget)
    grid = progress_grid(curves, budget, n_points)
    frames, memo = [], {}
    for (method, horizon), (runs, complete) in _groups(curves).items():
        n_seeds = _same_seed_count(method, horizon, runs)
        ident = tuple(sorted(rc.key + rc.env for rc in runs))
        if ident not in memo:  # the shared H = 0 baseline is bootstrapped once
            at = [rc.at(grid * budget[rc.env]) for rc in runs]
            scores = np.stack([v for v, _ in at], axis=1)  # (seeds, envs, T)
            alive = np.stack([a for _, a in at], axis=1).mean(axis=(0, 1))
            point, interval = interval_estimate(scores, iqm_over_time, reps=reps, seed=seed,
                                                confidence=confidence)
            memo[ident] = (point, interval, alive)
        point, interval, alive = memo[ident]
        frames.append(pd.DataFrame(dict(method=method, horizon=horizon, progress=100.0 * grid, iqm=point,
                                        lo=interval[0], hi=interval[1], alive=alive, n_envs=len(runs),
                                        n_seeds=n_seeds, complete=complete)))
    return pd.concat(frames, ignore_index=True)


# ----- per-env scalar statistics, aggregated across envs ------------------------------------
_ACROSS = {"mean": np.mean, "median": np.median, "iqm": lambda v: float(iqm(np.asarray(v), axis=None))}


def final_window(n_checkpoints: int, window: float = FINAL_WINDOW) -> int:
    """Checkpoints in the end-of-training window: ``window`` of them, at least one."""
    return max(1, int(round(window * n_checkpoints)))


def end_scores(values: np.ndarray, window: float = FINAL_WINDOW) -> np.ndarray:
    """Each seed's end-of-training score: (seeds, T) -> (seeds,), the mean over its last
    :func:`final_window` checkpoints."""
    values = np.asarray(values, float)
    return values[:, -final_window(values.shape[-1], window):].mean(axis=-1)


def reach_percent(values: np.ndarray, steps: np.ndarray, budget: float, *, target: float = 1.0,
                  never: float = NEVER_REACHED) -> np.ndarray:
    """Each seed's learning speed: (seeds, T) -> (seeds,), % of ``budget`` at the first
    checkpoint where the seed's own return reaches ``target``; ``never`` where it never does."""
    values = np.asarray(values, float)
    hit = values >= target - 1e-9 * abs(target)
    pct = 100.0 * np.asarray(steps, float)[hit.argmax(axis=-1)] / budget
    return np.where(hit.any(axis=-1), pct, never)


def _stack(runs: list[RunCurves], budget: Mapping[str, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Runs of one (method, H) as values (seeds, envs, T) padded with -inf (never a max, never
    reaching a target), steps (envs, T) and budgets (envs,)."""
    t = max(rc.steps.size for rc in runs)
    values = np.full((runs[0].values.shape[0], len(runs), t), -np.inf)
    steps = np.full((len(runs), t), np.inf)
    for j, rc in enumerate(runs):
        values[:, j, : rc.steps.size] = rc.values
        steps[j, : rc.steps.size] = rc.steps
    return values, steps, np.array([budget[rc.env] for rc in runs], dtype=float)


def _final(curve: np.ndarray, steps: np.ndarray, budget: np.ndarray, **_) -> np.ndarray:
    """Per env: max over steps of the IQM curve (envs, T) -> (envs,)."""
    return curve.max(axis=-1)


def _speed(curve: np.ndarray, steps: np.ndarray, budget: np.ndarray, *, target: float, never: float) -> np.ndarray:
    """Per env: % of the budget at the first step where the IQM curve reaches ``target``."""
    hit = curve >= target - 1e-9 * abs(target)  # C/C may round just below 1
    first = hit.argmax(axis=-1)
    pct = 100.0 * np.take_along_axis(steps, first[:, None], axis=-1)[:, 0] / budget
    return np.where(hit.any(axis=-1), pct, never)


def _per_env(values: np.ndarray) -> np.ndarray:
    """IQM over seeds of (seeds, envs, T) values -> (envs, T)."""
    return iqm(values, axis=0)


def _seed_final(rc: RunCurves, budget: Mapping[str, int], **_) -> np.ndarray:
    return end_scores(rc.values)


def _seed_speed(rc: RunCurves, budget: Mapping[str, int], *, target: float, never: float) -> np.ndarray:
    return reach_percent(rc.values, rc.steps, budget[rc.env], target=target, never=never)


def _matrix(runs: Sequence[RunCurves], seed_fn, budget, kwargs) -> np.ndarray:
    """(seeds, envs) per-seed scores of the runs of one (method, H)."""
    return np.stack([seed_fn(rc, budget, **kwargs) for rc in runs], axis=1)


def score_matrices(table: pd.DataFrame, methods: Sequence[str] | None = None, *, baseline: Selector = None,
                   metric: str = "eval_return", diverged: str = "zero", envs: Sequence[str] | None = None
                   ) -> dict[tuple[str, int], tuple[list[str], np.ndarray, bool]]:
    """(method, H) -> (its envs, the (seeds, envs) end-of-training scores of :func:`end_scores`,
    whether it covers every env of its method), over the method's envs ("The same envs at every
    H" above)."""
    check_rule(diverged, ("zero", "last"))
    curves = run_curves(table, methods, metric=metric, normalized=True, baseline=baseline, diverged=diverged,
                        envs=envs)
    out = {}
    for (method, horizon), (runs, complete) in _groups(curves).items():
        _same_seed_count(method, horizon, runs)
        out[(method, horizon)] = ([rc.env for rc in runs], np.stack([end_scores(rc.values) for rc in runs], 1),
                                  complete)
    return out


_EMPTY_INTERVAL = iv.Interval(np.nan, np.nan, np.nan, np.nan, np.nan, np.nan, np.nan)
_SCALAR_COLUMNS = ["method", "horizon", "estimate", "score", "score_lo", "score_hi", "gain", "gain_lo", "gain_hi",
                   "n_envs", "n_seeds", "complete"]


def _scalar_statistic(table, methods, paper_fn, seed_fn, name, *, confidence, baseline, metric, diverged, budget,
                      across, envs, horizons, per_env, **kwargs) -> pd.DataFrame:
    check_rule(diverged, ("zero", "last"))
    if across not in _ACROSS:
        raise ValueError(f"across = {across!r}; allowed: {', '.join(_ACROSS)}")
    curves = run_curves(table, methods, metric=metric, normalized=True, baseline=baseline,
                        diverged=diverged, envs=envs, horizons=horizons)
    budget = budget_steps(table, budget)
    if per_env:
        rows = []
        for rc in curves:
            score = iv.iqm_interval(seed_fn(rc, budget, **kwargs), confidence)
            rows.append(dict(env=rc.env, method=rc.method, horizon=rc.horizon,
                             **{name: float(paper_fn(iqm(rc.values, axis=0)[None], rc.steps[None],
                                                     np.array([budget[rc.env]], float), **kwargs)[0])},
                             score=score.estimate, score_lo=score.lo, score_hi=score.hi))
        return pd.DataFrame(rows, columns=["env", "method", "horizon", name, "score", "score_lo", "score_hi"])
    rows = []
    agg = _ACROSS[across]
    groups = _groups(curves)
    for (method, horizon), (runs, complete) in groups.items():
        n_seeds = _same_seed_count(method, horizon, runs)
        values, steps, budgets = _stack(runs, budget)
        paper = float(agg(paper_fn(_per_env(values), steps, budgets, **kwargs)))
        score = iv.iqm_interval(_matrix(runs, seed_fn, budget, kwargs), confidence)
        gain = _EMPTY_INTERVAL
        base = {rc.env: rc for rc in groups.get((method, 0), ([], False))[0]}
        if horizon > 0 and all(rc.env in base for rc in runs):
            gain = iv.difference(_matrix(runs, seed_fn, budget, kwargs),
                                 _matrix([base[rc.env] for rc in runs], seed_fn, budget, kwargs), confidence)
        rows.append(dict(method=method, horizon=horizon, estimate=paper, score=score.estimate, score_lo=score.lo,
                         score_hi=score.hi, gain=gain.estimate, gain_lo=gain.lo, gain_hi=gain.hi, n_envs=len(runs),
                         n_seeds=n_seeds, complete=complete))
    return pd.DataFrame(rows, columns=_SCALAR_COLUMNS)


def by_horizon(table: pd.DataFrame, value: str = "estimate", index: Sequence[str] = ("method",),
               agg: str = "mean") -> pd.DataFrame:
    """A result table as a reader scans it: one row per ``index``, one column per horizon H,
    ``value`` in the cells (``agg`` over rows that share a cell: 'max' for a curve's peak)."""
    return table.pivot_table(index=list(index), columns="horizon", values=value, aggfunc=agg, dropna=False)


def final_performance(table: pd.DataFrame, methods: Sequence[str] | None = None, *, confidence: float = 0.95,
                      baseline: Selector = None, metric: str = "eval_return", diverged: str = "zero",
                      across: str = "mean", envs: Sequence[str] | None = None,
                      horizons: Sequence[int] | None = None, per_env: bool = False) -> pd.DataFrame:
    """fig:aggregated_final_performance. ``estimate``, the paper's statistic: per env and (method,
    H) the ``max over logged steps of IQM over seeds of the normalized return`` (the baseline
    scores exactly 1), across envs the ``across`` ('mean' | 'iqm' | 'median') of the per-env
    values. It is a point estimate only: a maximum over noisy checkpoints sits above the maximum
    of the true curve, and resampling seeds cannot give it an interval that covers (the bootstrap's
    maxima start at the estimate; tests/test_intervals.py measures it).

    Beside it, ``score``: each seed's end-of-training score (:func:`end_scores`, its mean over
    the last :data:`FINAL_WINDOW` of checkpoints, with no choice made on the data), IQM over
    seeds per env, mean over envs, with its ``confidence`` interval ``score_lo``, ``score_hi``
    (:func:`dimreturn.analysis.intervals.iqm_interval`); and for H > 0 ``gain``, the score minus
    the same family's H = 0 score over the same envs, with the interval of that difference
    (``gain_lo``, ``gain_hi``; :func:`dimreturn.analysis.intervals.difference`): H gains over
    H = 0 where ``gain_lo > 0``.

    Columns: method, horizon, estimate, score, score_lo, score_hi, gain, gain_lo, gain_hi, n_envs,
    n_seeds, complete (the cell covers every env of its method: "The same envs at every H"
    above); with ``per_env``: env, method, horizon, final, score, score_lo, score_hi."""
    return _scalar_statistic(table, methods, _final, _seed_final, "final", confidence=confidence,
                             baseline=baseline, metric=metric, diverged=diverged, budget=None, across=across,
                             envs=envs, horizons=horizons, per_env=per_env)


def learning_speed(table: pd.DataFrame, methods: Sequence[str] | None = None, *, confidence: float = 0.95,
                   baseline: Selector = None, metric: str = "eval_return", diverged: str = "zero",
                   target: float = 1.0, never_reached: float = NEVER_REACHED,
                   budget: Mapping[str, int] | None = None, across: str = "mean",
                   envs: Sequence[str] | None = None, horizons: Sequence[int] | None = None,
                   per_env: bool = False) -> pd.DataFrame:
    """fig:aggregated_learning_speed. ``estimate``, the paper's statistic: per env and (method,
    H) the first logged step at which the IQM over seeds of the normalized return reaches
    ``target`` (1 = the baseline's best IQM), as % of the env's budget (:func:`budget_steps`),
    ``never_reached`` (125 %) when it never does; across envs the ``across`` of the per-env
    percentages. A point estimate only, as :func:`final_performance`'s: a first crossing of a
    noisy IQM curve.

    Beside it, ``score``: each seed's own first crossing (:func:`reach_percent`, censored at
    ``never_reached``), IQM over seeds, mean over envs, with its interval, and ``gain`` (H minus
    H = 0; negative is faster) with the interval of the difference, as in
    :func:`final_performance`.

    Columns as :func:`final_performance`; with ``per_env``: env, method, horizon, percent,
    score, score_lo, score_hi."""
    return _scalar_statistic(table, methods, _speed, _seed_speed, "percent", confidence=confidence,
                             baseline=baseline, metric=metric, diverged=diverged, budget=budget,
                             across=across, envs=envs, horizons=horizons, per_env=per_env,
                             target=target, never=never_reached)


GAP_COLUMNS = ["horizon", "estimate", "lo", "hi", "paper", "spread", "components", "n_envs", "n_seeds", "envs"]


def _gap_row(horizon: int, x: Sequence[RunCurves], y: Sequence[RunCurves], budget, across, confidence) -> dict:
    d = iv.difference(np.stack([end_scores(rc.values) for rc in x], axis=1),
                      np.stack([end_scores(rc.values) for rc in y], axis=1), confidence)
    fn = _ACROSS[across]
    paper = [fn(_final(_per_env(_stack(list(runs), budget)[0]), None, None)) for runs in (x, y)]
    return dict(horizon=int(horizon), estimate=d.estimate, lo=d.lo, hi=d.hi, paper=float(paper[0] - paper[1]),
                spread=d.spread, components=d.components, n_envs=len(x),
                n_seeds=min(x[0].values.shape[0], y[0].values.shape[0]), envs=tuple(rc.env for rc in x))


def final_performance_gap(table: pd.DataFrame, oracle: str, ensemble: str, *, confidence: float = 0.95,
                          baseline: Selector = None, metric: str = "eval_return", diverged: str = "zero",
                          across: str = "mean", envs: Sequence[str] | None = None,
                          other: pd.DataFrame | None = None) -> pd.DataFrame:
    """``oracle`` minus ``ensemble`` at each H > 0 both have in the same envs (the return gap of
    model accuracy; any two methods): ``estimate``, the difference of the end-of-training scores
    of :func:`final_performance`, with its ``confidence`` interval ``lo``, ``hi``
    (:func:`dimreturn.analysis.intervals.difference`, the two runs' seeds independent), and
    ``paper``, the difference of the paper's statistic (max over training of the IQM, ``across``
    envs; a point estimate). ``spread`` and ``components`` are the difference's between-seed
    spread for :func:`dimreturn.analysis.intervals.seeds_needed`; ``envs`` the envs both ran at
    that H (a tuple). With ``other``, ``ensemble``'s runs come from that table (e.g. the particle
    runs against the one-particle runs of the same method), each normalized by its own table's
    baseline.

    Columns: horizon, estimate, lo, hi, paper, spread, components, n_envs, n_seeds, envs."""
    check_rule(diverged, ("zero", "last"))
    kw = dict(metric=metric, normalized=True, baseline=baseline, diverged=diverged, envs=envs)
    first = run_curves(table, [oracle], **kw)
    second = run_curves(table if other is None else other, [ensemble], **kw)
    budget = {**budget_steps(table), **({} if other is None else budget_steps(other))}
    by_x = {(rc.horizon, rc.env): rc for rc in first}
    by_y = {(rc.horizon, rc.env): rc for rc in second}
    order = list(dict.fromkeys(rc.env for rc in first))
    rows = []
    for h in sorted({h for h, _ in by_x if h > 0}):
        shared = [e for e in order if (h, e) in by_x and (h, e) in by_y]
        if not shared:
            continue
        x, y = [by_x[(h, e)] for e in shared], [by_y[(h, e)] for e in shared]
        _same_seed_count(oracle, h, x), _same_seed_count(ensemble, h, y)
        rows.append(_gap_row(h, x, y, budget, across, confidence))
    return pd.DataFrame(rows, columns=GAP_COLUMNS)


def model_pairs(table: pd.DataFrame, agent: str = "sac") -> list[tuple[str, str]]:
    """The (oracle, learned model) method pairs of ``agent`` that ``table`` has both of, CE before
    AE: the pairs whose gap answers the paper's Q2 (arXiv 2412.20537, Section 3)."""
    present = set(present_methods(table, agent))
    pairs = [(method_name(agent, e, "oracle"), method_name(agent, e, "ensemble")) for e in ("critic", "actor")]
    return [p for p in pairs if set(p) <= present]


def model_gaps(table: pd.DataFrame, agent: str = "sac", *, envs: Sequence[str] | None = None,
               confidence: float = 0.95) -> dict[str, pd.DataFrame]:
    """Per pair of :func:`model_pairs`, labelled 'SAC-CE' etc.: oracle minus learned model in
    end-of-training score at each H (:func:`final_performance_gap`)."""
    return {family_label(agent, parse_method(oracle)[1]):
            final_performance_gap(table, oracle, ensemble, envs=envs, confidence=confidence)
            for oracle, ensemble in model_pairs(table, agent)}


def final_model_fit(table: pd.DataFrame, columns: Sequence[str] = ("model_nll", "model_mse")) -> pd.DataFrame:
    """The learned ensemble's held-out fit at each run's last checkpoint: ``columns`` (one-step
    NLL and MSE), IQM over seeds (finite values only), per env, method and H. Empty where the
    table has no learned-model run."""
    cols = [c for c in columns if c in table]
    ens = table[table["model"] == "ensemble"] if "model" in table else table.iloc[:0]
    if ens.empty or not cols:
        return pd.DataFrame(columns=["env", "method", "horizon", *cols]).set_index(["env", "method", "horizon"])
    last = ens[ens["step"] == ens.groupby("key")["step"].transform("max")]
    return last.groupby(["env", "method", "horizon"])[cols].agg(lambda v: float(nan_iqm(v.to_numpy())))


def particle_gaps(particles: pd.DataFrame, single: pd.DataFrame, methods: Sequence[str], *,
                  envs: Sequence[str] | None = None, confidence: float = 0.95) -> pd.DataFrame:
    """Per method of ``methods`` run in both tables and H > 0: the runs of ``particles`` (several
    particles per target) minus those of ``single`` (one), each normalized by its own table's
    baseline, as :func:`final_performance_gap`.

    Columns: method, then those of :func:`final_performance_gap`."""
    frames = [final_performance_gap(particles, m, m, other=single, envs=envs, confidence=confidence).assign(method=m)
              for m in methods if m in set(single["method"])]
    columns = ["method", *GAP_COLUMNS]
    return pd.concat(frames, ignore_index=True)[columns] if frames else pd.DataFrame(columns=columns)


def normalizable(table: pd.DataFrame, agent: str) -> pd.DataFrame:
    """``table`` without the envs whose ``agent`` H = 0 baseline never scores above 0 (there the
    normalization by the baseline's best IQM is undefined)."""
    keep = []
    for env in dict.fromkeys(table.loc[table["agent"] == agent, "env"]):
        try:
            normalization_constants(table[table["env"] == env], agent)
            keep.append(env)
        except ValueError:
            pass
    return table[table["env"].isin(keep) | (table["agent"] != agent)]
