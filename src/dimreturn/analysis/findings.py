"""The paper's findings, each checked against this run's data with its confidence intervals.

Every page of the book ends its "What this run shows" with the verdict on the claims of the
paper that its data can test: a :class:`Finding` holds the claim (in the paper's words, with
where it stands), the verdict and the computed evidence. A verdict is one of

- ``holds``: the data support the claim beyond the CIs' width;
- ``does not hold``: the data contradict it beyond the CIs' width;
- ``not settled``: the CIs are too wide (few seeds, envs or steps) to tell, or the grid is too short;
- ``not measured``: no run of this build tests it (say which runs would).

The checks are deliberately simple and stated in each function's docstring, so that a reader can
redo them from the tables the page shows. Where the paper's wording is qualitative ("only
marginally"), the margin is a parameter (:data:`MARGIN`, 10 % of the baseline's best return) and
the sentence names it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
import pandas as pd

from dimreturn.analysis import aggregate as ag
from dimreturn.analysis.figures import env_label, method_label

HOLDS, FAILS, UNSETTLED, UNMEASURED = "holds", "does not hold", "not settled", "not measured"
VERDICTS = (HOLDS, FAILS, UNSETTLED, UNMEASURED)
#: What "only marginally" and "matches" allow, in normalized return (the baseline's best IQM is 1).
MARGIN = 0.1
#: The shortest horizon at which the paper sees actor-expansion gradients grow (HalfCheetah, oracle).
LONG_HORIZON = 3
#: The saturating-horizon table's verdicts (:func:`dimreturn.analysis.beyond.saturating_horizon`).
_FROM_SATURATION = {"agrees": HOLDS, "disagrees": FAILS, "cannot tell": UNSETTLED}


@dataclass(frozen=True)
class Finding:
    """One claim of the paper and what this run says of it."""

    claim: str
    verdict: str
    evidence: str

    def __post_init__(self):
        if self.verdict not in VERDICTS:
            raise ValueError(f"verdict {self.verdict!r}: allowed are {', '.join(VERDICTS)}")

    def markdown(self) -> str:
        return f"**The paper:** {self.claim} **This run:** {self.verdict}. {self.evidence}"


def _num(x: float) -> str:
    return f"{x:.3g}" if np.isfinite(x) else "n/a"


def _ci(estimate: float, lo: float, hi: float) -> str:
    return f"{_num(estimate)} (95 % CI {_num(lo)} to {_num(hi)})"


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
    verdict = (_FROM_SATURATION[overall["verdict"].iloc[0]] if whole
               else _combine(_FROM_SATURATION[v] for v in per_env["verdict"]))
    parts = []
    for r in rows.itertuples():
        place = "over all envs" if r.env == "all" else env_label(r.env)
        parts.append(f"{place}: saturating H = {r.saturating} of H = {r.horizons}, best H = {r.best} at "
                     f"{_ci(r.best_estimate, r.best_lo, r.best_hi)}" + (", longest H below the best's CI"
                                                                          if r.degrades else ""))
    why = (f" The aggregate covers only the horizons every env ran (H = {overall['horizons'].iloc[0]}), so the "
           f"verdict combines the envs'." if len(overall) and not whole else "")
    return Finding(claim, verdict, f"{label} — " + "; ".join(parts) + "." + why)


# ----- F2: oracle against ensemble at equal H ---------------------------------------------------
def model_accuracy(gap: pd.DataFrame, kind: str = "CE", margin: float = MARGIN) -> Finding:
    """F2, the diminishing return of model accuracy: at equal H the oracle beats the learned
    ensemble only marginally. From :func:`dimreturn.analysis.aggregate.final_performance_gap`
    (oracle minus ensemble, normalized final performance, with CIs): ``holds`` when at every H
    the gap's upper bound is at most ``margin``, ``does not hold`` when at some H its lower bound
    exceeds ``margin``, else ``not settled``."""
    claim = (f"at equal horizon, {kind} with the oracle beats {kind} with the learned ensemble only "
             f"marginally (section 4, fig:sac_mve_ivg_retrace).")
    if gap.empty:
        return Finding(claim, UNMEASURED, f"No H at which both {kind} (oracle) and {kind} (NN) ran.")
    per_h = [HOLDS if r.hi <= margin else FAILS if r.lo > margin else UNSETTLED for r in gap.itertuples()]
    verdict = _combine(per_h)
    text = "; ".join(f"H = {int(r.horizon)}: {_ci(r.estimate, r.lo, r.hi)}" for r in gap.itertuples())
    return Finding(claim, verdict, f"Oracle minus NN, in normalized final return, against a margin of "
                                   f"{_num(margin)}: {text}.")


# ----- F3: Retrace against critic expansion -----------------------------------------------------
def retrace_matches_model(gap: pd.DataFrame, seconds: Mapping[int, tuple[float, float]] | None = None,
                          margin: float = MARGIN, flops: Mapping[int, tuple[float, float]] | None = None) -> Finding:
    """F3: model-free Retrace matches critic expansion with the learned model, at a fraction of
    its compute. ``gap`` is Retrace minus CE (NN) (:func:`~dimreturn.analysis.aggregate.final_performance_gap`
    with Retrace first): ``holds`` when at every H the gap's lower bound is at least ``-margin``
    (Retrace at most marginally worse), ``does not hold`` when at some H its upper bound is below
    ``-margin``, else ``not settled``. ``seconds``: H -> (Retrace, CE (NN)) measured seconds per
    seed-transition, ``flops``: H -> (Retrace, CE (NN)) FLOPs of one update; each stated as the
    cost ratio."""
    claim = ("model-free Retrace performs comparably to critic expansion with a learned model, at a "
             "fraction of its compute (section 4, tab:computation_times).")
    if gap.empty:
        return Finding(claim, UNMEASURED, "No H at which both Retrace and CE (NN) ran.")
    per_h = [HOLDS if r.lo >= -margin else FAILS if r.hi < -margin else UNSETTLED for r in gap.itertuples()]
    verdict = _combine(per_h)
    text = "; ".join(f"H = {int(r.horizon)}: {_ci(r.estimate, r.lo, r.hi)}" for r in gap.itertuples())
    cost = ""
    for what, pairs in (("Time per seed-transition", seconds), ("FLOPs per update", flops)):
        ratios = [f"×{_num(ce / rt)} at H = {h}" for h, (rt, ce) in sorted((pairs or {}).items()) if rt > 0]
        if ratios:
            cost += f" {what}, CE (NN) over Retrace: " + ", ".join(ratios) + "."
    return Finding(claim, verdict, f"Retrace minus CE (NN), in normalized final return, against a margin of "
                                   f"{_num(margin)}: {text}.{cost}")


# ----- growth with H, with a bootstrap CI of the ratio ------------------------------------------
def _ratio_ci(longest: np.ndarray, shortest: np.ndarray, statistic, *, reps: int, seed: int,
              paired: bool) -> tuple[float, float, float]:
    """statistic(longest) / statistic(shortest) with a percentile bootstrap CI (samples resampled
    together when ``paired``, else independently)."""
    rng = np.random.default_rng(seed)
    point = float(statistic(longest) / statistic(shortest))
    ratios = np.empty(reps)
    for i in range(reps):
        a = rng.integers(0, len(longest), len(longest))
        b = a if paired else rng.integers(0, len(shortest), len(shortest))
        ratios[i] = statistic(longest[a]) / statistic(shortest[b])
    lo, hi = np.nanpercentile(ratios, [2.5, 97.5])
    return point, float(lo), float(hi)


def _grows(point: float, lo: float, hi: float) -> str:
    return HOLDS if lo > 1 else FAILS if hi < 1 else UNSETTLED


def target_variance_grows(targets: pd.DataFrame, *, reps: int = 2000, seed: int = 0) -> Finding:
    """F4, first half: the variance of the H-step targets (over particles) grows with H
    (fig:sac_h_target_wasserstein). Per env: the mean over checkpoints of the variance at the
    longest H over that at the shortest H > 0 (the H = 0 target is the critic's Q(s, a) itself,
    which has no particles to vary over), with a bootstrap CI resampling checkpoints (paired);
    ``holds`` when the CI lies above 1."""
    claim = "the variance of the Q-function targets grows with the horizon (Q2, fig:sac_h_target_wasserstein)."
    expanded = targets[targets["horizon"] > 0] if len(targets) else targets
    if expanded.empty or expanded["horizon"].nunique() < 2:
        return Finding(claim, UNMEASURED, "No target analysis with two horizons H > 0 or more in this build.")
    verdicts, parts = [], []
    for env, d in (expanded.groupby("env", sort=False) if "env" in expanded else [(None, expanded)]):
        wide = d.pivot_table(index="checkpoint", columns="horizon", values="target_var").dropna()
        h0, h1 = int(wide.columns.min()), int(wide.columns.max())
        point, lo, hi = _ratio_ci(wide[h1].to_numpy(float), wide[h0].to_numpy(float), np.mean,
                                  reps=reps, seed=seed, paired=True)
        verdicts.append(_grows(point, lo, hi))
        parts.append(f"{env_label(env) if env else 'the run'}: variance at H = {h1} over H = {h0}, mean over "
                     f"{len(wide)} checkpoints, ×{_ci(point, lo, hi)}")
    return Finding(claim, _combine(verdicts), "; ".join(parts) + ".")


def gradients_grow(curves: pd.DataFrame, method: str, kind: str = "actor", *, claim: str | None = None,
                   reps: int = 2000, seed: int = 0) -> Finding:
    """F5: actor-expansion gradients' standard deviation grows with H (fig:expansion_selected_grads).
    Per env: each seed's peak over training of the ``kind`` gradient std; the IQM over seeds at
    the longest H over that at H = 0, with a bootstrap CI resampling seeds of each H independently;
    ``holds`` when the CI lies above 1. A grid whose longest H is below :data:`LONG_HORIZON` is
    ``not settled`` whatever the ratio: the paper sees the growth from H = 3 on."""
    claim = claim or (f"the {kind} gradients' standard deviation grows with the horizon for "
                      f"{method_label(method, agent=False)} (section 5, fig:expansion_selected_grads).")
    col = f"{kind}_grad_std"
    fam = ag.with_baseline(curves, [method]) if len(curves) else curves
    if fam.empty or col not in fam or fam.loc[fam["horizon"] > 0, col].notna().sum() == 0:
        return Finding(claim, UNMEASURED, f"No {method_label(method)} run with {kind}-gradient statistics here.")
    verdicts, parts = [], []
    for env, d in fam.groupby("env", sort=False):
        peaks = d.groupby(["horizon", "seed"])[col].max().dropna()
        hs = sorted(peaks.index.get_level_values("horizon").unique())
        if len(hs) < 2:
            continue
        h0, h1 = hs[0], hs[-1]
        point, lo, hi = _ratio_ci(peaks.loc[h1].to_numpy(float), peaks.loc[h0].to_numpy(float),
                                  lambda x: ag.iqm(x, axis=None), reps=reps, seed=seed, paired=False)
        verdicts.append(_grows(point, lo, hi) if h1 >= LONG_HORIZON else UNSETTLED)
        parts.append(f"{env_label(env)}: peak {kind}-gradient std at H = {h1} over H = {h0} "
                     f"(IQM over seeds) ×{_ci(point, lo, hi)}"
                     + (f" (H = {h1} is shorter than the H = {LONG_HORIZON} the claim needs)" if h1 < LONG_HORIZON else ""))
    if not parts:
        return Finding(claim, UNMEASURED, f"{method_label(method)} ran at one horizon only.")
    return Finding(claim, _combine(verdicts), "; ".join(parts) + ".")


# ----- several verdicts as one ------------------------------------------------------------------
def all_of(claim: str, findings: Mapping[str, Finding]) -> Finding:
    """One claim tested several times (each discount, each agent): the combined verdict, with
    each part's evidence under its name."""
    present = {k: f for k, f in findings.items() if f.verdict != UNMEASURED}
    if not present:
        return Finding(claim, UNMEASURED, " ".join(dict.fromkeys(f.evidence for f in findings.values())))
    evidence = " ".join(f"*{name}* ({f.verdict}): {f.evidence}" for name, f in present.items())
    return Finding(claim, _combine(f.verdict for f in present.values()), evidence)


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
               timing: pd.DataFrame | None = None, *, reps: int = 2000) -> dict[str, Finding]:
    """The findings of section 3 for ``agent`` (SAC or DDPG), from its learning-curve table and
    its saturating-horizon table: each method's horizon claim, oracle against ensemble for CE
    and AE (F2) and Retrace against CE (NN) with the measured cost (F3)."""
    present = set(ag.present_methods(table, agent)) if len(table) else set()
    out = {
        "Horizon, CE (oracle)": stops_with_horizon(saturation, f"{agent}-ce-oracle", CLAIMS["ce"]),
        "Horizon, CE (NN)": stops_with_horizon(saturation, f"{agent}-ce-ensemble", CLAIMS["ce"]),
        "Horizon, Retrace": stops_with_horizon(saturation, f"{agent}-retrace", CLAIMS["retrace"]),
        "Horizon, AE": all_of(CLAIMS["ae"], {
            method_label(m): stops_with_horizon(saturation, m, CLAIMS["ae"])
            for m in (f"{agent}-ae-oracle", f"{agent}-ae-ensemble")}),
    }
    for kind in ("ce", "ae"):
        oracle, nn = f"{agent}-{kind}-oracle", f"{agent}-{kind}-ensemble"
        gap = (ag.final_performance_gap(table, oracle, nn, reps=reps) if {oracle, nn} <= present
               else pd.DataFrame(columns=["horizon", "estimate", "lo", "hi"]))
        out[f"Model accuracy, {kind.upper()}"] = model_accuracy(gap, kind.upper())
    retrace, nn = f"{agent}-retrace", f"{agent}-ce-ensemble"
    gap = (ag.final_performance_gap(table, retrace, nn, reps=reps) if {retrace, nn} <= present
           else pd.DataFrame(columns=["horizon", "estimate", "lo", "hi"]))
    out["Retrace against CE (NN)"] = retrace_matches_model(gap, _costs(timing, retrace, nn),
                                                           flops=_costs(timing, retrace, nn, "flops_per_update"))
    return out


def discrete(saturation: pd.DataFrame) -> dict[str, Finding]:
    """fig:discrete_aggregated: neither DQN-CE (oracle) nor DQN-Retrace gains from longer horizons."""
    return {"DQN and the horizon": all_of(CLAIMS["dqn"], {
        method_label(m): stops_with_horizon(saturation, m, CLAIMS["dqn"]) for m in ("dqn-ce-oracle", "dqn-retrace")})}


def discount(table: pd.DataFrame, methods, *, reps: int = 2000) -> dict[str, Finding]:
    """Q6: for each method, the horizon claim checked at every discount factor, each normalized by
    its own H = 0 run."""
    from dimreturn.analysis.beyond import saturating_horizon

    out = {}
    for method in methods:
        kind = "retrace" if method.endswith("retrace") else "ce"
        per_gamma = {}
        for gamma in sorted(table["gamma"].dropna().unique()):
            sub = table[np.isclose(table["gamma"].astype(float), gamma)]
            sat = saturating_horizon(sub, [method], reps=reps) if method in set(sub["method"]) else sub.iloc[:0]
            per_gamma[f"γ = {gamma:g}"] = stops_with_horizon(sat if len(sat) else
                                                             pd.DataFrame(columns=["method"]), method, CLAIMS[kind])
        out[f"Discount, {method_label(method, agent=False)}"] = all_of(CLAIMS["discount"], per_gamma)
    return out


def particles_same_return(single: pd.DataFrame, several: pd.DataFrame, margin: float = MARGIN) -> Finding:
    """Q3, second half: averaging the target over several particles changes the return only
    little (fig:sac_particles). ``single`` and ``several`` are
    :func:`~dimreturn.analysis.aggregate.final_performance` tables (method, horizon, estimate,
    lo, hi) of the one-particle runs and of the particle runs; at each (method, H > 0) both have:
    ``does not hold`` where the CIs are disjoint and the estimates differ by more than ``margin``,
    ``holds`` where the CIs overlap and the estimates differ by at most ``margin``, else ``not settled``."""
    claim = ("averaging each target over particles reduces its variance but shows no qualitative difference "
             "in return (Q3, fig:sac_particles).")
    both = (single[single["horizon"] > 0].merge(several[several["horizon"] > 0], on=["method", "horizon"],
                                                  suffixes=("_1", "_p"))
            if len(single) and len(several) else pd.DataFrame())
    if both.empty:
        return Finding(claim, UNMEASURED, "No particle run in this build has a one-particle counterpart.")
    verdicts, parts = [], []
    for r in both.itertuples():
        diff = r.estimate_p - r.estimate_1
        disjoint = r.lo_p > r.hi_1 or r.hi_p < r.lo_1
        verdicts.append(FAILS if disjoint and abs(diff) > margin else
                        HOLDS if not disjoint and abs(diff) <= margin else UNSETTLED)
        parts.append(f"{method_label(r.method, agent=False)} H = {int(r.horizon)}: {_ci(r.estimate_p, r.lo_p, r.hi_p)} "
                     f"with particles against {_ci(r.estimate_1, r.lo_1, r.hi_1)} with one")
    verdict = _combine(verdicts)
    return Finding(claim, verdict, f"Final performance, margin {_num(margin)}: " + "; ".join(parts) + ".")


def ddpg_and_particles(ddpg_saturation: pd.DataFrame, single: pd.DataFrame, several: pd.DataFrame
                       ) -> dict[str, Finding]:
    """Q3: target variance is not the cause -- DDPG (no target variance from its policy) shows the
    same diminishing return, and particles change the return little."""
    return {"DDPG and the horizon": stops_with_horizon(ddpg_saturation, "ddpg-ce-oracle", CLAIMS["ddpg"]),
            "Particles": particles_same_return(single, several)}


def gradients(sac: pd.DataFrame, ddpg: pd.DataFrame, *, reps: int = 2000) -> dict[str, Finding]:
    """Section 5: the actor gradients' std grows with H under actor expansion, for SAC and DDPG."""
    out = {}
    for agent, table in (("sac", sac), ("ddpg", ddpg)):
        methods = (f"{agent}-ae-oracle", f"{agent}-ae-ensemble")
        per = {method_label(m): gradients_grow(table, m, "actor", claim=CLAIMS["ae_gradients"], reps=reps)
               for m in methods}
        out[f"Actor gradients, {agent.upper()}-AE"] = all_of(CLAIMS["ae_gradients"], per)
    return out
