"""The paper's figures from a tidy learning-curve table (see :mod:`dimreturn.analysis.aggregate`).

Every function returns a :class:`matplotlib.figure.Figure` and draws only what the table has:
missing methods, envs or horizons are left out (or a panel says "no runs"). Horizons use one
sequential, colour-blind-safe palette everywhere (viridis, ordered by H over the paper's grid,
so H = 5 has the same colour in every figure); H = 0, the baseline, is black and drawn on top.
Each data line carries the label ``"H=<h>"`` (or the series name), reference lines have
``_``-labels, so a figure can be checked by counting its labelled lines. The last section draws
what the paper's figures leave open (:mod:`dimreturn.analysis.beyond`).
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib import ticker
from matplotlib.lines import Line2D

from dimreturn.analysis import aggregate as ag
from dimreturn.analysis import beyond
from dimreturn.analysis.labels import ENV_ORDER, env_label, expansion_label, family_label, method_label  # noqa: F401  (re-exported)
from dimreturn.config import ENV_LABELS, PAPER_HORIZONS, method_name, parse_method

#: Okabe-Ito, the colour-blind-safe qualitative palette, for series that are not horizons.
OKABE_ITO = ("#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#D55E00", "#F0E442", "#000000")
BASELINE_COLOR = "#000000"
AGG_FACE = "#ebebeb"  # the paper's grey background of aggregated panels

_STYLE = {
    "font.size": 8, "axes.titlesize": 9, "axes.labelsize": 8, "xtick.labelsize": 7, "ytick.labelsize": 7,
    "legend.fontsize": 8, "axes.spines.top": False, "axes.spines.right": False, "axes.grid": True,
    "grid.color": "#d9d9d9", "grid.linewidth": 0.5, "axes.edgecolor": "#444444", "lines.linewidth": 1.3,
    "figure.dpi": 100, "axes.titleweight": "bold", "legend.frameon": False,
}


# ----- labels and colours ---------------------------------------------------------------------
def horizon_palette(horizons: Sequence[int]) -> dict[int, tuple]:
    """H -> colour: black for H = 0, plasma (deep blue, purple, red, orange: one lightness ramp,
    colour-blind safe) for H > 0, by rank of H among the paper's horizons and those given, so
    colours agree across figures."""
    allh = sorted({h for h in (*PAPER_HORIZONS, *horizons) if h > 0})
    cmap = matplotlib.colormaps["plasma"]
    pos = np.linspace(0.05, 0.82, len(allh)) if len(allh) > 1 else [0.4]
    out = {h: cmap(p) for h, p in zip(allh, pos)}
    out[0] = matplotlib.colors.to_rgba(BASELINE_COLOR)
    return {h: out[h] for h in horizons}


def _h_label(h: int, agent: str | None = None) -> str:
    return f"H={h}" + (f" ({agent.upper()})" if h == 0 and agent else "")


def _steps_fmt(x, _pos=None) -> str:
    for div, suf in ((1e6, "M"), (1e3, "k")):
        if abs(x) >= div:
            v = x / div
            return f"{v:.0f}{suf}" if float(v).is_integer() else f"{v:.1f}{suf}"
    return f"{x:.0f}"


def _order_envs(envs) -> list[str]:
    envs = list(dict.fromkeys(envs))
    rank = {e: i for i, e in enumerate(ENV_ORDER)}
    return sorted(envs, key=lambda e: (rank.get(e, len(rank)), e))


def _legend(fig, horizons, agent=None, extra: Sequence[Line2D] = (), title="rollout horizon") -> None:
    pal = horizon_palette(horizons)
    handles = [Line2D([], [], color=pal[h], lw=2.0 if h == 0 else 1.6, label=_h_label(h, agent))
               for h in horizons] + list(extra)
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), title=title,
               title_fontsize=8, handlelength=1.8, columnspacing=1.2)


def _finish(fig, title):
    if title:
        fig.suptitle(title, fontsize=10, fontweight="bold")
    return fig


def _no_runs(ax, text: str = "no runs", y: float = 0.5) -> None:
    ax.text(0.5, y, text, transform=ax.transAxes, ha="center", va="center", color="#999999")


def unavailable(message: str, title: str) -> matplotlib.figure.Figure:
    """The figure a page shows where its budget's grid has no run to draw: the figure's place
    and title, and what is missing, so that a page says what it lacks instead of hiding it."""
    with plt.rc_context(_STYLE):
        fig, ax = plt.subplots(figsize=(6.0, 1.4), layout="constrained")
        ax.set_axis_off()
        ax.text(0.5, 0.5, message, transform=ax.transAxes, ha="center", va="center", color="#666666", wrap=True)
    return _finish(fig, title)


#: Legend entries for aggregated cells over fewer envs than their method's others (``complete = False``).
_PARTIAL_LINE = Line2D([], [], color="#555555", lw=1.3, ls="--", label="dashed: fewer envs")
_PARTIAL_POINT = Line2D([], [], color="#555555", marker="o", mfc="white", ls="none", label="hollow: fewer envs")


def _partial(d) -> bool:
    """Whether an aggregated cell (rows of one method and H) covers fewer envs than its method's others."""
    return "complete" in d and not bool(np.all(np.asarray(d["complete"], dtype=bool)))


def _curve(ax, x, centre, lo, hi, alive, colour, label, min_alive, lw=1.3, zorder=2, ls="-") -> None:
    """A centre line with its band, drawn while ``alive >= min_alive``; an 'x' where it ends early."""
    keep = np.asarray(alive) >= min_alive - 1e-12
    if not keep.any():
        return
    last = np.flatnonzero(keep)[-1]
    sl = slice(0, last + 1)
    x, centre, lo, hi = (np.asarray(a)[sl] for a in (x, centre, lo, hi))
    ax.fill_between(x, lo, hi, color=colour, alpha=0.18, lw=0, zorder=zorder - 1)
    ax.plot(x, centre, color=colour, label=label, lw=lw, zorder=zorder, ls=ls)
    if last < len(keep) - 1:  # the run's seeds mostly terminated: mark where the curve ends
        ax.scatter([x[-1]], [centre[-1]], marker="x", s=18, color=colour, zorder=zorder + 1, lw=1.2)


def save(fig: matplotlib.figure.Figure, path_without_ext: str | Path, dpi: int = 200,
         formats: Sequence[str] = ("png", "pdf")) -> list[Path]:
    """Write ``fig`` as ``<path>.png`` (``dpi``, at least 150) and ``<path>.pdf``; returns the paths."""
    base = Path(path_without_ext)
    base.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for fmt in formats:
        p = base.with_name(base.name + f".{fmt}")
        fig.savefig(p, dpi=max(dpi, 150), bbox_inches="tight")
        out.append(p)
    return out


def _default_rows(table: pd.DataFrame, rows, agent) -> tuple[list[str], str]:
    if agent is None:
        agents = table["agent"].dropna().unique().tolist()
        agent = "sac" if "sac" in agents else (agents[0] if agents else "sac")
    present = ag.present_methods(table, agent)
    if rows is None:
        return present, agent
    missing = [m for m in rows if m not in present]
    if missing:
        warnings.warn(f"no runs for {missing}; their rows are left out", stacklevel=3)
    return [m for m in rows if m in present], agent


def _horizons(table: pd.DataFrame, horizons) -> list[int]:
    present = sorted(int(h) for h in table["horizon"].unique())
    return present if horizons is None else [h for h in horizons if h in present]


# ----- learning curves ------------------------------------------------------------------------
def learning_curves_grid(table: pd.DataFrame, rows: Sequence[str] | None = None, envs: Sequence[str] | None = None,
                         horizons: Sequence[int] | None = None, *, agent: str | None = None,
                         baseline: ag.Selector = None, reps: int = 2000, seed: int = 0, coverage: float = 0.9,
                         confidence: float = 0.95, diverged: str = "zero", min_alive: float = 0.5,
                         aggregated: bool = True, title: str | None = None) -> matplotlib.figure.Figure:
    """fig:sac_mve_ivg_retrace (and fig:ddpg_all with DDPG rows): one row per method (default:
    CE-oracle, CE-NN, Retrace, AE-oracle, AE-NN of ``agent`` that are present); the first column
    (grey) is the IQM normalized return aggregated over envs with its ``confidence`` bootstrap
    CI against training progress; then one column per env with the IQM return and ``coverage``
    IPR over seeds against env steps. Curves end (x) where fewer than ``min_alive`` of the seeds
    are alive. Axes: rows x (1 + envs); lines per panel: one per H present."""
    rows, agent = _default_rows(table, rows, agent)
    if not rows:  # the budget's grid runs only the baseline: say so in the figure's place
        return unavailable("no expansion runs (H > 0) in this build: its budget runs only the baseline",
                           title or "learning curves")
    fam = ag.with_baseline(table, rows, baseline)
    envs = _order_envs(fam["env"].unique() if envs is None else [e for e in envs if e in set(fam["env"])])
    horizons = _horizons(fam, horizons)
    pal = horizon_palette(horizons)
    per_env = ag.env_curves(table, rows, coverage=coverage, baseline=baseline, diverged=diverged,
                            envs=envs, horizons=horizons)
    agg = (ag.aggregate_curves(table, rows, reps=reps, seed=seed, confidence=confidence, baseline=baseline,
                               diverged=diverged, envs=envs, horizons=horizons) if aggregated else None)
    ncols = len(envs) + int(aggregated)
    partial = False
    with plt.rc_context(_STYLE):
        fig, axes = plt.subplots(len(rows), ncols, squeeze=False, sharex="col", sharey="col",
                                 figsize=(2.25 * ncols + 0.4, 1.75 * len(rows) + 0.9), layout="constrained")
        for r, method in enumerate(rows):
            if aggregated:
                ax = axes[r, 0]
                ax.set_facecolor(AGG_FACE)
                ax.grid(color="white")
                ax.axhline(1.0, color="#777777", lw=0.7, ls=":", zorder=0, label="_baseline max")
                sub = agg[agg["method"] == method]
                for h in horizons:
                    d = sub[sub["horizon"] == h]
                    if len(d):
                        partial |= _partial(d)
                        _curve(ax, d["progress"], d["iqm"], d["lo"], d["hi"], d["alive"], pal[h], _h_label(h),
                               min_alive, lw=1.8 if h == 0 else 1.3, zorder=4 if h == 0 else 2,
                               ls="--" if _partial(d) else "-")
                n_env = int(sub["n_envs"].max()) if len(sub) else 0
                ax.set_ylabel(f"{method_label(method, agent=False)}\nIQM norm. return", fontweight="bold")
                ax.xaxis.set_major_formatter(ticker.FuncFormatter(lambda x, _: f"{x:.0f}%"))
                if r == 0:
                    ax.set_title(f"Aggregated ({n_env} env{'s' if n_env != 1 else ''})")
            for c, env in enumerate(envs):
                ax = axes[r, c + int(aggregated)]
                sub = per_env[(per_env["method"] == method) & (per_env["env"] == env)]
                if sub.empty or not (sub["horizon"] > 0).any():  # the baseline may still be drawn
                    _no_runs(ax, "no expansion runs here", y=0.92)
                for h in horizons:
                    d = sub[sub["horizon"] == h]
                    if len(d):
                        _curve(ax, d["step"], d["iqm"], d["lo"], d["hi"], d["alive"], pal[h], _h_label(h),
                               min_alive, lw=1.8 if h == 0 else 1.3, zorder=4 if h == 0 else 2)
                ax.xaxis.set_major_formatter(ticker.FuncFormatter(_steps_fmt))
                ax.xaxis.set_major_locator(ticker.MaxNLocator(4))
                if r == 0:
                    ax.set_title(env_label(env))
                if c == 0:
                    ax.set_ylabel("IQM return" if aggregated else
                                  f"{method_label(method, agent=False)}\nIQM return")
        if aggregated:
            axes[-1, 0].set_xlabel("training progress (% of budget)")
        for c in range(int(aggregated), ncols):
            axes[-1, c].set_xlabel("env steps")
        _legend(fig, horizons, agent, extra=[_PARTIAL_LINE] if partial else ())
    return _finish(fig, title)


def aggregated_learning_curves(table: pd.DataFrame, methods: Sequence[str] | None = None, *,
                               agent: str | None = None, horizons: Sequence[int] | None = None,
                               envs: Sequence[str] | None = None, baseline: ag.Selector = None, reps: int = 2000,
                               seed: int = 0, confidence: float = 0.95, diverged: str = "zero",
                               min_alive: float = 0.5, title: str | None = None) -> matplotlib.figure.Figure:
    """fig:ddpg_aggregated (and the aggregated column on its own): one panel per method, the IQM
    normalized return over (seed, env) pairs with its ``confidence`` stratified-bootstrap CI
    against training progress. Axes: one per method; lines: one per H present."""
    methods, agent = _default_rows(table, methods, agent)
    if not methods:  # the budget's grid runs only the baseline: say so in the figure's place
        return unavailable("no expansion runs (H > 0) in this build: its budget runs only the baseline",
                           title or "aggregated learning curves")
    agg = ag.aggregate_curves(table, methods, reps=reps, seed=seed, confidence=confidence, baseline=baseline,
                              diverged=diverged, envs=envs, horizons=horizons)
    horizons = _horizons(agg, horizons)
    pal = horizon_palette(horizons)
    partial = False
    with plt.rc_context(_STYLE):
        fig, axes = plt.subplots(1, len(methods), squeeze=False, sharey=True,
                                 figsize=(2.6 * len(methods) + 0.4, 2.6), layout="constrained")
        for ax, method in zip(axes[0], methods):
            ax.set_facecolor(AGG_FACE)
            ax.grid(color="white")
            ax.axhline(1.0, color="#777777", lw=0.7, ls=":", zorder=0, label="_baseline max")
            sub = agg[agg["method"] == method]
            for h in horizons:
                d = sub[sub["horizon"] == h]
                if len(d):
                    partial |= _partial(d)
                    _curve(ax, d["progress"], d["iqm"], d["lo"], d["hi"], d["alive"], pal[h], _h_label(h),
                           min_alive, lw=1.8 if h == 0 else 1.3, zorder=4 if h == 0 else 2,
                           ls="--" if _partial(d) else "-")
            n_env = int(sub["n_envs"].max()) if len(sub) else 0
            ax.set_title(f"{method_label(method)}  ({n_env} env{'s' if n_env != 1 else ''})")
            ax.set_xlabel("training progress (% of budget)")
            ax.xaxis.set_major_formatter(ticker.FuncFormatter(lambda x, _: f"{x:.0f}%"))
        axes[0, 0].set_ylabel(f"IQM normalized return\n({int(confidence * 100)}% CI)")
        _legend(fig, horizons, agent, extra=[_PARTIAL_LINE] if partial else ())
    return _finish(fig, title)


def discrete_aggregated(table: pd.DataFrame, methods: Sequence[str] = ("dqn-ce-oracle", "dqn-retrace"),
                        **kwargs) -> matplotlib.figure.Figure:
    """fig:discrete_aggregated: DQN-CE (oracle) and DQN-Retrace on MinAtar, IQM normalized
    return (by DQN at H = 0) aggregated over the games present, 95 % CI bands. Keyword
    arguments as :func:`aggregated_learning_curves`."""
    kwargs.setdefault("title", "DQN on MinAtar: IQM normalized return, aggregated")
    return aggregated_learning_curves(table, list(methods), agent="dqn", **kwargs)


# ----- final performance and learning speed -----------------------------------------------------
#: Where beside each point (the paper's statistic) the per-seed statistic with its interval is drawn.
_SCORE_OFFSET = 0.22
_SCORE_POINT = Line2D([], [], marker="D", ms=3, ls="-", lw=1.4, color="#555555", mfc="white",
                      label="per-seed statistic, 95% CI")


def _points_by_method(stats: pd.DataFrame, methods, horizons, ylabel, agent, title, *, ref=None,
                      above=None, ylim=None, never=None):
    pal = horizon_palette(horizons)
    partial = False
    with plt.rc_context(_STYLE):
        fig, axes = plt.subplots(1, len(methods), squeeze=False, sharey=True,
                                 figsize=(2.3 * len(methods) + 0.5, 2.5), layout="constrained")
        for ax, method in zip(axes[0], methods):
            sub = stats[stats["method"] == method].set_index("horizon")
            xs = np.arange(len(horizons))
            if above is not None:
                ax.axhspan(above, ylim[1], color="#f6e3e3", lw=0, zorder=0)
                if method == methods[0]:
                    ax.text(0.03, above + 1.5, "not reached within budget", transform=ax.get_yaxis_transform(),
                            va="bottom", fontsize=6.5, color="#a05050")
            if 0 in sub.index:
                b = sub.loc[0]
                ax.axhspan(b["score_lo"], b["score_hi"], color="#000000", alpha=0.07, lw=0, zorder=0)
                ax.axhline(b["estimate"], color="#000000", lw=0.8, ls="--", zorder=1, label="_baseline")
                ax.axhline(b["score"], color="#000000", lw=0.6, ls=":", zorder=1, label="_baseline score")
            elif ref is not None:
                ax.axhline(ref, color="#000000", lw=0.8, ls="--", zorder=1, label="_reference")
            have = [h for h in horizons if h in sub.index and not _partial(sub.loc[h])]  # comparable ones
            ax.plot([xs[horizons.index(h)] for h in have], [sub.loc[h, "estimate"] for h in have],
                    color="#bbbbbb", lw=0.8, zorder=1, label="_connector")
            for x, h in zip(xs, horizons):
                if h not in sub.index:
                    continue
                d = sub.loc[h]
                hollow = _partial(d)
                partial |= hollow
                ax.plot([x], [d["estimate"]], "o", ms=5 if h else 6, color=pal[h], label=_h_label(h), zorder=3,
                        mec=pal[h] if hollow else "white", mfc="white" if hollow else pal[h],
                        mew=1.2 if hollow else 0.6)
                ax.errorbar([x + _SCORE_OFFSET], [d["score"]], yerr=[[d["score"] - d["score_lo"]],
                                                                    [d["score_hi"] - d["score"]]],
                            fmt="D", ms=3, color=pal[h], ecolor=pal[h], elinewidth=1.4, capsize=0, zorder=3,
                            mfc="white", mec=pal[h], mew=1.0, label="_score")
            ax.set_xticks(xs, [str(h) for h in horizons])
            ax.set_xlim(-0.5, len(horizons) - 0.5)
            ax.set_xlabel("rollout horizon H")
            ax.set_title(method_label(method))
            ax.grid(axis="x", visible=False)
        if ylim is not None:
            axes[0, 0].set_ylim(*ylim)
        if never is not None:
            ticks = [t for t in (0, 25, 50, 75, 100) if t < never] + [never]
            axes[0, 0].set_yticks(ticks, [f"{t:g}" if t != never else "never" for t in ticks])
        axes[0, 0].set_ylabel(ylabel)
        _legend(fig, horizons, agent, extra=[*([_PARTIAL_POINT] if partial else ()), _SCORE_POINT])
    return _finish(fig, title)


def final_performance(table: pd.DataFrame, methods: Sequence[str] | None = None, *, agent: str | None = None,
                      horizons: Sequence[int] | None = None, envs: Sequence[str] | None = None,
                      baseline: ag.Selector = None, confidence: float = 0.95, diverged: str = "zero",
                      across: str = "mean", title: str | None = None) -> matplotlib.figure.Figure:
    """fig:aggregated_final_performance: per method (a panel) and H (a point), the paper's
    statistic, the max over training of the IQM normalized return, averaged over envs (a point
    estimate: no interval covers it); beside it (a hollow diamond) the end-of-training score of
    :func:`dimreturn.analysis.aggregate.final_performance` with its ``confidence`` interval. The
    dashed line is H = 0's max (1 by construction), the dotted line and grey band its score and
    interval. Axes: one per method; labelled lines: one per H."""
    methods, agent = _default_rows(table, methods, agent)
    stats = ag.final_performance(table, methods, confidence=confidence, baseline=baseline, diverged=diverged,
                                 across=across, envs=envs, horizons=horizons)
    horizons = _horizons(stats, horizons)
    return _finish(_points_by_method(stats, methods, horizons,
                                     f"max IQM normalized return ({across} over envs);\n◇ end-of-training score, "
                                     f"{int(confidence * 100)}% CI", agent, None, ref=1.0), title)


def learning_speed(table: pd.DataFrame, methods: Sequence[str] | None = None, *, agent: str | None = None,
                   horizons: Sequence[int] | None = None, envs: Sequence[str] | None = None,
                   baseline: ag.Selector = None, confidence: float = 0.95, diverged: str = "zero",
                   never_reached: float = ag.NEVER_REACHED, across: str = "mean",
                   budget: Mapping[str, int] | None = None, title: str | None = None) -> matplotlib.figure.Figure:
    """fig:aggregated_learning_speed: per method and H, env steps until the IQM return first
    reaches the baseline's best IQM, in % of the budget, averaged over envs (an env that never
    reaches it counts ``never_reached``; a point estimate); beside it (a hollow diamond) each
    seed's own first crossing, IQM over seeds, with its ``confidence`` interval
    (:func:`dimreturn.analysis.aggregate.learning_speed`'s ``score``); above 100 % (red band)
    means not reached. Axes: one per method; labelled lines: one per H."""
    methods, agent = _default_rows(table, methods, agent)
    stats = ag.learning_speed(table, methods, confidence=confidence, baseline=baseline, diverged=diverged,
                              never_reached=never_reached, across=across, envs=envs, horizons=horizons,
                              budget=budget)
    horizons = _horizons(stats, horizons)
    top = max(never_reached, float(np.nanmax(stats["score_hi"])) if len(stats) else 100.0) + 8
    return _finish(_points_by_method(stats, methods, horizons,
                                     f"steps to baseline max IQM\n(% of budget, {across} over envs; ◇ per seed)",
                                     agent, None, above=100.0, ylim=(0, top), never=never_reached), title)


# ----- gradients --------------------------------------------------------------------------------
_STAT_LABEL = {"std": "std", "mean": "|mean|", "abs_mean": "mean |g|"}


def gradient_stats(table: pd.DataFrame, kind: str = "actor", methods: Sequence[str] | None = None, *,
                   agent: str = "sac", envs: Sequence[str] | None = None, horizons: Sequence[int] | None = None,
                   stats: Sequence[str] = ("std", "mean"), clip: float | None = 1e2,
                   title: str | None = None) -> matplotlib.figure.Figure:
    """fig:critic_grads_all / fig:actor_grads_all (the DDPG ones with ``agent='ddpg'``): the
    ``kind`` ('critic' | 'actor') gradient's statistics over parameters (``<kind>_grad_<stat>``
    columns) along training; one row per (stat, method) -- default: std and mean of the oracle
    and the NN model -- one column per env, one line per H: the IQM over the seeds alive at each
    step (a dead seed has no gradient). Log y axes; the signed mean is drawn as ``|mean|`` (its
    order of magnitude, which is what the paper reads off). Values are clipped at ``clip`` (the
    paper: 1e2 in the appendix, 1e0 in fig:expansion_selected_grads) and the title says so.
    Axes: (stats x methods) x envs; lines per panel: one per H present."""
    if kind not in ("critic", "actor"):
        raise ValueError(f"kind = {kind!r}; allowed: critic, actor")
    if methods is None:
        methods = [m for m in (method_name(agent, kind, "oracle"), method_name(agent, kind, "ensemble"))
                   if m in ag.present_methods(table, agent)]
    clip_note = f" (values clipped at {clip:.0e})" if clip is not None else ""
    title = title if title is not None else f"{agent.upper()} {kind} gradients over parameters, IQM over seeds{clip_note}"
    if not methods:
        return unavailable(f"no {'critic' if kind == 'critic' else 'actor'}-expansion runs of {agent.upper()} "
                           f"in these records", title)
    cols = [f"{kind}_grad_{s}" for s in stats]
    missing = [c for c in cols if c not in table]
    if missing:
        raise ValueError(f"the table has no columns {missing}")
    fam = ag.with_baseline(table, methods)
    envs = _order_envs(fam["env"].unique() if envs is None else [e for e in envs if e in set(fam["env"])])
    horizons = _horizons(fam, horizons)
    pal = horizon_palette(horizons)
    curves = {c: ag.env_curves(table, methods, metric=c, diverged="drop", envs=envs, horizons=horizons)
              for c in cols}
    panel_rows = [(stat, col, m) for stat, col in zip(stats, cols) for m in methods]
    with plt.rc_context(_STYLE):
        fig, axes = plt.subplots(len(panel_rows), len(envs), squeeze=False, sharex="col", sharey="row",
                                 figsize=(2.3 * len(envs) + 0.7, 1.6 * len(panel_rows) + 1.0),
                                 layout="constrained")
        for r, (stat, col, method) in enumerate(panel_rows):
            df = curves[col]
            for c, env in enumerate(envs):
                ax = axes[r, c]
                sub = df[(df["env"] == env) & (df["method"] == method)]
                for h in horizons:
                    d = sub[(sub["horizon"] == h) & (sub["alive"] > 0)]
                    if d.empty:
                        continue
                    y = np.abs(d["iqm"].to_numpy(float))
                    if clip is not None:
                        y = np.minimum(y, clip)
                    ax.plot(d["step"], y, color=pal[h], lw=1.5 if h == 0 else 1.1, label=_h_label(h),
                            zorder=3 if h == 0 else 2)
                ax.set_yscale("log")
                if clip is not None:
                    ax.axhline(clip, color="#b04040", lw=0.6, ls=":", zorder=0, label="_clip")
                if sub.empty:
                    _no_runs(ax)
                ax.xaxis.set_major_formatter(ticker.FuncFormatter(_steps_fmt))
                ax.xaxis.set_major_locator(ticker.MaxNLocator(4))
                if r == 0:
                    ax.set_title(env_label(env))
                if c == 0:
                    ax.set_ylabel(f"{method_label(method, agent=False)}\n{kind} grad. {_STAT_LABEL.get(stat, stat)}",
                                  fontweight="bold")
                if r == len(panel_rows) - 1:
                    ax.set_xlabel("env steps")
        _legend(fig, horizons, agent)
    return _finish(fig, title)


def selected_gradients(table: pd.DataFrame, envs: Sequence[str] = ("cartpole_swingup", "halfcheetah"), *,
                       agent: str = "sac", horizons: Sequence[int] | None = None, clip: float | None = 1e0,
                       title: str | None = None) -> matplotlib.figure.Figure:
    """fig:expansion_selected_grads: (a) the critic-gradient std of CE and (b) the actor-gradient
    std of AE, one column per (env, model), one line per H, clipped at ``clip`` (1e0 in the
    paper). Axes: 2 x (envs x models present); lines per panel: one per H."""
    rows = ("critic", "actor")  # the expansion of each row, whose gradient it shows
    present = set(ag.present_methods(table, agent))
    envs = _order_envs([e for e in envs if e in set(table["env"])])
    models = [m for m in ("oracle", "ensemble") if any(method_name(agent, k, m) in present for k in rows)]
    cols = [(e, m) for e in envs for m in models]
    if not cols:
        raise ValueError("no CE/AE runs in the selected envs")
    horizons = _horizons(table, horizons)
    pal = horizon_palette(horizons)
    with plt.rc_context(_STYLE):
        fig, axes = plt.subplots(2, len(cols), squeeze=False, sharey="row",
                                 figsize=(2.4 * len(cols) + 0.6, 4.4), layout="constrained")
        for r, kind in enumerate(rows):
            for c, (env, model) in enumerate(cols):
                ax = axes[r, c]
                method = method_name(agent, kind, model)
                if method not in present:
                    _no_runs(ax)
                else:
                    df = ag.env_curves(table, [method], metric=f"{kind}_grad_std", diverged="drop", envs=[env],
                                       horizons=horizons)
                    for h in horizons:
                        d = df[(df["horizon"] == h) & (df["alive"] > 0)]
                        if len(d):
                            y = d["iqm"].to_numpy(float)
                            ax.plot(d["step"], np.minimum(y, clip) if clip else y, color=pal[h],
                                    lw=1.5 if h == 0 else 1.1, label=_h_label(h))
                ax.set_yscale("log")
                ax.xaxis.set_major_formatter(ticker.FuncFormatter(_steps_fmt))
                ax.xaxis.set_major_locator(ticker.MaxNLocator(4))
                ax.set_title(f"{env_label(env)} ({'oracle' if model == 'oracle' else 'NN'})")
                if c == 0:
                    ax.set_ylabel(f"({'ab'[r]}) {family_label(agent, kind)}\n{kind} gradient std",
                                  fontweight="bold")
                if r == 1:
                    ax.set_xlabel("env steps")
        _legend(fig, horizons, agent)
    clip_note = f" (clipped at {clip:.0e})" if clip else ""
    return _finish(fig, title if title is not None else f"Gradient standard deviation{clip_note}")


# ----- Q3: target distributions -----------------------------------------------------------------
def target_distribution(targets: pd.DataFrame, *, horizons: Sequence[int] | None = None,
                        envs: Sequence[str] | None = None, log_variance: bool = True,
                        title: str | None = None) -> matplotlib.figure.Figure:
    """fig:sac_h_target_wasserstein from a table with columns checkpoint, step, horizon,
    wasserstein, target_mean, target_var, return (and optionally env, one column each): rows
    (1) the return of the analysed run at each checkpoint, (2) the Wasserstein distance of the
    H-step target particles to the Monte Carlo return particles, (3) their mean, (4) their
    variance (log axis), against env steps; one line per H in rows 2-4."""
    need = {"checkpoint", "step", "horizon", "wasserstein", "target_mean", "target_var", "return"}
    if need - set(targets):
        raise ValueError(f"target table lacks columns {sorted(need - set(targets))}")
    t = targets.assign(env=targets["env"] if "env" in targets else "")
    env_list = _order_envs(t["env"].unique() if envs is None else envs)
    horizons = _horizons(t, horizons)
    pal = horizon_palette(horizons)
    spec = [("return", "return"), ("wasserstein", "Wasserstein dist.\nto MC return"),
            ("target_mean", "target mean"), ("target_var", "target variance")]
    with plt.rc_context(_STYLE):
        fig, axes = plt.subplots(4, len(env_list), squeeze=False, sharex="col",
                                 figsize=(max(3.2, 2.6 * len(env_list)) + 0.6, 6.6), layout="constrained")
        for c, env in enumerate(env_list):
            d = t[t["env"] == env].sort_values("step")
            ret = d.groupby("step")["return"].first()
            ax = axes[0, c]
            ax.plot(ret.index, ret.to_numpy(), color="#333333", marker="o", ms=2.5, lw=1.2, label="return")
            if env:
                ax.set_title(env_label(env))
            for r, (col, _) in enumerate(spec[1:], start=1):
                ax = axes[r, c]
                for h in horizons:
                    dh = d[d["horizon"] == h]
                    if len(dh):
                        ax.plot(dh["step"], dh[col], color=pal[h], lw=1.5 if h == 0 else 1.1, label=_h_label(h),
                                marker="o", ms=1.8, zorder=3 if h == 0 else 2)
                if col == "target_var" and log_variance:
                    ax.set_yscale("log")
            axes[-1, c].set_xlabel("env steps (checkpoint)")
            for r in range(4):
                axes[r, c].xaxis.set_major_formatter(ticker.FuncFormatter(_steps_fmt))
        for r, (_, lab) in enumerate(spec):
            axes[r, 0].set_ylabel(lab)
        _legend(fig, horizons, "sac")
    return _finish(fig, title)


_MODEL_STYLE = {"oracle": (OKABE_ITO[0], "o", "oracle"), "ensemble": (OKABE_ITO[1], "s", "learned model (NN)")}


def probe_targets(variance: pd.DataFrame, bias: pd.DataFrame, *, envs: Sequence[str] | None = None,
                  title: str | None = None) -> matplotlib.figure.Figure:
    """The Q4 probes (:func:`dimreturn.analysis.tidy.probe_runs` of ``target_var`` and
    ``target_bias``) against H: (1) the variance over particles of the CE target of ``Q(s, a)``
    and (2) its bias against Monte Carlo returns, one column per env, one line per model (the
    oracle; the ensemble fitted at the checkpoint); see :func:`_probe_panels`."""
    t = variance.merge(bias[["key", "seed", "step", "horizon", "method", "target_bias"]],
                       on=["key", "seed", "step", "horizon", "method"], how="outer") if len(variance) else variance
    return _probe_panels(t, [("target_var", "target variance\n(over particles)", True),
                             ("target_bias", "target bias\n(target − MC)", False)], envs,
                         title if title is not None else "CE targets at the checkpoints of plain SAC runs (probes)")


def probe_gradients(gradients: pd.DataFrame, *, envs: Sequence[str] | None = None,
                    title: str | None = None) -> matplotlib.figure.Figure:
    """The Q5 probe (:func:`dimreturn.analysis.tidy.probe_runs` of ``actor_grad_std``) against
    H: the std over policy parameters of actor expansion's gradient from the checkpoint's policy
    and critic, one column per env, one line per model; see :func:`_probe_panels`."""
    return _probe_panels(gradients, [("actor_grad_std", "actor-expansion\ngradient std", True)], envs,
                         title if title is not None else
                         "Actor-expansion gradients at the checkpoints of plain SAC runs (probes)")


def _probe_panels(t: pd.DataFrame, rows, envs, title) -> matplotlib.figure.Figure:
    """Probe columns against H: one row per ``(column, label, log axis)``, one column per env,
    one line per model. Each point: per seed, the mean over the probed checkpoints (and the
    replayed states or pairs); the line the mean over seeds, the band their range. H = 0 (no
    model) starts both lines."""
    if t.empty:
        return unavailable("no run of this build measured the probes (dimreturn.rl.probes)", title)
    t = t.assign(model=t["model"].where(t["horizon"] > 0, None))
    env_list = _order_envs(t["env"].unique() if envs is None else [e for e in envs if e in set(t["env"])])
    horizons = sorted(int(h) for h in t["horizon"].unique())
    overflowed = False
    with plt.rc_context(_STYLE):
        fig, axes = plt.subplots(len(rows), len(env_list), squeeze=False, sharex=True,
                                 figsize=(max(3.0, 2.6 * len(env_list)) + 0.6, 0.6 + 1.9 * len(rows)),
                                 layout="constrained")
        for c, env in enumerate(env_list):
            d = t[t["env"] == env]
            axes[0, c].set_title(env_label(env))
            for r, (col, label, log) in enumerate(rows):
                ax = axes[r, c]
                zero = d[d["horizon"] == 0].groupby("seed")[col].mean()  # [seed]
                for model, (colour, marker, name) in _MODEL_STYLE.items():
                    dm = d[d["model"] == model]
                    if dm.empty:
                        continue
                    line = dm.groupby(["horizon", "seed"])[col].mean().unstack("seed")  # [H, seed]
                    if len(zero):
                        line = pd.concat([zero.to_frame(0).T, line])
                    # A horizon where a seed's value overflowed (inf) is no point on the axis: a
                    # hollow triangle at the panel's top marks it, the line stops before it.
                    over = ~np.isfinite(line).all(axis=1) & line.notna().any(axis=1)
                    hs = line.index.to_numpy(int)
                    ax.plot(hs, line.mean(axis=1).where(~over), color=colour, marker=marker, ms=3, label=name)
                    ax.fill_between(hs, line.min(axis=1).where(~over), line.max(axis=1).where(~over),
                                    color=colour, alpha=0.18, lw=0)
                    if over.any():
                        ax.plot(hs[over.to_numpy()], np.full(int(over.sum()), 0.97), ls="none", marker="^", ms=5,
                                mfc="none", color=colour, transform=ax.get_xaxis_transform(), clip_on=False)
                        overflowed = True
                if log:
                    ax.set_yscale("log")
                else:
                    ax.axhline(0.0, color="#777777", lw=0.8, ls=":")
                ax.set_xscale("symlog", linthresh=1.0)
                ax.set_xticks(horizons)
                ax.xaxis.set_major_formatter(ticker.FuncFormatter(lambda x, _p: f"{x:g}"))
                ax.xaxis.set_minor_locator(ticker.NullLocator())
            axes[-1, c].set_xlabel("rollout horizon H")
        for r, (_, label, _) in enumerate(rows):
            axes[r, 0].set_ylabel(label)
        handles = [Line2D([], [], color=cl, marker=mk, ms=3, label=nm) for cl, mk, nm in _MODEL_STYLE.values()]
        if overflowed:
            handles.append(Line2D([], [], color="#555555", marker="^", mfc="none", ls="none", ms=5,
                                  label="overflowed (inf) in a seed"))
        fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), title="model of the expansion",
                   title_fontsize=8)
    return _finish(fig, title)


# ----- Q6: discount factor ----------------------------------------------------------------------
def discount_ablation(table: pd.DataFrame, method: str = "sac-ce-oracle", env: str = "inverted_pendulum", *,
                      gammas: Sequence[float] | None = None, horizons: Sequence[int] | None = None,
                      coverage: float = 0.9, diverged: str = "zero", min_alive: float = 0.5,
                      title: str | None = None) -> matplotlib.figure.Figure:
    """fig:different_discount: ``method`` on ``env`` for each discount factor (a panel), IQM
    return and ``coverage`` IPR over seeds per H against env steps; each gamma's H = 0 run is
    its own baseline. Axes: one per gamma; lines per panel: one per H."""
    t = table[table["env"] == env]
    gammas = sorted(t["gamma"].dropna().unique()) if gammas is None else list(gammas)
    if not gammas:
        raise ValueError(f"no runs on {env}")
    horizons = _horizons(ag.with_baseline(t, [method]), horizons)
    pal = horizon_palette(horizons)
    with plt.rc_context(_STYLE):
        fig, axes = plt.subplots(1, len(gammas), squeeze=False, sharey=True,
                                 figsize=(2.4 * len(gammas) + 0.5, 2.5), layout="constrained")
        for ax, g in zip(axes[0], gammas):
            sub = t[np.isclose(t["gamma"].astype(float), g)]
            if sub.empty:
                _no_runs(ax)
            else:
                df = ag.env_curves(sub, [method], coverage=coverage, diverged=diverged, horizons=horizons)
                for h in horizons:
                    d = df[df["horizon"] == h]
                    if len(d):
                        _curve(ax, d["step"], d["iqm"], d["lo"], d["hi"], d["alive"], pal[h], _h_label(h),
                               min_alive, lw=1.8 if h == 0 else 1.3, zorder=4 if h == 0 else 2)
            ax.set_title(f"γ = {g:g}")
            ax.set_xlabel("env steps")
            ax.xaxis.set_major_formatter(ticker.FuncFormatter(_steps_fmt))
            ax.xaxis.set_major_locator(ticker.MaxNLocator(4))
        axes[0, 0].set_ylabel(f"IQM return ({int(coverage * 100)}% IPR)")
        _legend(fig, horizons, parse_method(method)[0])
    return _finish(fig, title if title is not None else f"{method_label(method)} on {env_label(env)}: discount ablation")


# ----- Q2: compounding model error -------------------------------------------------------------
def compounding_error(table: pd.DataFrame, *, agent: str = "sac", envs: Sequence[str] | None = None,
                      pairs: Sequence[tuple[str, str]] | None = None, last_fraction: float = 0.5,
                      confidence: float = 0.95, title: str | None = None
                      ) -> matplotlib.figure.Figure:
    """Q2, model error next to its cost in return. Left: the learned model's multi-step
    prediction error (``compounding_error_h<k>`` columns) against rollout depth k, per env: the
    IQM (and 90 % IPR) over every ensemble run, seed and logged step in the last
    ``last_fraction`` of training. Right: the gap oracle minus NN in end-of-training score (as
    :func:`dimreturn.analysis.aggregate.final_performance_gap`) per H, for CE and AE, with the
    interval of the difference; 0 means the model's error costs nothing. Axes: 2; lines: envs (left), pairs
    (right)."""
    err_cols = sorted((c for c in table if re.fullmatch(r"compounding_error_h\d+", c)),
                      key=lambda c: int(c.rsplit("h", 1)[1]))
    ens = table[(table["model"] == "ensemble") & (table["agent"] == agent)]
    if not err_cols or ens.empty:
        return unavailable(f"no learned-model runs of {agent.upper()} in these records (their compounding_error_h<k> "
                           f"columns are what this figure draws)",
                           title if title is not None else f"{agent.upper()}: model error and its cost")
    envs = _order_envs(ens["env"].unique() if envs is None else envs)
    present = set(ag.present_methods(table, agent))
    pairs = ag.model_pairs(table, agent) if pairs is None else [p for p in pairs if set(p) <= present]
    env_colors = dict(zip(envs, OKABE_ITO))
    markers = {"CE": "o", "AE": "s", "Retrace": "^"}
    with plt.rc_context(_STYLE):
        fig, (ax_e, ax_g) = plt.subplots(1, 2, figsize=(7.6, 2.9), layout="constrained")
        depth = np.array([int(c.rsplit("h", 1)[1]) for c in err_cols])
        for env in envs:
            d = ens[ens["env"] == env]
            if d.empty:
                continue
            lo_step = d["step"].min() + (1 - last_fraction) * (d["step"].max() - d["step"].min())
            d = d[d["step"] >= lo_step]
            vals = [d[c].to_numpy(float) for c in err_cols]
            ok = [v[np.isfinite(v)] for v in vals]
            k = [i for i, v in enumerate(ok) if v.size]
            if not k:
                continue
            centre = [float(ag.iqm(ok[i], axis=0)) for i in k]
            band = np.array([np.percentile(ok[i], [5, 95]) for i in k])
            col = env_colors[env]
            ax_e.fill_between(np.log2(depth[k]), band[:, 0], band[:, 1], color=col, alpha=0.15, lw=0)
            ax_e.plot(np.log2(depth[k]), centre, marker="o", ms=3, color=col, label=env_label(env))
        ax_e.set_yscale("log")
        ax_e.set_xticks(np.log2(depth), [str(k) for k in depth])
        ax_e.set_xlabel("rollout depth k (model steps)")
        ax_e.set_ylabel("k-step prediction error\n(IQM, 90% IPR)")
        ax_e.set_title("Learned model: compounding error")
        ax_e.legend(loc="upper left", fontsize=7)
        ax_g.axhline(0.0, color="#000000", lw=0.8, ls="--", label="_zero")
        offsets = np.linspace(-0.12, 0.12, max(len(pairs), 1))
        all_h: list[int] = []
        for off, (oracle, ensemble) in zip(offsets, pairs):
            gap = ag.final_performance_gap(table, oracle, ensemble, confidence=confidence, envs=envs)
            if gap.empty:
                continue
            all_h = sorted(set(all_h) | set(gap["horizon"]))
            expansion = parse_method(oracle)[1]
            name = expansion_label(expansion)
            x = np.log2(gap["horizon"].to_numpy(float)) + off
            ax_g.errorbar(x, gap["estimate"], yerr=[gap["estimate"] - gap["lo"], gap["hi"] - gap["estimate"]],
                          fmt=markers.get(name, "o") + "-", ms=4, lw=1.0, capsize=0, elinewidth=1.4,
                          label=family_label(agent, expansion), color={"CE": OKABE_ITO[0], "AE": OKABE_ITO[5]}.get(name))
        if all_h:
            ax_g.set_xticks(np.log2(all_h), [str(h) for h in all_h])
        ax_g.set_xlabel("rollout horizon H")
        ax_g.set_ylabel("end-of-training score oracle − NN\n(norm. return, " + f"{int(confidence * 100)}% CI)")
        ax_g.set_title("Return gap of model accuracy")
        ax_g.legend(loc="best", fontsize=7)
        if not pairs:
            _no_runs(ax_g)
    return _finish(fig, title)


# ----- beyond the paper: how sure, at what cost ---------------------------------------------------
_COMPARISON_STYLE = {beyond.COMPARISONS[0]: ("H over H = 0", OKABE_ITO[0], "o", -0.1),
                     beyond.COMPARISONS[1]: ("H over the previous H", OKABE_ITO[5], "s", 0.1)}


def _method_panels(n: int, width: float = 2.3, height: float = 2.5):
    fig, axes = plt.subplots(1, max(n, 1), squeeze=False, sharey=True,
                             figsize=(width * max(n, 1) + 0.5, height), layout="constrained")
    if n == 0:
        _no_runs(axes[0, 0])
    return fig, axes[0]


def _log_axis(ax, values) -> None:
    """A log x axis over the positive ``values``, padded by a factor 1.3, ticks labelled with two
    significant digits; within less than a decade (no power of ten in view) the minor ticks are
    labelled too."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v) & (v > 0)]
    ax.set_xscale("log")
    fmt = ticker.FuncFormatter(lambda x, _: f"{x:.2g}")
    ax.xaxis.set_major_formatter(fmt)
    ax.xaxis.set_minor_formatter(ticker.NullFormatter())
    if v.size:
        lo, hi = v.min() / 1.3, v.max() * 1.3
        ax.set_xlim(lo, hi)
        if np.floor(np.log10(hi)) == np.floor(np.log10(lo)):
            ax.xaxis.set_minor_formatter(fmt)


def probability_of_improvement(table: pd.DataFrame, methods: Sequence[str] | None = None, *,
                               agent: str | None = None, envs: Sequence[str] | None = None,
                               baseline: ag.Selector = None, reps: int = 2000, seed: int = 0,
                               confidence: float = 0.95, diverged: str = "zero",
                               title: str | None = None) -> matplotlib.figure.Figure:
    """How sure is a gain (not in the paper): per method (a panel) and H > 0, rliable's
    probability of improvement of H over H = 0 and of H over the previous H of the grid, on
    the per-seed final normalized scores, averaged over envs, with its ``confidence``
    stratified-bootstrap CI (:func:`dimreturn.analysis.beyond.improvement_table`); 0.5 (dashed)
    is no difference. Axes: one per method; labelled containers: one per comparison present."""
    methods, agent = _default_rows(table, methods, agent)
    stats = beyond.improvement_table(table, methods, reps=reps, seed=seed, confidence=confidence,
                                     baseline=baseline, diverged=diverged, envs=envs)
    with plt.rc_context(_STYLE):
        fig, axes = _method_panels(len(methods))
        for ax, method in zip(axes, methods):
            ax.axhline(0.5, color="#000000", lw=0.8, ls="--", zorder=1, label="_no difference")
            sub = stats[stats["method"] == method]
            hs = sorted(int(h) for h in sub["horizon"].unique())
            if not hs:
                _no_runs(ax)
            for comparison, (_, colour, marker, offset) in _COMPARISON_STYLE.items():
                d = sub[sub["comparison"] == comparison]
                if d.empty:
                    continue
                y, lo, hi = (d[c].to_numpy(float) for c in ("estimate", "lo", "hi"))
                ax.errorbar([hs.index(h) + offset for h in d["horizon"]], y, yerr=[y - lo, hi - y], fmt=marker, ms=4.5,
                            color=colour, elinewidth=1.4, capsize=0, label=comparison, zorder=3, mec="white",
                            mew=0.6)
            ax.set_xticks(range(len(hs)), [str(h) for h in hs])
            ax.set_xlim(-0.5, max(len(hs), 1) - 0.5)
            ax.set_ylim(-0.03, 1.03)
            ax.set_xlabel("rollout horizon H")
            ax.set_title(method_label(method))
            ax.grid(axis="x", visible=False)
        axes[0].set_ylabel(f"probability of improvement\n({int(confidence * 100)}% CI)")
        handles = [Line2D([], [], color=c, marker=m, ls="", label=text) for text, c, m, _ in _COMPARISON_STYLE.values()]
        fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), handlelength=1.2)
    return _finish(fig, title)


def performance_profiles(table: pd.DataFrame, methods: Sequence[str] | None = None, *, agent: str | None = None,
                         horizons: Sequence[int] | None = None, envs: Sequence[str] | None = None,
                         taus: Sequence[float] | None = None, baseline: ag.Selector = None, reps: int = 2000,
                         seed: int = 0, confidence: float = 0.95, diverged: str = "zero",
                         title: str | None = None) -> matplotlib.figure.Figure:
    """Performance profiles (rliable; not in the paper): per method (a panel) and H (a line),
    the fraction of (seed, env) per-seed final normalized scores above tau, with its
    ``confidence`` stratified-bootstrap band (:func:`dimreturn.analysis.beyond.performance_profiles`);
    the dotted line is tau = 1, the baseline's best IQM. A curve to the right of another is
    better at every threshold. Axes: one per method; labelled lines: one per H."""
    methods, agent = _default_rows(table, methods, agent)
    prof = beyond.performance_profiles(table, methods, taus=taus, reps=reps, seed=seed, confidence=confidence,
                                       baseline=baseline, diverged=diverged, envs=envs, horizons=horizons)
    horizons = _horizons(prof, horizons)
    pal = horizon_palette(horizons)
    with plt.rc_context(_STYLE):
        fig, axes = _method_panels(len(methods))
        for ax, method in zip(axes, methods):
            ax.axvline(1.0, color="#777777", lw=0.7, ls=":", zorder=0, label="_baseline max")
            sub = prof[prof["method"] == method]
            if sub.empty:
                _no_runs(ax)
            for h in horizons:
                d = sub[sub["horizon"] == h]
                if len(d):
                    ax.fill_between(d["tau"], d["lo"], d["hi"], color=pal[h], alpha=0.15, lw=0,
                                    zorder=3 if h == 0 else 1)
                    ax.plot(d["tau"], d["fraction"], color=pal[h], lw=1.8 if h == 0 else 1.3, label=_h_label(h),
                            zorder=4 if h == 0 else 2)
            ax.set_ylim(-0.02, 1.02)
            ax.set_xlabel("normalized score τ")
            ax.set_title(method_label(method))
        axes[0].set_ylabel(f"fraction of runs with score > τ\n({int(confidence * 100)}% CI)")
        if horizons:
            _legend(fig, horizons, agent)
    return _finish(fig, title)


def cost_of_return(table: pd.DataFrame, timing: pd.DataFrame, methods: Sequence[str] | None = None, *,
                   agent: str | None = None, costs: Sequence[str] | None = None, envs: Sequence[str] | None = None,
                   baseline: ag.Selector = None, confidence: float = 0.95, diverged: str = "zero",
                   across: str = "mean", title: str | None = None) -> matplotlib.figure.Figure:
    """At what cost (not in the paper): per cost axis (a panel; default
    :func:`dimreturn.analysis.beyond.available_costs`: the measured run time per
    seed-transition, and the FLOPs of one update (:mod:`dimreturn.campaign.flops`) where ``timing`` has
    a ``flops_per_update`` column), each (method, H)'s end-of-training score (as
    ``final_performance``'s ``score``, with its ``confidence`` interval) against its cost
    (:func:`dimreturn.analysis.beyond.cost_table`) on a log axis. One line per method through its
    horizons in order, each point marked with its H; H = 0, the shared baseline, in black. The run-time panel names the machine(s) that
    measured the times. Axes: one per cost; labelled containers: H = 0 and one per method."""
    methods, agent = _default_rows(table, methods, agent)
    stats = beyond.cost_table(table, timing, methods, confidence=confidence, baseline=baseline, diverged=diverged,
                              across=across, envs=envs)
    costs = list(costs) if costs is not None else beyond.available_costs(timing)
    colours = dict(zip(methods, [c for c in OKABE_ITO if c != BASELINE_COLOR] * 2))
    devices = sorted({d for ds in stats["device"] for d in str(ds).split(", ") if d})
    with plt.rc_context(_STYLE):
        fig, axes = plt.subplots(1, len(costs), squeeze=False, sharey=True, figsize=(3.4 * len(costs) + 0.5, 2.9),
                                 layout="constrained")
        for ax, cost in zip(axes[0], costs):
            ax.axhline(1.0, color="#777777", lw=0.7, ls=":", zorder=0, label="_baseline max")
            d = stats[np.isfinite(stats[cost].to_numpy(float)) & (stats[cost].to_numpy(float) > 0)]
            _log_axis(ax, d[cost])
            if d.empty:
                _no_runs(ax)
            for method in methods:
                m = d[d["method"] == method].sort_values("horizon")
                e = m[m["horizon"] > 0]
                if e.empty:
                    continue
                ax.plot(m[cost], m["score"], color=colours[method], lw=0.9, alpha=0.7, zorder=1,
                        label="_connector")
                x, y, lo, hi = (e[c].to_numpy(float) for c in (cost, "score", "score_lo", "score_hi"))
                ax.errorbar(x, y, yerr=[y - lo, hi - y], fmt="o", ms=4, color=colours[method], elinewidth=1.2,
                            capsize=0, label=method_label(method, False), zorder=3, mec="white", mew=0.5)
                for r in e.itertuples():
                    ax.annotate(str(r.horizon), (getattr(r, cost), r.score), textcoords="offset points",
                                xytext=(3, 3), fontsize=6, color=colours[method])
            base = d[d["horizon"] == 0].head(1)
            if len(base):
                x, y, lo, hi = (base[c].to_numpy(float) for c in (cost, "score", "score_lo", "score_hi"))
                ax.errorbar(x, y, yerr=[y - lo, hi - y], fmt="*", ms=8, color=BASELINE_COLOR, elinewidth=1.2,
                            capsize=0, label=_h_label(0, agent), zorder=4)
            ax.set_xlabel(beyond.COSTS.get(cost, cost))
            ax.set_title(f"measured on {'; '.join(devices) or 'unknown machine'}" if cost == "seconds_per_transition"
                         else "counted on the update's jaxpr" if cost == "flops_per_update" else cost,
                         fontweight="normal")
        axes[0, 0].set_ylabel(f"end-of-training score\n(IQM, mean over envs, {int(confidence * 100)}% CI)")
        handles = [Line2D([], [], color=BASELINE_COLOR, marker="*", ms=8, ls="", label=_h_label(0, agent))] + [
            Line2D([], [], color=colours[m], marker="o", label=method_label(m, False)) for m in methods]
        fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), handlelength=1.6)
    return _finish(fig, title)


def retrace_identity(table: pd.DataFrame) -> matplotlib.figure.Figure:
    """Appendix A's identity: Retrace against the H-step target, one panel per data set of
    :func:`dimreturn.analysis.appendix_a.on_policy_identity`, one colour per H. On-policy points
    lie on the diagonal, uniform-behaviour points leave it."""
    data = list(dict.fromkeys(table["data"]))
    horizons = sorted(table["horizon"].unique())
    pal = horizon_palette(horizons)
    with plt.rc_context(_STYLE):
        fig, axes = plt.subplots(1, len(data), squeeze=False, figsize=(3.3 * len(data) + 0.4, 3.2),
                                 layout="constrained")
        for ax, name in zip(axes[0], data):
            d = table[table["data"] == name]
            lo = float(min(d["n_step"].min(), d["retrace"].min()))
            hi = float(max(d["n_step"].max(), d["retrace"].max()))
            ax.plot([lo, hi], [lo, hi], color="#777777", lw=0.8, ls="--", label="_diagonal")
            for h in horizons:
                dh = d[d["horizon"] == h]
                ax.scatter(dh["n_step"], dh["retrace"], s=6, color=pal[h], alpha=0.6, lw=0, label=f"H={h}")
            ax.set_title(name)
            ax.set_xlabel("H-step target $Q^H$ (eq. n_step_q)")
            ax.set_ylabel("Retrace target $Q^H_{RT}$")
        axes[0, -1].legend(loc="lower right", markerscale=2.5, fontsize=7)
    return fig
