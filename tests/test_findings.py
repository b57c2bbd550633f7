"""The paper's findings checked against data: each verdict on tables whose answer is known by
construction (a gap whose CI lies above, below or across the margin; targets whose variance
grows, stays or falls with H; the synthetic curves' growing actor gradients)."""

import numpy as np
import pandas as pd
import pytest

from dimreturn.analysis import aggregate as ag
from dimreturn.analysis import beyond, findings
from dimreturn.analysis import intervals as iv
from dimreturn.analysis import synthetic as syn
from dimreturn.analysis.findings import FAILS, HOLDS, UNMEASURED, UNSETTLED, Finding


def gap(*rows, spread=0.1):
    """A final_performance_gap table: (H, estimate, lo, hi) rows, one env, 3 seeds per run."""
    return pd.DataFrame([dict(horizon=h, estimate=e, lo=lo, hi=hi, paper=e, spread=spread, components=2.0, n_envs=1,
                              n_seeds=3) for h, e, lo, hi in rows])


@pytest.mark.parametrize("rows, verdict", [
    ([(1, 0.02, -0.05, 0.08), (5, 0.0, -0.09, 0.1)], HOLDS),      # every CI at most the margin
    ([(1, 0.02, -0.05, 0.08), (5, 0.3, 0.15, 0.45)], FAILS),      # H = 5: oracle clearly ahead
    ([(1, 0.02, -0.05, 0.08), (5, 0.1, -0.05, 0.25)], UNSETTLED),  # H = 5: the CI spans the margin
])
def test_model_accuracy_verdict_from_the_gap_and_the_margin(rows, verdict):
    f = findings.model_accuracy(gap(*rows))
    assert f.verdict == verdict
    assert "H = 5" in f.evidence and "margin of 0.1" in f.evidence
    assert ("What would settle it" in f.markdown()) == (verdict == UNSETTLED)


def test_a_finding_not_settled_says_how_many_seeds_would_settle_it():
    # H = 5: estimate 0.15 against a margin of 0.1 (distance 0.05), spread 0.1 over two runs of
    # equal spread; H = 1 holds and needs nothing
    f = findings.model_accuracy(gap((1, 0.02, -0.05, 0.08), (5, 0.15, -0.05, 0.35)))
    n = iv.seeds_needed(0.1, 2.0, 0.05)
    assert f.verdict == UNSETTLED and f.seeds == n and f.seeds_now == 3
    assert iv.half_width(0.1, 2.0, n) < 0.05 <= iv.half_width(0.1, 2.0, n - 1)
    assert f.settle == f"H = 5: about {n} seeds per run (now 3)."
    # an estimate on the margin: no number of seeds
    on = findings.model_accuracy(gap((5, 0.1, -0.1, 0.3)))
    assert on.seeds is None and "no number of seeds per run" in on.settle
    table = findings.settle_table({"page": {"F2": f, "F2 on the margin": on,
                                            "held": findings.model_accuracy(gap((1, 0.0, -0.05, 0.05)))}})
    assert table["finding"].tolist() == ["F2", "F2 on the margin"]
    assert table["seeds_needed"].tolist()[0] == n and pd.isna(table["seeds_needed"].tolist()[1])


def test_a_finding_without_data_says_not_measured():
    assert findings.model_accuracy(gap()).verdict == UNMEASURED
    assert findings.retrace_matches_model(gap()).verdict == UNMEASURED
    assert findings.target_variance_grows(pd.DataFrame(columns=["horizon"])).verdict == UNMEASURED
    with pytest.raises(ValueError, match="allowed are holds"):
        Finding("a claim", "maybe", "")


@pytest.mark.parametrize("rows, verdict", [
    ([(1, -0.02, -0.08, 0.05)], HOLDS),      # Retrace at most marginally worse
    ([(1, -0.4, -0.6, -0.2)], FAILS),        # Retrace clearly worse
    ([(1, -0.1, -0.3, 0.1)], UNSETTLED),
])
def test_retrace_against_the_learned_model(rows, verdict):
    f = findings.retrace_matches_model(gap(*rows), seconds={1: (0.01, 0.05)})
    assert f.verdict == verdict
    assert "×5 at H = 1" in f.evidence


def targets(scale_of_h, checkpoints=12, seed=0):
    # as the analysis records it: the H = 0 target is Q(s, a), whose variance over particles is 0
    rng = np.random.default_rng(seed)
    return pd.DataFrame([dict(env="inverted_pendulum", checkpoint=c, horizon=h,
                              target_var=scale_of_h(h) * rng.lognormal(0, 0.3) if h else 0.0)
                         for c in range(checkpoints) for h in (0, 1, 5, 10)])


@pytest.mark.parametrize("scale, verdict", [(lambda h: (1 + h) ** 2, HOLDS), (lambda h: 1 / (1 + h), FAILS)])
def test_target_variance_growth_with_an_interval_over_checkpoints(scale, verdict):
    f = findings.target_variance_grows(targets(scale))
    assert f.verdict == verdict
    assert "H = 10 over H = 1" in f.evidence and "12 checkpoints" in f.evidence and "n/a" not in f.evidence


def test_a_variance_that_does_not_grow_is_mostly_not_settled():
    # the 95 % CI of a flat truth covers 1 in most draws (here 20 independent tables)
    verdicts = [findings.target_variance_grows(targets(lambda h: 1.0, seed=s)).verdict for s in range(20)]
    assert verdicts.count(UNSETTLED) >= 16


def test_target_variance_needs_two_horizons_past_zero():
    two = targets(lambda h: 1.0 + h)
    assert findings.target_variance_grows(two[two["horizon"] <= 1]).verdict == UNMEASURED


def test_target_variance_of_the_synthetic_analysis_table_without_env_column():
    assert findings.target_variance_grows(syn.target_checkpoints(checkpoints=8)).verdict == HOLDS


def test_gradients_that_grow_or_shrink_with_the_horizon():
    # synthetic: actor gradient std ~ exp(H / 6) for actor expansion, critic's ~ 1 + H / 10
    curves = syn.learning_curves(envs=("inverted_pendulum",), horizons=(0, 1, 5, 10), seeds=6, num_evals=8,
                                 diverge=False)
    grows = findings.gradients_grow(curves, "sac-ae-oracle")
    assert grows.verdict == HOLDS and "H = 10 over H = 0" in grows.evidence
    assert findings.gradients_grow(curves, "sac-ae-ensemble", kind="critic").verdict == HOLDS
    shrinking = curves.assign(actor_grad_std=curves["actor_grad_std"] / np.exp(curves["horizon"] / 2.0))
    assert findings.gradients_grow(shrinking, "sac-ae-oracle").verdict == FAILS
    assert findings.gradients_grow(curves.iloc[:0], "sac-ae-oracle").verdict == UNMEASURED
    short = findings.gradients_grow(curves[curves["horizon"] <= 1], "sac-ae-oracle")
    assert short.verdict == UNSETTLED and "shorter than the H = 3" in short.evidence
    # A seed whose gradient std is 0 throughout (no update before the run ended, as at smoke): no
    # ratio on the log scale, so not settled, with the reason.
    silent = curves.assign(actor_grad_std=np.where((curves["horizon"] == 0) & (curves["seed"] == 0), 0.0,
                                                   curves["actor_grad_std"]))
    none = findings.gradients_grow(silent, "sac-ae-oracle")
    assert none.verdict == UNSETTLED and "peak actor-gradient std is 0 at H = 0" in none.evidence


def test_gradients_that_overflow_are_the_explosion_not_a_missing_ratio():
    """A peak std that overflowed float32 (inf, as actor expansion through a learned model can)
    counts at float32's largest value, a lower bound: every seed overflowing at the longest H
    holds; some seeds overflowing beside a falling rest is not settled (a lower bound cannot
    say it falls); a baseline that overflows says nothing."""
    curves = syn.learning_curves(envs=("inverted_pendulum",), horizons=(0, 1, 5, 10), seeds=6, num_evals=8,
                                 diverge=False)
    ae = curves["method"] == "sac-ae-oracle"
    at = lambda h, seeds=range(6): ae & (curves["horizon"] == h) & curves["seed"].isin(seeds)  # noqa: E731
    every = findings.gradients_grow(curves.assign(actor_grad_std=curves["actor_grad_std"].where(~at(10), np.inf)),
                                    "sac-ae-oracle")
    assert every.verdict == HOLDS and "6 of 6 seeds overflow (inf) at H = 10" in every.evidence
    falling = curves.assign(actor_grad_std=curves["actor_grad_std"] / np.exp(curves["horizon"] / 2.0))
    some = falling.assign(actor_grad_std=falling["actor_grad_std"].where(~at(10, [0]), np.inf))
    assert findings.gradients_grow(falling, "sac-ae-oracle").verdict == FAILS  # the control
    partly = findings.gradients_grow(some, "sac-ae-oracle")
    assert partly.verdict == UNSETTLED and "1 of 6 seeds overflow" in partly.evidence
    base = curves["horizon"] == 0
    broken = findings.gradients_grow(curves.assign(actor_grad_std=curves["actor_grad_std"].where(~base, np.inf)),
                                     "sac-ae-oracle")
    assert broken.verdict == UNSETTLED and "overflows (inf) at H = 0 already" in broken.evidence


def saturation(verdicts, all_verdict=None):
    rows = [dict(env=e, method="sac-ce-oracle", horizons="0, 1, 5", best=1, best_estimate=1.1, best_score=1.05,
                 best_lo=1.0, best_hi=1.2, saturating=1, degrades=False, verdict=v, n_seeds=3)
            for e, v in verdicts.items()]
    if all_verdict:
        rows.append({**rows[0], "env": "all", "verdict": all_verdict})
    return pd.DataFrame(rows)


def test_the_horizon_verdict_is_the_aggregated_rows_where_there_is_one():
    two = {"inverted_pendulum": HOLDS, "cartpole_swingup": UNSETTLED}
    assert findings.stops_with_horizon(saturation(two, HOLDS), "sac-ce-oracle", "c").verdict == HOLDS
    assert findings.stops_with_horizon(saturation(two), "sac-ce-oracle", "c").verdict == UNSETTLED
    bad = {"inverted_pendulum": HOLDS, "cartpole_swingup": FAILS}
    assert findings.stops_with_horizon(saturation(bad), "sac-ce-oracle", "c").verdict == FAILS
    assert findings.stops_with_horizon(saturation(bad), "sac-retrace", "c").verdict == UNMEASURED


def test_an_aggregate_over_part_of_the_grid_leaves_the_verdict_to_the_envs():
    # the grid cut per env: H = 10 in inverted_pendulum only; the aggregate (H = 0, 1, 5) cannot tell
    sat = saturation({"inverted_pendulum": HOLDS, "cartpole_swingup": HOLDS}, UNSETTLED)
    sat.loc[sat["env"] == "inverted_pendulum", "horizons"] = "0, 1, 5, 10"
    f = findings.stops_with_horizon(sat, "sac-ce-oracle", "c")
    assert f.verdict == HOLDS and "The aggregate covers only the horizons every env ran (H = 0, 1, 5)" in f.evidence
    sat.loc[sat["env"] == "cartpole_swingup", "verdict"] = UNSETTLED
    assert findings.stops_with_horizon(sat, "sac-ce-oracle", "c").verdict == UNSETTLED


def test_the_horizon_verdict_on_curves_that_stop_or_keep_rising():
    # synthetic CE (oracle): the return still rises a little from H = 5 to 10 (gain ~ 1 - exp(-H / 2)),
    # which 9 seeds resolve: the claim "stops by about H = 5" does not hold for these curves
    rising = syn.learning_curves(envs=("inverted_pendulum", "hopper"), methods=("sac-ce-oracle",),
                                 horizons=(0, 1, 3, 5, 10), seeds=9, num_evals=10, diverge=False)
    sat = beyond.saturating_horizon(rising, ["sac-ce-oracle"])
    f = findings.stops_with_horizon(sat, "sac-ce-oracle", "CE stops by about H = 5.")
    assert f.verdict == FAILS and "over all envs: saturating H = 10" in f.evidence
    # the same runs with H = 10 a copy of H = 5: the return stops at H = 5 at the latest
    flat = rising[rising["horizon"] != 10]
    h5 = flat[flat["horizon"] == 5]
    flat = pd.concat([flat, h5.assign(horizon=10, key=h5["key"] + "-10")], ignore_index=True)
    sat = beyond.saturating_horizon(flat, ["sac-ce-oracle"])
    assert findings.stops_with_horizon(sat, "sac-ce-oracle", "CE stops by about H = 5.").verdict == HOLDS


def test_one_claim_over_several_runs_combines_their_verdicts():
    held = Finding("c", HOLDS, "a")
    unsure = Finding("c", UNSETTLED, "b")
    assert findings.all_of("c", {"γ = 0.9": held, "γ = 0.99": held}).verdict == HOLDS
    assert findings.all_of("c", {"γ = 0.9": held, "γ = 0.99": unsure}).verdict == UNSETTLED
    assert findings.all_of("c", {"γ = 0.9": held, "γ = 0.99": Finding("c", FAILS, "")}).verdict == FAILS
    assert findings.all_of("c", {"x": Finding("c", UNMEASURED, "none")}).verdict == UNMEASURED
    text = findings.summary({"F1": held})
    assert text.startswith("- **F1.** **The paper:** c **This run:** holds.")


def test_each_pages_findings_on_synthetic_runs():
    # the pages' calls, end to end, on tables of the real shape: every finding gets a verdict,
    # and the ones whose runs are absent say "not measured"
    sac = syn.learning_curves(envs=("inverted_pendulum",), horizons=(0, 1, 5), seeds=3, num_evals=6, diverge=False)
    sat = beyond.saturating_horizon(sac, ag_methods(sac, "sac"))
    timing = pd.DataFrame([dict(env="inverted_pendulum", method=m, horizon=h, run_s=s, seeds=3, total_steps=1000,
                                key=f"{m}{h}", flops_per_update=f)
                           for m, s, f in (("sac-retrace", 30.0, 1e7), ("sac-ce-ensemble", 300.0, 4e7)) for h in (1, 5)])
    page = findings.continuous(sac, sat, "sac", timing)
    assert set(page) == {"Horizon, CE (oracle)", "Horizon, CE (NN)", "Horizon, Retrace", "Horizon, AE",
                         "Model accuracy, CE", "Model accuracy, AE", "Retrace against CE (NN)"}
    assert all(f.verdict in findings.VERDICTS for f in page.values())
    assert "Time per seed-transition, CE (NN) over Retrace: ×10 at H = 1" in page["Retrace against CE (NN)"].evidence
    assert "FLOPs per update, CE (NN) over Retrace: ×4 at H = 1" in page["Retrace against CE (NN)"].evidence
    no_flops = findings.continuous(sac, sat, "sac", timing.drop(columns="flops_per_update"))
    assert "FLOPs" not in no_flops["Retrace against CE (NN)"].evidence
    only_ce = sac[sac["method"].isin(["sac", "sac-ce-oracle"])]
    page = findings.continuous(only_ce, beyond.saturating_horizon(only_ce, ["sac-ce-oracle"]), "sac")
    assert page["Model accuracy, CE"].verdict == page["Retrace against CE (NN)"].verdict == UNMEASURED
    assert page["Horizon, CE (oracle)"].verdict != UNMEASURED

    grads = findings.gradients(sac, sac.iloc[:0])
    assert grads["Actor gradients, SAC-AE"].verdict != UNMEASURED
    assert grads["Actor gradients, DDPG-AE"].verdict == UNMEASURED

    gam = syn.learning_curves(envs=("inverted_pendulum",), methods=("sac-ce-oracle",), horizons=(0, 1, 5), seeds=3,
                              num_evals=6, gammas=(0.9, 0.99), diverge=False)
    disc = findings.discount(gam, ["sac-ce-oracle", "sac-retrace"])
    assert "γ = 0.9" in disc["Discount, CE (oracle)"].evidence and "γ = 0.99" in disc["Discount, CE (oracle)"].evidence
    assert disc["Discount, Retrace"].verdict == UNMEASURED


def ag_methods(table, agent):
    return ag.present_methods(table, agent)


def test_particles_against_one_particle():
    def particles(*rows):
        return gap(*rows).assign(method="sac-ce-oracle")
    assert findings.particles_same_return(particles((1, 0.02, -0.05, 0.08))).verdict == HOLDS
    assert findings.particles_same_return(particles((1, 0.5, 0.3, 0.7))).verdict == FAILS
    assert findings.particles_same_return(particles((1, -0.5, -0.7, -0.3))).verdict == FAILS
    unsure = findings.particles_same_return(particles((1, 0.05, -0.15, 0.25)))
    # two bounds, -0.1 and 0.1: the interval must shrink to the nearer, 0.05 away
    assert unsure.verdict == UNSETTLED and unsure.seeds == iv.seeds_needed(0.1, 2.0, 0.05)
    assert findings.particles_same_return(particles()).verdict == UNMEASURED


def test_particle_gaps_of_identical_runs_are_zero():
    t = syn.learning_curves(envs=("inverted_pendulum",), methods=("sac-ce-oracle",), horizons=(0, 1), seeds=3,
                            num_evals=6, diverge=False)
    g = ag.particle_gaps(t, t, ["sac-ce-oracle"])
    assert g["horizon"].tolist() == [1] and g["estimate"].tolist() == [0.0] and g["paper"].tolist() == [0.0]
    assert g.loc[0, "lo"] < 0 < g.loc[0, "hi"]
    assert findings.particles_same_return(g).verdict in (HOLDS, UNSETTLED)


def test_the_books_findings_from_what_is_stored_and_what_would_settle_them():
    # only sac_main stored: its page gets verdicts, every other page's findings are not measured
    sac = syn.learning_curves(envs=("inverted_pendulum",), horizons=(0, 1, 5), seeds=3, num_evals=6, diverge=False)
    pages = findings.of_the_book(lambda grid: sac if grid == "sac_main" else sac.iloc[:0])
    assert set(pages) == {"diminishing_returns", "discrete", "target_variance", "gradients", "discount",
                          "target_distributions"}
    assert pages["diminishing_returns"]["Horizon, CE (oracle)"].verdict != UNMEASURED
    assert all(f.verdict == UNMEASURED for p in ("discrete", "target_variance", "target_distributions")
               for f in pages[p].values())
    table = findings.settle_table(pages)
    open_ = {(p, n) for p, fs in pages.items() for n, f in fs.items() if f.verdict == UNSETTLED}
    assert set(zip(table["page"], table["finding"])) == open_
    assert list(table.columns) == ["page", "finding", "seeds_now", "seeds_needed", "what_would_settle_it"]
    needed = table["seeds_needed"].dropna().tolist()
    assert needed == sorted(needed) and all(table["what_would_settle_it"].str.len() > 0)


def test_each_finding_names_the_envs_its_verdict_rests_on():
    t = syn.learning_curves(envs=("inverted_pendulum", "hopper"),
                            methods=("sac-ce-oracle", "sac-ce-ensemble", "sac-retrace"), horizons=(0, 1, 3), seeds=3,
                            num_evals=6, diverge=False)
    t = t[~((t.env == "hopper") & (t.method == "sac-ce-ensemble"))]  # Hopper runs no CE (NN)
    found = findings.continuous(t, beyond.saturating_horizon(t, ag.present_methods(t, "sac")), "sac")
    assert found["Horizon, Retrace"].envs == ("inverted_pendulum", "hopper")
    assert found["Horizon, CE (NN)"].envs == ("inverted_pendulum",)
    assert found["Model accuracy, CE"].envs == ("inverted_pendulum",)  # where both the oracle and NN ran
    assert found["Retrace against CE (NN)"].envs == ("inverted_pendulum",)
    assert "*Envs:* InvertedPendulum, Hopper." in found["Horizon, Retrace"].markdown()
    assert found["Horizon, AE"].verdict == UNMEASURED and found["Horizon, AE"].envs == ()
    assert "*Envs:*" not in found["Horizon, AE"].markdown()
