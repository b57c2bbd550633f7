"""Sentences computed from the statistics, for the book's "what this run shows".

Every number a page states about its own run comes from here, so the prose stays true whatever
the run produced (a smoke run's noise, a quick run, the paper's grid). Each function takes the
table an :mod:`~dimreturn.analysis.aggregate` function returns and gives Markdown: one bullet
per method, and no claim the numbers do not support.
"""

from __future__ import annotations

import re
from typing import Sequence

import numpy as np
import pandas as pd

from dimreturn.analysis.labels import FAILS, HOLDS, UNSETTLED, ci, env_label, method_label, num  # noqa: F401


def _ci(row) -> str:
    return ci(row["lo"], row["hi"], row["estimate"])


def _bullets(lines: Sequence[str]) -> str:
    return "\n".join(f"- {line}" for line in lines)


def _complete(d: pd.DataFrame) -> tuple[pd.DataFrame, str]:
    """The rows of one method's table (indexed by H) that cover all of its envs, and a sentence
    naming the horizons left out because they do not (``aggregate``: "The same envs at every H")."""
    if "complete" not in d or d["complete"].astype(bool).all():
        return d, ""
    keep = d["complete"].astype(bool)
    part = d[~keep]
    text = (f" H={', '.join(str(int(h)) for h in part.index)} ran in only {int(part['n_envs'].min())} of its "
            f"{int(d['n_envs'].max())} envs: left out of this comparison (the per-env statements say what "
            f"{'they show' if len(part) > 1 else 'it shows'}).")
    return d[keep], text


def final_performance(stats: pd.DataFrame, agent: str = "sac") -> str:
    """fig:aggregated_final_performance in words: per method the best horizon by the paper's
    statistic (max over training of the IQM; a point estimate) and, for it, the end-of-training
    score with its interval and the interval of its difference from H = 0 (the test of "H gains
    over H = 0"); the step-to-step changes along H; over the horizons the method ran in all of
    its envs (the others are named, not compared)."""
    lines, above, n = [], [], 0  # n: the methods compared along H
    methods = [m for m in stats["method"].unique()]
    for method in methods:
        d, partial = _complete(stats[stats["method"] == method].sort_values("horizon").set_index("horizon"))
        exp = d[d.index > 0]
        if exp.empty:
            if partial:
                lines.append(f"**{method_label(method, agent=False)}**: no horizon ran in all of its envs.{partial}")
            continue
        n += 1
        best_h = int(exp["estimate"].idxmax())
        best = exp.loc[best_h]
        if 0 in d.index and np.isfinite(best["gain"]):
            where = ("above the baseline" if best["gain_lo"] > 0 else "below the baseline" if best["gain_hi"] < 0
                     else "not told apart from the baseline")
            versus = (f"; minus H=0's {num(d.loc[0, 'score'])}: {num(best['gain'])} "
                      f"({ci(best['gain_lo'], best['gain_hi'])}), {where}")
        else:
            versus = "; no baseline in the table"
        steps = [f"H={a}→{b}: {num(float(d.loc[b, 'estimate'] - d.loc[a, 'estimate']), signed=True)}"
                 for a, b in zip(d.index[:-1], d.index[1:])]
        lines.append(f"**{method_label(method, agent=False)}**: best at H={best_h} with {num(best['estimate'])}; its "
                     f"end-of-training score {num(best['score'])} ({ci(best['score_lo'], best['score_hi'])}){versus}. "
                     f"Longest horizon H={int(exp.index.max())}: "
                     f"{num(exp['estimate'].iloc[-1])}. Change per step of the grid: {', '.join(steps)}.{partial}")
        if (exp["gain_lo"] > 0).any():
            above.append(method_label(method, agent=False))
    head = (f"{len(above)} of {n} expansion method{'s' if n != 1 else ''} "
            f"{'has' if len(above) == 1 else 'have'} a horizon that gains over the {method_label(agent)} baseline: the 95 % "
            f"interval of the difference of end-of-training scores lies above 0"
            + (f" ({', '.join(above)})." if above else ".")
            + " The best H and the changes along H are the paper's statistic, the maximum over training of the IQM "
              "normalized return: a point estimate, which no interval over seeds covers; the end-of-training score "
              "(each seed's mean over the last 10 % of checkpoints, IQM over seeds, mean over envs) is the statistic "
              "with an interval, and it decides.")
    return head + "\n\n" + _bullets(lines)


def learning_speed(stats: pd.DataFrame, never: float = 125.0) -> str:
    """fig:aggregated_learning_speed in words: per method the fastest horizon and how many
    horizons never reach the baseline's best IQM within the budget, over the horizons the
    method ran in all of its envs."""
    lines = []
    for method in stats["method"].unique():
        d, partial = _complete(stats[stats["method"] == method].sort_values("horizon").set_index("horizon"))
        exp = d[d.index > 0]
        if exp.empty:
            continue
        fastest = int(exp["estimate"].idxmin())
        late = [int(h) for h, v in exp["estimate"].items() if v > 100.0]
        base = f"the baseline takes {num(d.loc[0, 'estimate'])} %" if 0 in d.index else "no baseline"
        label = method_label(method, agent=False)
        if len(late) == len(exp):
            lines.append(f"**{label}**: no horizon reaches the baseline's best IQM within the budget "
                         f"on average ({base}).{partial}")
            continue
        lines.append(f"**{label}**: fastest at H={fastest} with {num(exp.loc[fastest, 'estimate'])} % of the "
                     f"budget ({base}); "
                     + (f"H={', '.join(map(str, late))} on average not within the budget." if late
                        else "every horizon gets there within the budget on average.") + partial)
    return _bullets(lines)


def per_env_final(stats: pd.DataFrame) -> str:
    """Per-env final performance (``final_performance(..., per_env=True)``): per env and method
    the best horizon."""
    lines = []
    for (env, method), d in stats.groupby(["env", "method"], sort=False):
        exp = d[d["horizon"] > 0]
        if exp.empty:
            continue
        best = exp.loc[exp["final"].idxmax()]
        lines.append(f"{env_label(env)}, {method_label(method, agent=False)}: best at H={int(best['horizon'])} "
                     f"({num(best['final'])} of the baseline's best IQM)")
    return _bullets(lines)


def particle_counts(curves: pd.DataFrame) -> str:
    """The particles per target of the runs with more than one, per method and its horizons; or
    that the build has none (its budget leaves them out, the Budgets page says why)."""
    several = curves[(curves["particles"] > 1) & (curves["horizon"] > 0)]
    if several.empty:
        return ("This build has no runs with more than one particle per target: its budget leaves them "
                "out (the Budgets page says why), so only the H = 0 baseline is drawn.")
    parts = []
    for (method, n), d in several.groupby(["method", "particles"], sort=False):
        hs = ", ".join(str(h) for h in sorted(d["horizon"].unique()))
        parts.append(f"{int(n)} particles per target for {method_label(method, agent=False)} at H = {hs}")
    return "; ".join(parts) + "."


def particles_vs_single(single: pd.DataFrame, several: pd.DataFrame, gap: pd.DataFrame) -> str:
    """Final performance with one particle against several per target, per method and H > 0
    (``final_performance`` tables of each), and the interval of the difference of their
    end-of-training scores (:func:`dimreturn.analysis.aggregate.particle_gaps`)."""
    merged = single.merge(several, on=["method", "horizon"], suffixes=("_1", "_p"))
    merged = merged[merged["horizon"] > 0].merge(gap[["method", "horizon", "estimate", "lo", "hi"]],
                                                 on=["method", "horizon"])
    if merged.empty:
        return "No method and horizon was run both with one particle and with several."
    lines, better = [], 0
    for method, d in merged.groupby("method", sort=False):
        parts = []
        for _, r in d.sort_values("horizon").iterrows():
            parts.append(f"H={int(r['horizon'])}: {num(r['estimate_1'])} → {num(r['estimate_p'])}; end-of-training "
                         f"score {num(r['score_1'])} → {num(r['score_p'])}, difference {num(r['estimate'])} "
                         f"({ci(r['lo'], r['hi'])})")
            better += bool(r["lo"] > 0)
        lines.append(f"**{method_label(method, agent=False)}** (1 particle → several): {', '.join(parts)}")
    head = (f"In {better} of {len(merged)} (method, H) pairs the runs with particles score above those without: "
            f"the 95 % interval of the difference of end-of-training scores lies above 0 (the first numbers are the "
            f"paper's statistic, max over training of the IQM, a point estimate).")
    return head + "\n\n" + _bullets(lines)


def target_distributions(targets: pd.DataFrame) -> str:
    """fig:sac_h_target_wasserstein in words, per env: averaged over the checkpoints, how the
    Wasserstein distance, the mean and the variance of the H-step targets change with H."""
    lines = []
    for env, d in targets.groupby("env", sort=False):
        by_h = d.groupby("horizon")[["wasserstein", "target_mean", "target_var"]].mean().sort_index()
        hs = list(by_h.index)
        w = by_h["wasserstein"]
        trend = ("falls with every step of H" if w.is_monotonic_decreasing else
                 "rises with every step of H" if w.is_monotonic_increasing else "is not monotone in H")
        pos = by_h[by_h.index > 0]["target_var"]
        var_text = "no H > 0 in the analysis"
        if len(pos) >= 1:
            lo_h, hi_h = int(pos.index.min()), int(pos.index.max())
            ratio = pos.loc[hi_h] / pos.loc[lo_h] if pos.loc[lo_h] > 0 else np.nan
            var_text = (f"the targets' variance over particles goes from {num(pos.loc[lo_h])} at H={lo_h} to "
                        f"{num(pos.loc[hi_h])} at H={hi_h} (×{num(ratio)})")
        means = by_h["target_mean"]
        spread = (means.max() - means.min()) / max(abs(means.mean()), 1e-12)
        lines.append(f"{env_label(env) or 'the run'} ({d['checkpoint'].nunique()} checkpoints, H={', '.join(map(str, hs))}): "
                     f"the Wasserstein distance to the Monte Carlo returns {trend} "
                     f"({num(w.iloc[0])} at H={hs[0]}, {num(w.iloc[-1])} at H={hs[-1]}); the targets' mean "
                     f"varies by {num(100 * spread)} % of its size across H; {var_text}.")
    return _bullets(lines)


def gradients(curves: pd.DataFrame, kind: str, methods: Sequence[str]) -> str:
    """Per method and env: the largest IQM (over seeds) of the ``kind`` gradient std along
    training, per H, and its ratio between the longest horizon and H = 0. An env where the
    method has only the shared H = 0 baseline says nothing of the method and is left out."""
    from dimreturn.analysis import aggregate as ag

    lines = []
    col = f"{kind}_grad_std"
    for method in methods:
        df = ag.env_curves(curves, [method], metric=col, diverged="drop")
        for env, d in df.groupby("env", sort=False):
            peak = d.groupby("horizon")["iqm"].max().sort_index()
            peak = peak[np.isfinite(peak)]
            if peak.empty or peak.index.max() == 0:
                continue
            text = ", ".join(f"H={int(h)}: {num(v)}" for h, v in peak.items())
            ratio = ""
            if 0 in peak.index and peak.index.max() > 0 and peak.loc[0] > 0:
                ratio = f" (×{num(peak.iloc[-1] / peak.loc[0])} from H=0 to H={int(peak.index.max())})"
            lines.append(f"{method_label(method, agent=False)}, {env_label(env)}: peak {kind}-gradient std "
                         f"{text}{ratio}")
    return _bullets(lines) if lines else f"No {kind}-gradient statistics in these runs."


def gradient_summary(sac: pd.DataFrame, ddpg: pd.DataFrame) -> str:
    """:func:`gradients` of the critic under critic expansion and of the actor under actor
    expansion, for SAC and for DDPG: the gradients page's summary."""
    from dimreturn.analysis import aggregate as ag

    parts = []
    for name, table, agent in (("SAC", sac, "sac"), ("DDPG", ddpg, "ddpg")):
        for kind, expansion, short in (("critic", "critic", "CE"), ("actor", "actor", "AE")):
            methods = ag.present_methods(table, agent, expansion) if len(table) else []
            parts.append(f"**{name} {kind} ({short}).**\n\n" + gradients(table, kind, methods))
    return "\n\n".join(parts)


def discount(curves: pd.DataFrame, method: str, env: str = "inverted_pendulum") -> str:
    """Per discount factor: the final performance (normalized by that gamma's own H = 0 run) per
    H of ``method`` and the best H."""
    from dimreturn.analysis import aggregate as ag

    lines = []
    t = curves[curves["env"] == env]
    for gamma in sorted(t["gamma"].dropna().unique()):
        sub = t[np.isclose(t["gamma"].astype(float), gamma)]
        stats = ag.final_performance(sub, [method], per_env=True)
        stats = stats[stats["method"] == method].sort_values("horizon")
        if stats.empty:
            continue
        best = stats.loc[stats["final"].idxmax()]
        per_h = ", ".join(f"H={int(r['horizon'])}: {num(r['final'])}" for _, r in stats.iterrows())
        lines.append(f"γ = {gamma:g}: {per_h}; best at H={int(best['horizon'])}")
    return _bullets(lines)


def compounding_error(curves: pd.DataFrame, gaps: dict[str, pd.DataFrame], agent: str = "sac",
                      last_fraction: float = 0.5) -> str:
    """The learned model's k-step error over the last part of training, and the oracle-minus-NN
    final-performance gap per H with whether its CI includes 0."""
    from dimreturn.analysis import aggregate as ag

    cols = sorted((c for c in curves if re.fullmatch(r"compounding_error_h\d+", c)),
                  key=lambda c: int(c.rsplit("h", 1)[1]))
    lines = []
    ens = curves[(curves["model"] == "ensemble") & (curves["agent"] == agent)]
    for env, d in ens.groupby("env", sort=False):
        lo = d["step"].min() + (1 - last_fraction) * (d["step"].max() - d["step"].min())
        d = d[d["step"] >= lo]
        vals = {int(c.rsplit("h", 1)[1]): d[c].to_numpy(float) for c in cols}
        vals = {k: v[np.isfinite(v)] for k, v in vals.items()}
        vals = {k: float(ag.iqm(v, axis=0)) for k, v in vals.items() if v.size}
        if len(vals) >= 2:
            k0, k1 = min(vals), max(vals)
            lines.append(f"{env_label(env)}: the ensemble's {k0}-step error is {num(vals[k0])}, its {k1}-step "
                         f"error {num(vals[k1])} (×{num(vals[k1] / vals[k0]) if vals[k0] > 0 else 'n/a'}).")
        elif vals:
            (k0, v0), = vals.items()
            lines.append(f"{env_label(env)}: the ensemble's {k0}-step error is {num(v0)}; longer depths have "
                         f"no held-out measurement in these runs (episodes too short at this budget).")
    for name, gap in gaps.items():
        if gap.empty:
            continue
        zero = [int(r["horizon"]) for _, r in gap.iterrows() if r["lo"] <= 0 <= r["hi"]]
        parts = ", ".join(f"H={int(r['horizon'])}: {num(r['estimate'])} ({ci(r['lo'], r['hi'])})"
                          for _, r in gap.iterrows())
        lines.append(f"{name} oracle − NN end-of-training score: {parts}; the interval of the difference includes "
                     f"0 at {len(zero)} of {len(gap)} horizons.")
    return _bullets(lines) if lines else "No ensemble runs with compounding-error columns."


def identity(summary: pd.DataFrame, on_policy: str, off_policy: str) -> str:
    """The appendix-A check in words (``dimreturn.analysis.appendix_a.summary``)."""
    on = summary[summary["data"] == on_policy]
    off = summary[summary["data"] == off_policy]
    text = (f"On-policy, over {int(on['windows'].sum())} replayed windows (H = {', '.join(map(str, on['horizon']))}; "
            f"{int(on['with_termination'].sum())} of them hold a termination), the largest |Retrace − H-step| is "
            f"{num(on['max_abs_diff'].max())}, {num(on['max_rel_diff'].max())} of the targets' size: float32 "
            f"rounding; the traces' product c_H is {num(on['mean_trace_product'].min(), 7)} or more on average.")
    if len(off):
        text += (f" With the uniform warm-up policy as μ, c_H falls to {num(off['mean_trace_product'].min())} "
                 f"on average at H = {int(off.loc[off['mean_trace_product'].idxmin(), 'horizon'])} and the two targets "
                 f"differ by up to {num(off['max_abs_diff'].max())}: there the correction matters.")
    return text


def computation_times(table: pd.DataFrame) -> str:
    """tab:computation_times in words, from ``computation_time_table(..., formatted=False)``:
    per env group and method, the run time at each H > 0 as a multiple of the group's H = 0 run."""
    if table.empty or 0 not in table.columns:
        return "No H = 0 run to compare with."
    lines = []
    for idx, row in table.iterrows():
        idx = idx if isinstance(idx, tuple) else (idx,)
        group, method = idx[-2], idx[-1]
        base = row.get(0)
        if base is None or not np.isfinite(base) or base <= 0:
            continue
        parts = [f"H={h}: ×{num(row[h] / base, 2)}" for h in table.columns if h > 0 and np.isfinite(row[h])]
        if parts:
            lines.append(f"{group}, {method}: {', '.join(parts)}")
    return _bullets(lines) if lines else "No run with H > 0 to compare with."


def saturating_horizon(stats: pd.DataFrame) -> str:
    """Where the return stops (:func:`dimreturn.analysis.beyond.saturating_horizon`) in words: per
    method, the saturating H in each env (and aggregated over envs), and where the paper's claim
    holds in this run and where it does not."""
    from dimreturn.analysis import beyond

    if stats.empty:
        return "No expansion run (H > 0) to find a saturating horizon in."
    confidence = stats.attrs.get("confidence", 0.95)
    lines = []
    for method, d in stats.groupby("method", sort=False):
        parts = []
        for r in d.itertuples():
            place = "aggregated over envs" if r.env == beyond.ALL_ENVS else env_label(r.env)
            text = f"{place}: H={r.saturating} ({num(r.saturating_score)}"
            text += (f"; best H={r.best}: {num(r.best_score)}, {ci(r.best_lo, r.best_hi)})"
                     if r.best != r.saturating else f", the best; {ci(r.best_lo, r.best_hi)})")
            if r.degrades:
                text += (f", H={r.longest} below the best ({num(r.longest_score)}; difference "
                         f"{ci(r.longest_lo, r.longest_hi)})")
            parts.append(f"{text} — {r.verdict}")
        lines.append(f"**{method_label(method, agent=False)}** (paper: {d['claim'].iloc[0]}; H = "
                     f"{d['horizons'].iloc[0]}): " + "; ".join(parts) + ".")
    per_env = stats[stats["env"] != beyond.ALL_ENVS]
    count = per_env["verdict"].value_counts()
    head = (f"The saturating horizon is the smallest H that the best H does not beat: the "
            f"{int(confidence * 100)} % interval of the difference of their end-of-training scores (IQM over seeds, "
            f"mean over envs; the numbers in brackets) reaches 0 (H = 0 counts: then no horizon is told apart from the "
            f"baseline). Against the paper's claim, per env it holds in {count.get(HOLDS, 0)} of "
            f"{len(per_env)} (env, method) pairs, does not hold in {count.get(FAILS, 0)}"
            f" and is not settled in {count.get(UNSETTLED, 0)}.")
    disagree = [f"{method_label(r.method, agent=False)} on {env_label(r.env)} (H={r.saturating})"
                for r in per_env.itertuples() if r.verdict == FAILS]
    if disagree:
        head += " It does not hold for " + ", ".join(disagree) + "."
    short = stats[stats["verdict"] == UNSETTLED]
    if len(short):
        head += (f" Not settled: the return still rises at the grid's longest H "
                 f"({', '.join(map(str, sorted(set(short['longest']))))}), not beyond H = {beyond.PAPER_PEAK}, so "
                 f"this grid cannot show where it stops.")
    return head + "\n\n" + _bullets(lines)
