"""Beyond the paper's figures: probability of improvement, performance profiles, cost and the
saturating horizon. Hand-made tables with known answers, rliable called directly on the same
scores, and a smoke-shaped table on which nothing may raise."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import scipy.stats
from rliable import library as rly
from rliable import metrics
from test_aggregate import make_table

from dimreturn.analysis import aggregate as ag
from dimreturn.analysis import beyond, narrative, tidy
from dimreturn.analysis import synthetic as syn
from dimreturn.config import Config, parse_method
from dimreturn.analysis.labels import FAILS, HOLDS, UNSETTLED

REPS = 60


def _seeds(final: float, spread: float = 0.0) -> dict[int, list[float]]:
    """Four seeds whose curves rise to ``final`` +- ``spread`` at the last of four steps (IQM of
    the last step: ``final``)."""
    ends = [final - spread, final, final, final + spread]
    return {s: [0.2 * e, 0.4 * e, 0.6 * e, e] for s, e in enumerate(ends)}


# Env 'a': baseline C = 10. CE rises to 1.21 at H=5 and stays inside its CI at H=3 (1.20), not at
# H=1 (1.10): saturates at H=3, best H=5. AE peaks at H=1 and collapses at H=10. Env 'b': CE still
# rising at H=10. DQN on 'breakout': flat, saturates at H=0.
KNOWN = {
    ("a", "sac", 0): _seeds(10.0, 0.4),
    **{("a", "sac-ce-oracle", h): _seeds(10 * v, 0.4) for h, v in {1: 1.10, 3: 1.20, 5: 1.21, 10: 1.19}.items()},
    **{("a", "sac-ae-oracle", h): _seeds(10 * v, 0.4) for h, v in {1: 1.10, 3: 0.90, 10: 0.50}.items()},
    ("b", "sac", 0): _seeds(10.0, 0.1),
    **{("b", "sac-ce-oracle", h): _seeds(10 * v, 0.1) for h, v in {1: 1.1, 3: 1.2, 5: 1.3, 10: 1.5}.items()},
    **{("b", "sac-ae-oracle", h): _seeds(10 * v, 0.1) for h, v in {1: 1.1, 3: 0.9, 10: 0.5}.items()},
    ("breakout", "dqn", 0): _seeds(10.0, 1.0),
    **{("breakout", "dqn-ce-oracle", h): _seeds(10 * v, 1.0) for h, v in {1: 1.0, 3: 0.98}.items()},
}


@pytest.fixture(scope="module")
def known():
    return make_table(KNOWN)


@pytest.fixture(scope="module")
def synthetic():
    return syn.learning_curves(envs=("inverted_pendulum", "hopper"), methods=("sac-ce-oracle", "sac-ae-oracle"),
                               horizons=(0, 1, 3, 10), seeds=4, num_evals=6, rng_seed=2)


def _end_scores(table: pd.DataFrame, envs, method: str, horizon: int) -> np.ndarray:
    """(seeds, envs) normalized returns at the last logged step (the end-of-training window of
    tables with fewer than 15 steps), from the raw table with scipy (independent of
    beyond.final_scores; no diverged seeds in the table)."""
    cols = []
    for env in envs:
        base = table[(table.env == env) & (table.method == parse_method(method)[0])]
        c_env = scipy.stats.trim_mean(base.pivot(index="seed", columns="step", values="eval_return"), 0.25).max()
        run = table[(table.env == env) & (table.horizon == horizon)
                    & (table.method == (method if horizon else parse_method(method)[0]))]
        v = run.pivot(index="seed", columns="step", values="eval_return").to_numpy() / c_env
        assert ag.final_window(v.shape[1]) == 1
        cols.append(v[:, -1])
    return np.stack(cols, axis=1)


def test_final_scores_iqm_is_the_end_of_training_score(synthetic):
    scores = beyond.final_scores(synthetic)
    per_env = ag.final_performance(synthetic, per_env=True).set_index(["env", "method", "horizon"])["score"]
    iqm = scores.groupby(["env", "method", "horizon"])["score"].apply(lambda s: ag.iqm(s.to_numpy(), axis=0))
    pd.testing.assert_series_equal(iqm.sort_index(), per_env.sort_index(), check_names=False, rtol=1e-12)
    np.testing.assert_allclose(_end_scores(synthetic, ["inverted_pendulum", "hopper"], "sac-ce-oracle", 3),
                               beyond._matrix(scores, "sac-ce-oracle", 3, ["inverted_pendulum", "hopper"]),
                               rtol=1e-12)


def test_probability_of_improvement_equals_rliable():
    rng = np.random.default_rng(0)
    for n, m, tasks in ((2, 2, 1), (3, 5, 2), (9, 9, 4)):
        x, y = rng.integers(0, 4, size=(n, tasks)).astype(float), rng.integers(0, 4, size=(m, tasks)).astype(float)
        assert beyond.probability_of_improvement(x, y) == pytest.approx(metrics.probability_of_improvement(x, y),
                                                                        abs=1e-12)
    assert beyond.probability_of_improvement(x, x) == 0.5 == metrics.probability_of_improvement(x, x)


def test_improvement_table_known_answer(known):
    t = known[known.env == "a"]
    out = beyond.improvement_table(t, ["sac-ce-oracle"], reps=REPS).set_index(["horizon", "comparison"])
    over0, prev = beyond.COMPARISONS
    # Every seed of H=1, 3, 5 beats every seed of H=0 (spread 0.4 on 10 vs gaps >= 1): P = 1, CI [1, 1].
    for h in (1, 3, 5):
        assert out.loc[(h, over0), ["estimate", "lo", "hi"]].tolist() == [1.0, 1.0, 1.0]
    assert out.loc[(1, prev), "reference"] == 0 and out.loc[(1, prev), "estimate"] == 1.0
    # H=3 vs H=1: the gap (1.0) beats the spread: P = 1. H=5 vs H=3 (+0.1 on 12, spread 0.4):
    # seeds (11.7, 12.1, 12.1, 12.5) vs (11.6, 12, 12, 12.4): 11 of 16 pairs win, none tie.
    assert out.loc[(3, prev), "estimate"] == 1.0
    assert out.loc[(5, prev), "estimate"] == pytest.approx(11 / 16)
    assert out.loc[(10, prev), "reference"] == 5 and out.loc[(10, prev), "estimate"] < 0.5
    assert set(out["n_envs"]) == {1} and set(out["n_seeds"]) == {4}


def test_improvement_table_ci_equals_rliable(synthetic):
    out = beyond.improvement_table(synthetic, ["sac-ce-oracle"], reps=REPS, seed=4)
    envs = ["inverted_pendulum", "hopper"]
    for h, ref in ((3, 0), (3, 1), (10, 3)):
        x = _end_scores(synthetic, envs, "sac-ce-oracle", h)
        y = _end_scores(synthetic, envs, "sac-ce-oracle", ref)
        np.random.seed(4)
        point, interval = rly.get_interval_estimates(
            {"x": [x, y]}, lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), reps=REPS)
        row = out[(out.horizon == h) & (out.reference == ref)].iloc[0]
        assert row["estimate"] == pytest.approx(point["x"][0], abs=1e-12)
        assert [row["lo"], row["hi"]] == pytest.approx(interval["x"][:, 0], abs=1e-12)


def test_improvement_table_formatted(known):
    wide = beyond.improvement_table(known[known.env == "a"], ["sac-ce-oracle", "sac-ae-oracle"], reps=REPS,
                                    formatted=True)
    assert list(wide.columns) == [1, 3, 5, 10]
    assert wide.loc[("SAC-CE (oracle)", "over H=0"), 3] == "1.00 (1.00–1.00)"
    assert wide.loc[("SAC-AE (oracle)", "over H=0"), 5] == "–"  # AE has no H=5 run


def test_performance_profiles_known_answer_and_rliable(known, synthetic):
    taus = np.array([0.0, 1.0, 1.105, 1.15, 1.3])
    prof = beyond.performance_profiles(known[known.env == "a"], ["sac-ce-oracle"], taus=taus, reps=REPS)
    h1 = prof[prof.horizon == 1]  # scores 1.06, 1.10, 1.10, 1.14
    np.testing.assert_allclose(h1["fraction"], [1.0, 1.0, 0.25, 0.0, 0.0])
    assert prof.groupby("horizon").size().tolist() == [5] * 5
    out = beyond.performance_profiles(synthetic, ["sac-ae-oracle"], reps=REPS, seed=9)
    grid = beyond.profile_taus(beyond.final_scores(synthetic, ["sac-ae-oracle"]))
    for h in (0, 3):  # (H = 10 has diverged seeds, which _end_scores does not handle)
        scores = _end_scores(synthetic, ["inverted_pendulum", "hopper"], "sac-ae-oracle", h)
        np.random.seed(9)
        point, interval = rly.create_performance_profile({"x": scores}, grid, reps=REPS)
        mine = out[out.horizon == h]
        np.testing.assert_allclose(mine["tau"], grid)
        np.testing.assert_allclose(mine["fraction"], point["x"], atol=1e-12)
        np.testing.assert_allclose(mine["lo"], interval["x"][0], atol=1e-12)
        np.testing.assert_allclose(mine["hi"], interval["x"][1], atol=1e-12)


def test_cost_table_known_answer(synthetic):
    timing = syn.timings(synthetic, flops=True)
    out = beyond.cost_table(synthetic, timing).set_index(["method", "horizon"])
    perf = ag.final_performance(synthetic).set_index(["method", "horizon"])
    cols = ["estimate", "score", "score_lo", "score_hi"]
    pd.testing.assert_frame_equal(out[cols], perf[cols])
    for (method, h), row in out.iterrows():
        expansion = parse_method(method)[1] if h else "none"
        assert row["seconds_per_transition"] == pytest.approx(syn.seconds_per_transition(expansion, h))
        assert row["flops_per_update"] == pytest.approx(1e6 * syn.seconds_per_transition(expansion, h) / 1e-4)
        assert row["n_timed"] == 2 and row["device"] == "NVIDIA H100"
    assert beyond.available_costs(timing) == ["seconds_per_transition", "flops_per_update"]
    # Without FLOPs, and with one env's H=3 run untimed: the mean is over the timed envs.
    partial = timing.drop(columns="flops_per_update")
    gone = synthetic.loc[(synthetic.env == "hopper") & (synthetic.horizon == 3), "key"].unique()
    partial = partial[~partial.key.isin(gone)]
    assert beyond.available_costs(partial) == ["seconds_per_transition"]
    out = beyond.cost_table(synthetic, partial).set_index(["method", "horizon"])
    assert out.loc[("sac-ce-oracle", 3), "n_timed"] == 1 and np.isnan(out.loc[("sac-ce-oracle", 3), "flops_per_update"])


def test_timing_records_give_seconds_per_transition():
    configs = [Config(env="hopper", budget="smoke"), Config(env="hopper", expansion="critic", horizon=3,
                                                            budget="smoke")]
    provs = {c.key: dict(compile_s=5.0, run_s=96.0 * c.seeds * c.total_steps, platform="cpu", cpu="Test CPU",
                         cpu_count=2) for c in configs[:1]}

    class Store:
        def has(self, c):
            return c.key in provs

        def provenance(self, c):
            return provs[c.key]
    timing = tidy.timing_records(Store(), configs)
    assert timing["total_steps"].tolist() == [configs[0].total_steps]
    assert beyond.seconds_per_transition(timing).tolist() == [96.0]


def _spread_seeds(final: float, spread: float) -> dict[int, list[float]]:
    """Four seeds whose last step is ``final`` -+ ``spread`` and -+ 2 ``spread``: IQM ``final``,
    winsorized [f - s, f - s, f + s, f + s], so Yuen's squared standard error is 2 s^2 (1 degree
    of freedom) and the interval of the difference of two such runs is +- t(0.975, 2) 2 s = 8.61 s."""
    ends = [final - 2 * spread, final - spread, final + spread, final + 2 * spread]
    return {i: [0.2 * e, 0.4 * e, 0.6 * e, e] for i, e in enumerate(ends)}


# Env 'a' (C = 10, s = 0.01 normalized: differences beyond 0.086 are told apart): CE rises to 1.21
# at H=5; H=3 (1.20) is not told apart from it, H=1 (1.10) is: saturates at H=3, best H=5. AE peaks
# at H=1 (0.10 above H=0) and collapses at H=10. Env 'b': CE still rising at H=10 (1.3 -> 1.5). DQN
# on 'breakout' (s = 0.1: differences beyond 0.86): flat, saturates at H=0.
SEPARABLE = {
    ("a", "sac", 0): _spread_seeds(10.0, 0.1),
    **{("a", "sac-ce-oracle", h): _spread_seeds(10 * v, 0.1) for h, v in {1: 1.10, 3: 1.20, 5: 1.21, 10: 1.19}.items()},
    **{("a", "sac-ae-oracle", h): _spread_seeds(10 * v, 0.1) for h, v in {1: 1.10, 3: 0.90, 10: 0.50}.items()},
    ("b", "sac", 0): _spread_seeds(10.0, 0.1),
    **{("b", "sac-ce-oracle", h): _spread_seeds(10 * v, 0.1) for h, v in {1: 1.1, 3: 1.2, 5: 1.3, 10: 1.5}.items()},
    **{("b", "sac-ae-oracle", h): _spread_seeds(10 * v, 0.1) for h, v in {1: 1.1, 3: 0.9, 10: 0.5}.items()},
    ("breakout", "dqn", 0): _spread_seeds(10.0, 1.0),
    **{("breakout", "dqn-ce-oracle", h): _spread_seeds(10 * v, 1.0) for h, v in {1: 1.0, 3: 0.98}.items()},
}


def test_saturating_horizon_known_answer():
    separable = make_table(SEPARABLE)
    out = beyond.saturating_horizon(separable, ["sac-ce-oracle", "sac-ae-oracle"])
    by = out.set_index(["env", "method"])
    a_ce = by.loc[("a", "sac-ce-oracle")]
    assert (a_ce["best"], a_ce["saturating"], a_ce["verdict"]) == (5, 3, HOLDS)
    assert a_ce["saturating_score"] == pytest.approx(1.2) and a_ce["horizons"] == "0, 1, 3, 5, 10"
    assert a_ce["best_hi"] - a_ce["best_score"] == pytest.approx(12.7062 * np.sqrt(2) * 0.01, rel=1e-4)
    a_ae = by.loc[("a", "sac-ae-oracle")]
    assert (a_ae["best"], a_ae["saturating"], a_ae["degrades"], a_ae["verdict"]) == (1, 1, True, HOLDS)
    assert a_ae["longest_hi"] == pytest.approx(0.5 - 1.1 + 4.302653 * 2 * 0.01, rel=1e-4)
    b_ce = by.loc[("b", "sac-ce-oracle")]
    assert (b_ce["best"], b_ce["saturating"], b_ce["verdict"]) == (10, 10, FAILS)
    assert (beyond.ALL_ENVS, "sac-ce-oracle") in by.index
    dqn = beyond.saturating_horizon(separable, ["dqn-ce-oracle"])
    assert dqn[["env", "saturating", "verdict"]].values.tolist() == [["breakout", 0, HOLDS]]
    text = narrative.saturating_horizon(out)
    assert "holds in 3 of 4 (env, method) pairs, does not hold in 1 and is not settled in 0" in text
    assert "It does not hold for CE (oracle) on B (H=10)." in text
    assert "**AE (oracle)** (paper: stops before H = 5, or gets worse for long horizons" in text


def test_a_gap_smaller_than_the_interval_of_the_difference_does_not_saturate():
    # the same runs with four times the spread (s = 0.04: differences up to 0.34 are not told
    # apart): CE in 'a' is not told apart from H = 0 at any H, so it saturates at H = 0
    wide = make_table({("a", "sac", 0): _spread_seeds(10.0, 0.4), ("a", "sac-ce-oracle", 1): _spread_seeds(11.0, 0.4),
                       ("a", "sac-ce-oracle", 5): _spread_seeds(12.1, 0.4)})
    sat = beyond.saturating_horizon(wide, ["sac-ce-oracle"]).set_index("env")
    assert sat.loc["a", ["best", "saturating", "verdict"]].tolist() == [5, 0, HOLDS]


# A grid cut per env, as the quick budget's: CE runs H = 10 in env 'a' only, AE runs in 'a' only.
# Over the envs each H has, H = 10 (1.6, from 'a' alone) would look best; over the envs CE has at
# every H (0, 1, 5) the best is H = 5.
UNEVEN = {
    ("a", "sac", 0): _seeds(10.0, 0.4),
    **{("a", "sac-ce-oracle", h): _seeds(10 * v, 0.4) for h, v in {1: 1.1, 5: 1.2, 10: 1.6}.items()},
    **{("a", "sac-ae-oracle", h): _seeds(10 * v, 0.4) for h, v in {1: 1.1, 5: 0.5}.items()},
    ("b", "sac", 0): _seeds(10.0, 0.1),
    **{("b", "sac-ce-oracle", h): _seeds(10 * v, 0.1) for h, v in {1: 1.1, 5: 1.2}.items()},
}


def test_an_aggregate_compares_a_method_over_the_same_envs_at_every_horizon():
    table = make_table(UNEVEN)
    perf = ag.final_performance(table, ["sac-ce-oracle", "sac-ae-oracle"]).set_index(["method", "horizon"])
    assert perf.loc[("sac-ce-oracle", 10), ["n_envs", "complete"]].tolist() == [1, False]
    assert perf.loc[("sac-ce-oracle", 10), "estimate"] == pytest.approx(1.6)
    assert perf.loc[[("sac-ce-oracle", h) for h in (0, 1, 5)], "complete"].all()
    assert perf.loc[[("sac-ce-oracle", h) for h in (0, 1, 5)], "n_envs"].tolist() == [2, 2, 2]
    # AE ran in 'a' only: its baseline is 'a''s alone, so that H = 0 and H > 0 average the same env
    assert perf.loc[[("sac-ae-oracle", h) for h in (0, 1, 5)], "n_envs"].tolist() == [1, 1, 1]
    assert perf.loc[[("sac-ae-oracle", h) for h in (0, 1, 5)], "complete"].all()
    sat = beyond.saturating_horizon(table, ["sac-ce-oracle", "sac-ae-oracle"]).set_index(["env", "method"])
    every = sat.loc[(beyond.ALL_ENVS, "sac-ce-oracle")]
    assert (every["horizons"], every["best"]) == ("0, 1, 5", 5)
    assert sat.loc[("a", "sac-ce-oracle"), "best"] == 10  # the env that ran it still shows it
    assert (beyond.ALL_ENVS, "sac-ae-oracle") not in sat.index  # one env: no aggregate row
    text = narrative.final_performance(perf.reset_index())
    assert "**CE (oracle)**: best at H=5 with" in text
    assert "H=10 ran in only 1 of its 2 envs: left out of this comparison" in text
    curves = ag.aggregate_curves(table, ["sac-ce-oracle"], reps=REPS).groupby("horizon")["complete"].all()
    assert curves.to_dict() == {0: True, 1: True, 5: True, 10: False}


@pytest.mark.parametrize("method, grid, saturating, degrades, verdict", [
    ("sac-ce-oracle", (0, 1, 3), 3, False, UNSETTLED),  # still rising where the grid ends, before H = 5
    ("sac-ce-oracle", (0, 1, 3), 0, False, HOLDS),
    ("sac-retrace", (0, 1, 3, 5, 10), 5, False, HOLDS),
    ("sac-ce-oracle", (0, 1, 3, 5, 10, 20, 30), 10, False, FAILS),
    ("sac-ce-ensemble", (0, 1, 3, 5, 10), 10, False, FAILS),  # still rising past H = 5
    ("sac-ae-oracle", (0, 3), 3, True, HOLDS),
    ("sac-ae-oracle", (0, 3), 3, False, UNSETTLED),
    ("sac-ae-oracle", (0, 1, 3, 5, 10), 5, False, FAILS),
    ("dqn-retrace", (0, 3), 3, False, FAILS),
    ("dqn-ce-oracle", (0, 1, 3), 0, False, HOLDS),
])
def test_paper_verdict(method, grid, saturating, degrades, verdict):
    assert beyond._paper_verdict(method, grid, saturating, degrades)[1] == verdict


def test_smoke_shaped_tables_never_raise():
    """What a smoke run gives: 2 seeds, H in (0, 3), one env, NaN returns, a method with H = 0 only."""
    import matplotlib

    matplotlib.use("Agg")
    from dimreturn.analysis import figures as F

    for t, methods, agent in (
            (syn.learning_curves(envs=("inverted_pendulum",), horizons=(0, 3), seeds=2, num_evals=3, rng_seed=3),
             list(syn.SAC_METHODS), "sac"),
            (syn.learning_curves(envs=("breakout",), methods=syn.DQN_METHODS, horizons=(0, 3), seeds=2,
                                 num_evals=3, rng_seed=3), list(syn.DQN_METHODS), "dqn")):
        t = t[~((t.method == methods[-1]) & (t.horizon > 0))].copy()  # the last method: H = 0 only
        t.loc[t.index[::7], "eval_return"] = np.nan
        timing = syn.timings(t)
        assert beyond.improvement_table(t, methods, reps=10)["method"].nunique() == len(methods) - 1
        assert not beyond.improvement_table(t, methods, reps=10, formatted=True).empty
        assert set(beyond.performance_profiles(t, methods, reps=10)["method"]) == set(methods)
        assert len(beyond.cost_table(t, timing, methods)) == 2 * len(methods) - 1
        untimed = beyond.cost_table(t, timing.iloc[:0], methods)  # no record has a timing
        assert untimed["seconds_per_transition"].isna().all() and (untimed["n_timed"] == 0).all()
        sat = beyond.saturating_horizon(t, methods)
        assert len(sat) == len(methods) - 1 and set(sat["env"]) == set(t["env"])
        assert narrative.saturating_horizon(sat).startswith("The saturating horizon")
        shown = methods[:-1]
        figs = [F.probability_of_improvement(t, shown, agent=agent, reps=10),
                F.performance_profiles(t, shown, agent=agent, reps=10),
                F.cost_of_return(t, timing, shown, agent=agent),
                F.cost_of_return(t, timing.iloc[:0], shown, agent=agent)]
        assert [len(f.axes) for f in figs] == [len(shown), len(shown), 1, 1]
        matplotlib.pyplot.close("all")
    empty = t[t.horizon == 0]
    assert beyond.improvement_table(empty).empty and beyond.saturating_horizon(empty).empty
    assert narrative.saturating_horizon(beyond.saturating_horizon(empty)).startswith("No expansion run")
