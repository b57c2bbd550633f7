"""The paper's findings, each checked against this run's data with its confidence intervals.

Every page of the book ends its "What this run shows" with the verdict on the claims of the
paper that its data can test: a :class:`Finding` holds the claim (in the paper's words, with
where it stands), the verdict and the computed evidence. A verdict is one of

- ``holds``: the data support the claim beyond the interval's width;
- ``does not hold``: the data contradict it beyond the interval's width;
- ``not settled``: the interval is too wide (few seeds, envs or steps) to tell, or the grid is too
  short; the finding then says what would settle it (:attr:`Finding.settle`): the seeds per run at
  which the measured between-seed spread would put the interval clear of the margin
  (:func:`dimreturn.analysis.intervals.seeds_needed`), or the horizons the grid lacks;
- ``not measured``: no run of this build tests it (say which runs would).

A comparison of two runs is decided by the 95 % interval of their *difference*
(:func:`dimreturn.analysis.intervals.difference`, Yuen's trimmed t-interval over seeds of the
end-of-training scores), never by whether two separate intervals overlap. The checks are
deliberately simple and stated in each function's docstring, so that a reader can redo them from
the tables the page shows. Where the paper's wording is qualitative ("only marginally"), the
margin is a parameter (:data:`MARGIN`, 10 % of the baseline's best return) and the sentence names
it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from dimreturn.analysis import aggregate as ag
from dimreturn.analysis import intervals as iv
from dimreturn.analysis.labels import (FAILS, HOLDS, UNMEASURED, UNSETTLED, VERDICTS,  # noqa: F401  (re-exported)
                                      ci, env_label, expansion_label, family_label, method_label, num)
from dimreturn.config import method_name, parse_method

#: What "only marginally" and "matches" allow, in normalized return (the baseline's best IQM is 1).
MARGIN = 0.1
#: The shortest horizon at which the paper sees actor-expansion gradients grow (HalfCheetah, oracle).
LONG_HORIZON = 3
#: float32's largest value: where a gradient std overflowed (inf), the lower bound it counts at.
FLOAT32_MAX = float(np.finfo(np.float32).max)
#: The horizon the paper's claim puts the saturation at (:data:`dimreturn.analysis.beyond.PAPER_PEAK`).
PAPER_PEAK = 5


@dataclass(frozen=True)
class Finding:
    """One claim of the paper and what this run says of it. A ``not settled`` finding says what
    would settle it: ``settle`` in words, ``seeds`` the seeds per run that the measured spread
    implies (None where more seeds would not do it, e.g. a grid too short), ``seeds_now`` the
    seeds per run it rests on."""

    claim: str
    verdict: str
    evidence: str
    settle: str = ""
    seeds: int | None = None
    seeds_now: int | None = None
    envs: tuple[str, ...] = ()  # the envs whose runs the verdict rests on

    def __post_init__(self):
        if self.verdict not in VERDICTS:
            raise ValueError(f"verdict {self.verdict!r}: allowed are {', '.join(VERDICTS)}")

    def markdown(self) -> str:
        text = f"**The paper:** {self.claim} **This run:** {self.verdict}. {self.evidence}"
        if self.envs:
            text += f" *Envs:* {', '.join(env_label(e) for e in self.envs)}."
        return text + (f" *What would settle it:* {self.settle}" if self.verdict == UNSETTLED and self.settle else "")


def _envs(values) -> tuple[str, ...]:
    """The env names of ``values`` (names, or tuples of names), in order, once each, 'all' left out."""
    out: dict[str, None] = {}
    for v in values:
        for e in (v if isinstance(v, (tuple, list)) else (v,)):
            if e != "all":
                out[e] = None
    return tuple(out)


def _ci(estimate: float, lo: float, hi: float) -> str:
    return ci(lo, hi, estimate)


def _seeds(spread: float, components: float, estimate: float, bounds: Sequence[float], n_now: int,
           what: str = "seeds per run") -> tuple[int | None, str]:
    """(seeds per run, sentence): how many the measured spread implies for the interval to clear
    every one of ``bounds`` (:func:`dimreturn.analysis.intervals.seeds_needed`), the estimate and
    spread staying as measured."""
    distance = min(abs(estimate - b) for b in bounds)
    n = iv.seeds_needed(spread, components, distance)
    if n is None:
        far = distance > 0 and np.isfinite(spread)
        return None, (f"more than {iv.MOST_SEEDS} {what} (now {n_now})" if far else
                      f"no number of {what}: the estimate sits on the bound")
    return n, f"about {n} {what} (now {n_now})"


def _settled_by(parts: Sequence[tuple[str, int | None, str]]) -> tuple[int | None, str]:
    """One (seeds, sentence) from the unsettled parts' (label, seeds, sentence): the most seeds
    any of them needs, and each part's sentence."""
    if not parts:
        return None, ""
    known = [n for _, n, _ in parts if n is not None]
    text = "; ".join(f"{label}: {sentence}" if label else sentence for label, _, sentence in parts)
    return (max(known) if known and len(known) == len(parts) else None), text + "."


def _combine(verdicts) -> str:
    """One verdict from several (envs, horizons, discounts): all the same, or ``not settled``
    unless one contradicts the claim outright."""
    verdicts = list(verdicts)
    if not verdicts:
        return UNMEASURED
    if all(v == verdicts[0] for v in verdicts):
        return verdicts[0]
    return FAILS if FAILS in verdicts else UNSETTLED


# ----- where the return stops (F1; DDPG; DQN; each discount) -----------------------------------
def stops_with_horizon(saturation: pd.DataFrame, method: str, claim: str) -> Finding:
    """The return stops growing with H as the paper says, from the saturating-horizon table of
    :func:`dimreturn.analysis.beyond.saturating_horizon` (its per-row verdict against the paper's
    claim: critic expansion and Retrace stop by about H = 5, actor expansion earlier or worse,
    DQN no gain). The verdict is the aggregated row's (``env = 'all'``) where the table has one
    over the method's whole grid, else the envs' combined: an aggregate over the horizons every
    env ran misses those only some ran, which the per-env rows still test."""
    rows = saturation[saturation["method"] == method]
    label = method_label(method)
    if rows.empty:
        return Finding(claim, UNMEASURED, f"No {label} run with H > 0 in this build.")
    overall = rows[rows["env"] == "all"]
    per_env = rows[rows["env"] != "all"]
    grid = sorted({int(h) for hs in per_env["horizons"] for h in hs.split(", ")})
    whole = len(overall) and overall["horizons"].iloc[0] == ", ".join(map(str, grid))
    verdict = overall["verdict"].iloc[0] if whole else _combine(per_env["verdict"])
    parts = []
    for r in rows.itertuples():
        place = "over all envs" if r.env == "all" else env_label(r.env)
        parts.append(f"{place}: saturating H = {r.saturating} of H = {r.horizons}, best H = {r.best} at "
                     f"{_ci(r.best_score, r.best_lo, r.best_hi)} in end-of-training score (the paper's "
                     f"statistic: {num(r.best_estimate)})" + (", longest H below the best (interval of the "
                                                              "difference below 0)" if r.degrades else ""))
    why = (f" The aggregate covers only the horizons every env ran (H = {overall['horizons'].iloc[0]}), so the "
           f"verdict combines the envs'." if len(overall) and not whole else "")
    short = sorted({env_label(r.env) if r.env != "all" else "over all envs" for r in rows.itertuples()
                    if r.verdict == UNSETTLED})
    settle = (f"not more seeds but a longer grid: the return still rises at the longest H ({', '.join(short)}), "
              f"so only horizons past H = {PAPER_PEAK} can show where it stops." if short else "")
    seeds_now = int(rows["n_seeds"].min()) if "n_seeds" in rows else None
    return Finding(claim, verdict, f"{label} — " + "; ".join(parts) + "." + why, settle, None, seeds_now,
                   _envs(per_env["env"]))


# ----- F2: oracle against ensemble at equal H; F3: Retrace against CE (NN) ------------------------
def _gap_verdicts(gap: pd.DataFrame, holds, fails, bounds: Sequence[float]):
    """Per H of a :func:`~dimreturn.analysis.aggregate.final_performance_gap` table: its verdict,
    its sentence, and for the unsettled ones what would settle them."""
    verdicts, parts, unsettled = [], [], []
    for r in gap.itertuples():
        v = HOLDS if holds(r) else FAILS if fails(r) else UNSETTLED
        verdicts.append(v)
        parts.append(f"H = {int(r.horizon)}: {_ci(r.estimate, r.lo, r.hi)} (the paper's statistic: {num(r.paper)})")
        if v == UNSETTLED:
            unsettled.append((f"H = {int(r.horizon)}",
                              *_seeds(r.spread, r.components, r.estimate, bounds, int(r.n_seeds))))
    return verdicts, "; ".join(parts), unsettled


_GAP_HOW = ("in end-of-training score (each seed's mean normalized return over the last 10 % of checkpoints, "
            "IQM over seeds, mean over envs), with the 95 % interval of the difference, against a margin of")


def model_accuracy(gap: pd.DataFrame, kind: str = "CE", margin: float = MARGIN) -> Finding:
    """F2, the diminishing return of model accuracy: at equal H the oracle beats the learned
    ensemble only marginally. From :func:`dimreturn.analysis.aggregate.final_performance_gap`
    (oracle minus ensemble, the interval of the difference of end-of-training scores): ``holds``
    when at every H the difference's upper bound is at most ``margin``, ``does not hold`` when at
    some H its lower bound exceeds ``margin``, else ``not settled``."""
    claim = (f"at equal horizon, {kind} with the oracle beats {kind} with the learned ensemble only "
             f"marginally (section 4, fig:sac_mve_ivg_retrace).")
    if gap.empty:
        return Finding(claim, UNMEASURED, f"No H at which both {kind} (oracle) and {kind} (NN) ran.")
    verdicts, text, unsettled = _gap_verdicts(gap, lambda r: r.hi <= margin, lambda r: r.lo > margin, [margin])
    seeds, settle = _settled_by(unsettled)
    return Finding(claim, _combine(verdicts), f"Oracle minus NN, {_GAP_HOW} {num(margin)}: {text}.", settle, seeds,
                   int(gap["n_seeds"].min()), _envs(gap.get("envs", ())))


def retrace_matches_model(gap: pd.DataFrame, seconds: Mapping[int, tuple[float, float]] | None = None,
                          margin: float = MARGIN, flops: Mapping[int, tuple[float, float]] | None = None) -> Finding:
    """F3: model-free Retrace matches critic expansion with the learned model, at a fraction of
    its compute. ``gap`` is Retrace minus CE (NN) (:func:`~dimreturn.analysis.aggregate.final_performance_gap`
    with Retrace first): ``holds`` when at every H the difference's lower bound is at least
    ``-margin`` (Retrace at most marginally worse), ``does not hold`` when at some H its upper
    bound is below ``-margin``, else ``not settled``. ``seconds``: H -> (Retrace, CE (NN))
    measured seconds per seed-transition, ``flops``: H -> (Retrace, CE (NN)) FLOPs of one update;
    each stated as the cost ratio."""
    claim = ("model-free Retrace performs comparably to critic expansion with a learned model, at a "
             "fraction of its compute (section 4, tab:computation_times).")
    if gap.empty:
        return Finding(claim, UNMEASURED, "No H at which both Retrace and CE (NN) ran.")
    verdicts, text, unsettled = _gap_verdicts(gap, lambda r: r.lo >= -margin, lambda r: r.hi < -margin, [-margin])
    cost = ""
    for what, pairs in (("Time per seed-transition", seconds), ("FLOPs per update", flops)):
        ratios = [f"×{num(ce / rt)} at H = {h}" for h, (rt, ce) in sorted((pairs or {}).items()) if rt > 0]
        if ratios:
            cost += f" {what}, CE (NN) over Retrace: " + ", ".join(ratios) + "."
    seeds, settle = _settled_by(unsettled)
    return Finding(claim, _combine(verdicts), f"Retrace minus CE (NN), {_GAP_HOW} {num(margin)}: {text}.{cost}",
                   settle, seeds, int(gap["n_seeds"].min()), _envs(gap.get("envs", ())))


# ----- growth with H: the interval of a ratio ------------------------------------------------------
def _grows(interval: iv.Interval) -> str:
    return HOLDS if interval.lo > 1 else FAILS if interval.hi < 1 else UNSETTLED


def _ratio_settle(interval: iv.Interval, n_now: int, what: str) -> tuple[int | None, str]:
    """What would put a ratio's interval clear of 1: the difference of logs clear of 0."""
    return _seeds(interval.spread, interval.components, float(np.log(interval.estimate)), [0.0], n_now, what)


def target_variance_grows(targets: pd.DataFrame) -> Finding:
    """F4, first half: the variance of the H-step targets (over particles) grows with H
    (fig:sac_h_target_wasserstein). Per env: at each checkpoint the variance at the longest H
    over that at the shortest H > 0 (the H = 0 target is the critic's Q(s, a) itself, which has
    no particles to vary over); the ratio's IQM over checkpoints on the log scale, exponentiated,
    with Yuen's interval over checkpoints (:func:`dimreturn.analysis.intervals.iqm_interval` of
    the log ratios; the checkpoints of one seed's run, so it speaks of that run); ``holds`` when
    the interval lies above 1."""
    claim = "the variance of the Q-function targets grows with the horizon (Q2, fig:sac_h_target_wasserstein)."
    expanded = targets[targets["horizon"] > 0] if len(targets) else targets
    if expanded.empty or expanded["horizon"].nunique() < 2:
        return Finding(claim, UNMEASURED, "No target analysis with two horizons H > 0 or more in this build.")
    verdicts, parts, unsettled = [], [], []
    for env, d in (expanded.groupby("env", sort=False) if "env" in expanded else [(None, expanded)]):
        wide = d.pivot_table(index="checkpoint", columns="horizon", values="target_var").dropna()
        h0, h1 = int(wide.columns.min()), int(wide.columns.max())
        ratio = (wide[h1] / wide[h0]).to_numpy(float)
        ratio = ratio[np.isfinite(ratio) & (ratio > 0)]
        interval = iv.iqm_interval(np.log(ratio)).exp()
        verdicts.append(_grows(interval))
        place = env_label(env) if env else "the run"
        parts.append(f"{place}: variance at H = {h1} over H = {h0}, IQM over {ratio.size} checkpoints (log scale) "
                     f"×{_ci(interval.estimate, interval.lo, interval.hi)}")
        if verdicts[-1] == UNSETTLED:
            unsettled.append((place, *_ratio_settle(interval, ratio.size, "checkpoints")))
    _, settle = _settled_by(unsettled)
    envs = _envs(expanded["env"]) if "env" in expanded else ()
    return Finding(claim, _combine(verdicts), "; ".join(parts) + ".", settle, envs=envs)


def gradients_grow(curves: pd.DataFrame, method: str, kind: str = "actor", *, claim: str | None = None) -> Finding:
    """F5: actor-expansion gradients' standard deviation grows with H (fig:expansion_selected_grads).
    Per env: each seed's peak over training of the ``kind`` gradient std; the ratio at the longest
    H over H = 0 of their IQMs over seeds on the log scale (with 2 or 3 seeds, of their geometric
    means), with the interval of :func:`dimreturn.analysis.intervals.log_ratio`; ``holds`` when
    it lies above 1. A grid whose longest H is below :data:`LONG_HORIZON` is ``not settled``
    whatever the ratio: the paper sees the growth from H = 3 on."""
    claim = claim or (f"the {kind} gradients' standard deviation grows with the horizon for "
                      f"{method_label(method, agent=False)} (section 5, fig:expansion_selected_grads).")
    col = f"{kind}_grad_std"
    fam = ag.with_baseline(curves, [method]) if len(curves) else curves
    if fam.empty or col not in fam or fam.loc[fam["horizon"] > 0, col].notna().sum() == 0:
        return Finding(claim, UNMEASURED, f"No {method_label(method)} run with {kind}-gradient statistics here.")
    verdicts, parts, unsettled, envs = [], [], [], []
    for env, d in fam.groupby("env", sort=False):
        peaks = d.groupby(["horizon", "seed"])[col].max().dropna()
        hs = sorted(peaks.index.get_level_values("horizon").unique())
        if len(hs) < 2:
            continue
        envs.append(env)
        h0, h1 = hs[0], hs[-1]
        x, y = peaks.loc[h1].to_numpy(float), peaks.loc[h0].to_numpy(float)
        if (x <= 0).any() or (y <= 0).any():  # a seed that measured no gradient: no ratio on the log scale
            verdicts.append(UNSETTLED)
            parts.append(f"{env_label(env)}: a seed's peak {kind}-gradient std is 0 at H = {h0 if (y <= 0).any() else h1}, "
                         "so the ratio is undefined")
            unsettled.append((env_label(env), None, f"runs whose every seed measures a {kind} gradient"))
            continue
        if not np.isfinite(y).all():  # the baseline itself overflowed: no ratio says anything
            verdicts.append(UNSETTLED)
            parts.append(f"{env_label(env)}: a seed's peak {kind}-gradient std overflows (inf) at H = {h0} already")
            unsettled.append((env_label(env), None, f"runs whose {kind} gradient stays finite at H = {h0}"))
            continue
        # A peak that overflowed float32 (inf: the explosion the claim is about) counts at float32's
        # largest value, a lower bound of the std it stands for, so the interval is one of a lower bound.
        over = int((~np.isfinite(x)).sum())
        interval = iv.log_ratio(np.where(np.isfinite(x), x, FLOAT32_MAX), y)
        short = h1 < LONG_HORIZON
        verdict = _grows(interval)  # with an overflow only "holds" is told: the interval is of a lower bound
        verdicts.append(UNSETTLED if short or (over and verdict != HOLDS) else verdict)
        overflow = (f"; {over} of {x.size} seeds overflow (inf) at H = {h1} and count at float32's largest value "
                    f"({FLOAT32_MAX:.1e}), so this is a lower bound" if over else "")
        parts.append(f"{env_label(env)}: peak {kind}-gradient std at H = {h1} over H = {h0} "
                     f"(IQM over seeds, log scale) ×{_ci(interval.estimate, interval.lo, interval.hi)}{overflow}"
                     + (f" (H = {h1} is shorter than the H = {LONG_HORIZON} the claim needs)" if short else ""))
        if short:
            unsettled.append((env_label(env), None, f"a run at H = {LONG_HORIZON} or longer"))
        elif verdicts[-1] == UNSETTLED:
            unsettled.append((env_label(env), *_ratio_settle(interval, min(x.size, y.size), "seeds per run")))
    if not parts:
        return Finding(claim, UNMEASURED, f"{method_label(method)} ran at one horizon only.")
    seeds, settle = _settled_by(unsettled)
    return Finding(claim, _combine(verdicts), "; ".join(parts) + ".", settle, seeds,
                   int(fam.groupby(["env", "horizon"])["seed"].nunique().min()), tuple(envs))


# ----- several verdicts as one ------------------------------------------------------------------
def all_of(claim: str, findings: Mapping[str, Finding]) -> Finding:
    """One claim tested several times (each discount, each agent): the combined verdict, with
    each part's evidence under its name."""
    present = {k: f for k, f in findings.items() if f.verdict != UNMEASURED}
    if not present:
        return Finding(claim, UNMEASURED, " ".join(dict.fromkeys(f.evidence for f in findings.values())))
    evidence = " ".join(f"*{name}* ({f.verdict}): {f.evidence}" for name, f in present.items())
    unsettled = [(name, f.seeds, f.settle.rstrip(".")) for name, f in present.items() if f.verdict == UNSETTLED]
    seeds, settle = _settled_by(unsettled)
    now = [f.seeds_now for f in present.values() if f.seeds_now is not None]
    return Finding(claim, _combine(f.verdict for f in present.values()), evidence, settle, seeds,
                   min(now) if now else None, _envs(f.envs for f in present.values()))


def summary(findings: Mapping[str, Finding]) -> str:
    """A Markdown list of the findings, one bullet each."""
    return "\n".join(f"- **{name}.** {f.markdown()}" for name, f in findings.items())


# ----- the findings of each page ------------------------------------------------------------------
#: The paper's claims, in its words where it has them (section 3 unless said otherwise).
CLAIMS = {
    "ce": "critic expansion gains a little from longer horizons and stops by about H = 5, even with the "
          "oracle (diminishing return of rollout horizon; fig:aggregated_final_performance).",
    "retrace": "Retrace, like critic expansion, stops gaining by about H = 5.",
    "ae": "actor expansion gains nothing beyond short horizons and degrades for long ones, with the oracle too.",
    "dqn": "DQN does not benefit from value expansion, even with oracle dynamics (fig:discrete_aggregated).",
    "ddpg": "DDPG, whose deterministic policy and simulator add no target variance, shows the same diminishing "
            "return of horizon (Q3, fig:ddpg_aggregated).",
    "discount": "the diminishing return appears whatever the discount factor (Q6, fig:different_discount).",
    "ae_gradients": "under actor expansion the actor gradients' standard deviation grows with the horizon and "
                    "explodes for long ones (section 5, fig:expansion_selected_grads).",
}


def _costs(timing: pd.DataFrame | None, fast: str, slow: str, column: str = "seconds_per_transition"
           ) -> dict[int, tuple[float, float]]:
    """H -> (``fast``, ``slow``) mean ``column`` of the timing table (seconds per seed-transition,
    computed; or ``flops_per_update`` where the table has it) over the envs both ran."""
    if timing is None or timing.empty or (column != "seconds_per_transition" and column not in timing):
        return {}
    from dimreturn.analysis.beyond import seconds_per_transition

    if column == "seconds_per_transition":
        timing = timing.assign(seconds_per_transition=seconds_per_transition(timing))
    t = timing.dropna(subset=[column]).groupby(["method", "horizon", "env"])[column].mean()
    out = {}
    for h in sorted({h for m, h, _ in t.index if m == fast and h > 0}):
        envs = [e for m, hh, e in t.index if m == fast and hh == h and (slow, h, e) in t.index]
        if envs:
            out[h] = (float(np.mean([t[(fast, h, e)] for e in envs])), float(np.mean([t[(slow, h, e)] for e in envs])))
    return out


def continuous(table: pd.DataFrame, saturation: pd.DataFrame, agent: str = "sac",
               timing: pd.DataFrame | None = None) -> dict[str, Finding]:
    """The findings of section 3 for ``agent`` (SAC or DDPG), from its learning-curve table and
    its saturating-horizon table: each method's horizon claim, oracle against ensemble for CE
    and AE (F2) and Retrace against CE (NN) with the measured cost (F3)."""
    present = set(ag.present_methods(table, agent)) if len(table) else set()
    none = pd.DataFrame(columns=ag.GAP_COLUMNS)
    out = {
        "Horizon, CE (oracle)": stops_with_horizon(saturation, method_name(agent, "critic", "oracle"), CLAIMS["ce"]),
        "Horizon, CE (NN)": stops_with_horizon(saturation, method_name(agent, "critic", "ensemble"), CLAIMS["ce"]),
        "Horizon, Retrace": stops_with_horizon(saturation, method_name(agent, "retrace", None), CLAIMS["retrace"]),
        "Horizon, AE": all_of(CLAIMS["ae"], {
            method_label(m): stops_with_horizon(saturation, m, CLAIMS["ae"])
            for m in (method_name(agent, "actor", "oracle"), method_name(agent, "actor", "ensemble"))}),
    }
    for expansion in ("critic", "actor"):
        oracle, nn = method_name(agent, expansion, "oracle"), method_name(agent, expansion, "ensemble")
        gap = ag.final_performance_gap(table, oracle, nn) if {oracle, nn} <= present else none
        out[f"Model accuracy, {expansion_label(expansion)}"] = model_accuracy(gap, expansion_label(expansion))
    retrace, nn = method_name(agent, "retrace", None), method_name(agent, "critic", "ensemble")
    gap = ag.final_performance_gap(table, retrace, nn) if {retrace, nn} <= present else none
    out["Retrace against CE (NN)"] = retrace_matches_model(gap, _costs(timing, retrace, nn),
                                                           flops=_costs(timing, retrace, nn, "flops_per_update"))
    return out


def discrete(saturation: pd.DataFrame) -> dict[str, Finding]:
    """fig:discrete_aggregated: neither DQN-CE (oracle) nor DQN-Retrace gains from longer horizons."""
    return {"DQN and the horizon": all_of(CLAIMS["dqn"], {
        method_label(m): stops_with_horizon(saturation, m, CLAIMS["dqn"]) for m in ("dqn-ce-oracle", "dqn-retrace")})}


def discount(table: pd.DataFrame, methods) -> dict[str, Finding]:
    """Q6: for each method, the horizon claim checked at every discount factor, each normalized by
    its own H = 0 run."""
    from dimreturn.analysis.beyond import saturating_horizon

    out = {}
    for method in methods:
        kind = "retrace" if parse_method(method)[1] == "retrace" else "ce"
        per_gamma = {}
        for gamma in sorted(table["gamma"].dropna().unique()):
            sub = table[np.isclose(table["gamma"].astype(float), gamma)]
            sat = saturating_horizon(sub, [method]) if method in set(sub["method"]) else sub.iloc[:0]
            per_gamma[f"γ = {gamma:g}"] = stops_with_horizon(sat if len(sat) else
                                                             pd.DataFrame(columns=["method"]), method, CLAIMS[kind])
        out[f"Discount, {method_label(method, agent=False)}"] = all_of(CLAIMS["discount"], per_gamma)
    return out


def particles_same_return(gap: pd.DataFrame, margin: float = MARGIN) -> Finding:
    """Q3, second half: averaging the target over several particles changes the return only
    little (fig:sac_particles). ``gap`` is :func:`~dimreturn.analysis.aggregate.particle_gaps`:
    per (method, H > 0), the particle runs minus the one-particle runs, with the interval of the
    difference of end-of-training scores. ``holds`` where every interval lies within
    ``[-margin, margin]``, ``does not hold`` where one lies wholly outside it, else ``not settled``."""
    claim = ("averaging each target over particles reduces its variance but shows no qualitative difference "
             "in return (Q3, fig:sac_particles).")
    if gap.empty:
        return Finding(claim, UNMEASURED, "No particle run in this build has a one-particle counterpart.")
    verdicts, parts, unsettled = [], [], []
    for method, d in gap.groupby("method", sort=False):
        v, text, open_ = _gap_verdicts(d, lambda r: -margin <= r.lo and r.hi <= margin,
                                       lambda r: r.lo > margin or r.hi < -margin, [-margin, margin])
        label = method_label(method, agent=False)
        verdicts += v
        parts.append(f"{label}, {text}")
        unsettled += [(f"{label} {where}", n, sentence) for where, n, sentence in open_]
    seeds, settle = _settled_by(unsettled)
    return Finding(claim, _combine(verdicts), f"Particles minus one particle, {_GAP_HOW} ±{num(margin)}: "
                   + "; ".join(parts) + ".", settle, seeds, int(gap["n_seeds"].min()), _envs(gap.get("envs", ())))


def ddpg_and_particles(ddpg_saturation: pd.DataFrame, particle_gap: pd.DataFrame) -> dict[str, Finding]:
    """Q3: target variance is not the cause -- DDPG (no target variance from its policy) shows the
    same diminishing return, and particles change the return little."""
    return {"DDPG and the horizon": stops_with_horizon(ddpg_saturation, "ddpg-ce-oracle", CLAIMS["ddpg"]),
            "Particles": particles_same_return(particle_gap)}


def gradients(sac: pd.DataFrame, ddpg: pd.DataFrame, probes: pd.DataFrame | None = None) -> dict[str, Finding]:
    """Section 5: the actor gradients' std grows with H under actor expansion, for SAC and DDPG,
    from the AE runs' own logs; and, with ``probes`` (the pseudo-runs of
    :func:`dimreturn.analysis.tidy.probe_runs` for ``actor_grad_std``), from the probes at the
    checkpoints of plain SAC runs, each seed's peak over its probed checkpoints."""
    out = {}
    tables = [(family_label(agent, "actor"), agent, table) for agent, table in (("sac", sac), ("ddpg", ddpg))]
    if probes is not None:
        tables.append((f"{family_label('sac', 'actor')}, probes", "sac", probes))
    for name, agent, table in tables:
        methods = (method_name(agent, "actor", "oracle"), method_name(agent, "actor", "ensemble"))
        per = {method_label(m): gradients_grow(table, m, "actor", claim=CLAIMS["ae_gradients"]) for m in methods}
        out[f"Actor gradients, {name}"] = all_of(CLAIMS["ae_gradients"], per)
    return out


# ----- the book's findings from the store, and what would settle the open ones -------------------
def of_the_book(runs: Callable[[str], pd.DataFrame], timing: pd.DataFrame | None = None
                ) -> dict[str, dict[str, Finding]]:
    """Every page's findings, as its notebook computes them, from ``runs(grid)`` (the tidy curves
    of a grid; an empty table where the build has none) and the sac_main ``timing``. Keyed by
    page, then by finding."""
    from dimreturn.analysis import tidy
    from dimreturn.analysis.beyond import saturating_horizon

    def of(grid, agent):
        table = runs(grid)
        return ag.normalizable(table, agent) if len(table) else table

    sac, dqn, ddpg, particles = of("sac_main", "sac"), of("dqn_main", "dqn"), of("ddpg_main", "ddpg"), \
        of("sac_particles", "sac")
    grads, disc, targets = runs("gradients"), runs("discount"), runs("target_analysis")

    def saturation(table, agent):
        return (saturating_horizon(table, ag.present_methods(table, agent)) if len(table)
                else pd.DataFrame(columns=["method"]))
    shared = sorted(set(particles["env"]) & set(sac["env"])) if len(particles) and len(sac) else []
    methods = [m for m in ag.present_methods(particles, "sac")] if len(particles) else []
    return {
        "diminishing_returns": continuous(sac, saturation(sac, "sac"), "sac", timing) if len(sac) else {},
        "discrete": discrete(saturation(dqn, "dqn")),
        "target_variance": ddpg_and_particles(saturation(ddpg, "ddpg"),
                                              ag.particle_gaps(particles, sac, methods, envs=shared)),
        "gradients": gradients(*(grads[grads["agent"] == a] if len(grads) else grads for a in ("sac", "ddpg")),
                               probes=tidy.probe_runs(runs("probes"), "actor_grad_std")),
        "discount": discount(disc, ["sac-ce-oracle", "sac-retrace"]) if len(disc) else {},
        "target_distributions": {"Target variance": target_variance_grows(
            tidy.target_table(targets) if len(targets) else pd.DataFrame(columns=["horizon"]))},
    }


def from_store(store, budget: str) -> dict[str, dict[str, Finding]]:
    """:func:`of_the_book` from the records a results store holds at ``budget`` (read only:
    nothing is trained; a grid's missing runs are simply absent), without the measured costs."""
    return of_the_book(lambda grid: store.load_grid(grid, budget).curves)


def settle_table(pages: Mapping[str, Mapping[str, Finding]]) -> pd.DataFrame:
    """The findings that are ``not settled``, one row each: the page, the finding, the seeds per
    run it rests on, the seeds per run the measured between-seed spread implies for its interval
    to clear the margin (:func:`dimreturn.analysis.intervals.seeds_needed`; empty where seeds are
    not what it lacks) and what would settle it, in words. Sorted by the seeds needed, fewest
    first: the next budget buys the seeds that decide the most."""
    rows = [dict(page=page, finding=name, seeds_now=f.seeds_now, seeds_needed=f.seeds, what_would_settle_it=f.settle)
            for page, found in pages.items() for name, f in found.items() if f.verdict == UNSETTLED]
    out = pd.DataFrame(rows, columns=["page", "finding", "seeds_now", "seeds_needed", "what_would_settle_it"])
    out = out.astype({"seeds_now": "Int64", "seeds_needed": "Int64"})
    return out.sort_values("seeds_needed", na_position="last", kind="stable").reset_index(drop=True)
