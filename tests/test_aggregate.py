"""Aggregation: normalization, IQM/IPR, rliable CIs, final performance, learning speed, diverged
seeds, tables. Hand-made tables with hand-computed values, and rliable called directly."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import scipy.stats
from rliable import library as rly
from rliable import metrics

from dimreturn.analysis import aggregate as ag
from dimreturn.analysis import synthetic as syn
from dimreturn.analysis import tables
from dimreturn.config import CONTINUOUS_ENVS, DISCRETE_ENVS, Config, parse_method

STEPS = [100, 200, 300, 400]


def make_table(spec: dict, steps=STEPS, gamma: float = 0.99) -> pd.DataFrame:
    """spec: {(env, method, H): {seed: [eval_return per step, possibly shorter = diverged]}}."""
    rows = []
    for (env, method, h), seeds in spec.items():
        agent, expansion, model = parse_method(method)
        for seed, values in seeds.items():
            for step, v in zip(steps, values):
                rows.append(dict(env=env, agent=agent, expansion=expansion, model=model, horizon=h, particles=1,
                                 gamma=gamma, budget="test", method=method, key=f"{env}|{method}|{h}|{gamma}",
                                 seed=seed, step=step, eval_return=float(v)))
    return pd.DataFrame(rows)


# Env A: baseline per-step IQM over 4 seeds (mean of the middle two) = 1.5, 5, 9, 8 -> C_A = 9.
# CE H=1: IQM = 2.5, 9, 10.5, 11 -> reaches 9 at step 200 (50 %), final 11/9.
# Env B: baseline IQM 5, 10, 20, 10 -> C_B = 20; CE H=1: IQM 2, 4, 10, 16 -> never (125 %), final 0.8.
HAND = {
    ("a", "sac", 0): {0: [0, 2, 6, 4], 1: [1, 4, 8, 8], 2: [2, 6, 10, 8], 3: [100, 8, 40, 9]},
    ("a", "sac-ce-oracle", 1): {0: [1, 8, 9, 9], 1: [2, 9, 9, 10], 2: [3, 9, 12, 12], 3: [4, 30, 12, 18]},
    ("b", "sac", 0): {s: [5, 10, 20, 10] for s in range(4)},
    ("b", "sac-ce-oracle", 1): {s: [2, 4, 10, 16] for s in range(4)},
}


@pytest.fixture
def hand():
    return make_table(HAND)


def test_iqm_matches_scipy_and_rliable():
    x = np.random.default_rng(0).normal(size=(9, 5, 7))
    np.testing.assert_allclose(ag.iqm(x, axis=0), scipy.stats.trim_mean(x, 0.25, axis=0), rtol=1e-12)
    np.testing.assert_allclose(ag.iqm(x[..., 0], axis=None), metrics.aggregate_iqm(x[..., 0]), rtol=1e-12)
    np.testing.assert_allclose(ag.iqm_over_time(x), [metrics.aggregate_iqm(x[..., t]) for t in range(7)], rtol=1e-12)
    y = x[:, 0, :].copy()
    y[[1, 4], 2] = np.nan
    expect = [scipy.stats.trim_mean(c[np.isfinite(c)], 0.25) for c in y.T]
    np.testing.assert_allclose(ag.nan_iqm(y), expect, rtol=1e-12)


def test_normalization_constants_by_hand(hand):
    c = ag.normalization_constants(hand, "sac")
    assert c.to_dict() == pytest.approx({"a": 9.0, "b": 20.0})
    n = ag.normalize(hand)
    row = n[(n.env == "a") & (n.method == "sac-ce-oracle") & (n.seed == 3) & (n.step == 400)]
    assert row["normalized_return"].item() == pytest.approx(18 / 9)


def test_normalization_rejects_nonpositive_baseline(hand):
    bad = hand.copy()
    bad.loc[(bad.env == "b") & (bad.method == "sac"), "eval_return"] *= -1
    with pytest.raises(ValueError, match=r"env 'b'.*<= 0"):
        ag.normalize(bad)
    zero = hand.copy()
    zero.loc[(zero.env == "b") & (zero.method == "sac"), "eval_return"] = 0.0
    with pytest.raises(ValueError, match="<= 0"):
        ag.final_performance(zero, ["sac-ce-oracle"])


def test_normalization_needs_a_baseline_in_every_env(hand):
    with pytest.raises(ValueError, match="env 'b' has no baseline"):
        ag.normalize(hand[~((hand.env == "b") & (hand.method == "sac"))])


def test_ambiguous_baseline_raises_and_selector_resolves(hand):
    both = pd.concat([hand, make_table({("a", "sac", 0): HAND[("a", "sac", 0)],
                                        ("b", "sac", 0): HAND[("b", "sac", 0)]}, gamma=0.9)])
    with pytest.raises(ValueError, match="matches 2 runs"):
        ag.normalization_constants(both, "sac")
    c = ag.normalization_constants(both, baseline={"agent": "sac", "horizon": 0, "gamma": 0.99})
    assert c["a"] == pytest.approx(9.0)


def test_baseline_selector_is_agent_specific(hand):
    ddpg = make_table({("a", "ddpg", 0): {s: [1, 2, 3, 3] for s in range(4)},
                       ("a", "ddpg-ce-oracle", 1): {s: [1, 3, 3, 6] for s in range(4)}})
    t = pd.concat([hand, ddpg])
    own = ag.final_performance(t, ["ddpg-ce-oracle"], envs=["a"])
    assert own.set_index("horizon").loc[1, "estimate"] == pytest.approx(6 / 3)  # by DDPG's own H = 0
    by_sac = ag.final_performance(t, ["ddpg-ce-oracle"], envs=["a"],
                                  baseline={"agent": "sac", "expansion": "none", "horizon": 0})
    assert by_sac.set_index("horizon").loc[1, "estimate"] == pytest.approx(6 / 9)


def test_final_performance_and_learning_speed_by_hand(hand):
    fp = ag.final_performance(hand, ["sac-ce-oracle"], per_env=True).set_index(["env", "horizon"])["final"]
    assert fp[("a", 1)] == pytest.approx(11 / 9) and fp[("b", 1)] == pytest.approx(0.8)
    assert fp[("a", 0)] == 1.0 and fp[("b", 0)] == 1.0  # the baseline's best IQM is 1 by construction
    ls = ag.learning_speed(hand, ["sac-ce-oracle"], per_env=True).set_index(["env", "horizon"])["percent"]
    assert ls[("a", 1)] == pytest.approx(50.0)  # IQM 9 = C_A at step 200 of 400
    assert ls[("b", 1)] == ag.NEVER_REACHED
    assert ls[("a", 0)] == pytest.approx(75.0) and ls[("b", 0)] == pytest.approx(75.0)
    agg = ag.final_performance(hand, ["sac-ce-oracle"]).set_index("horizon")
    assert agg.loc[1, "estimate"] == pytest.approx((11 / 9 + 0.8) / 2)
    assert agg.loc[0, "estimate"] == pytest.approx(1.0)
    # End-of-training score (4 steps: the window is the last one). A: CE seeds 9, 10, 12, 18 -> IQM 11,
    # baseline 4, 8, 8, 9 -> 8; B: 16 and 10 for every seed. Over C_A = 9, C_B = 20:
    assert agg.loc[1, "score"] == pytest.approx((11 / 9 + 0.8) / 2)
    assert agg.loc[0, "score"] == pytest.approx((8 / 9 + 0.5) / 2)
    assert agg.loc[1, "gain"] == pytest.approx((11 / 9 + 0.8) / 2 - (8 / 9 + 0.5) / 2)
    # Yuen, 4 seeds: A's CE winsorized 10, 10, 12, 12 (/9): s_w^2 = 4 / 3 / 81, d = 3 s_w^2 / 2 = 2 / 81;
    # B has no spread; weights 1/2: se = sqrt(2) / 18, 1 degree of freedom (t = 12.7062)
    assert agg.loc[1, "score_hi"] - agg.loc[1, "score"] == pytest.approx(12.7062 * np.sqrt(2) / 18, rel=1e-4)
    sp = ag.learning_speed(hand, ["sac-ce-oracle"]).set_index("horizon")
    assert sp.loc[1, "estimate"] == pytest.approx((50 + 125) / 2)
    assert sp.loc[0, "estimate"] == pytest.approx(75.0)
    # Each seed's own first crossing: A's CE seeds reach 9 at steps 300, 200, 200, 200 (75, 50, 50, 50 %:
    # IQM 50); B's never (125)
    assert sp.loc[1, "score"] == pytest.approx((50 + 125) / 2)
    assert ag.learning_speed(hand, ["sac-ce-oracle"], never_reached=110.0).set_index(
        "horizon").loc[1, "estimate"] == pytest.approx((50 + 110) / 2)
    assert ag.learning_speed(hand, ["sac-ce-oracle"], budget={"a": 800, "b": 400}, per_env=True
                             ).set_index(["env", "horizon"]).loc[("a", 1), "percent"] == pytest.approx(25.0)


def test_env_curves_iqm_and_ipr_by_hand(hand):
    c = ag.env_curves(hand, ["sac-ce-oracle"], envs=["a"])
    c1 = c[c.horizon == 1].set_index("step")
    assert c1["iqm"].tolist() == pytest.approx([2.5, 9, 10.5, 11])
    vals = np.array(list(HAND[("a", "sac-ce-oracle", 1)].values()), float)
    assert c1["lo"].tolist() == pytest.approx(np.percentile(vals, 5, axis=0))
    assert c1["hi"].tolist() == pytest.approx(np.percentile(vals, 95, axis=0))
    assert set(c.horizon) == {0, 1}  # the baseline is the H = 0 member of the family


def _smoke_scores(table, envs, method, horizon):
    """(seeds, envs, T) normalized scores built by hand with pandas, for rliable."""
    cols = []
    for env in envs:
        base = table[(table.env == env) & (table.method == "sac")].pivot(index="seed", columns="step",
                                                                           values="eval_return")
        c_env = scipy.stats.trim_mean(base.to_numpy(), 0.25, axis=0).max()
        run = table[(table.env == env) & (table.method == (method if horizon else "sac"))
                    & (table.horizon == horizon)]
        cols.append(run.pivot(index="seed", columns="step", values="eval_return").to_numpy() / c_env)
    return np.stack(cols, axis=1)


def test_aggregate_curves_equal_rliable_on_the_same_scores():
    envs = ("inverted_pendulum", "hopper")
    t = syn.learning_curves(envs=envs, methods=("sac-ce-oracle",), horizons=(0, 3), seeds=4, num_evals=8,
                            diverge=False)
    out = ag.aggregate_curves(t, ["sac-ce-oracle"], reps=60, seed=7)
    for h in (0, 3):
        scores = _smoke_scores(t, envs, "sac-ce-oracle", h)
        np.random.seed(7)
        point, interval = rly.get_interval_estimates(
            {"x": scores}, lambda s: np.array([metrics.aggregate_iqm(s[..., i]) for i in range(s.shape[-1])]),
            reps=60)
        mine = out[out.horizon == h]
        np.testing.assert_allclose(mine["iqm"], point["x"], rtol=1e-9)
        np.testing.assert_allclose(mine["lo"], interval["x"][0], rtol=1e-9)
        np.testing.assert_allclose(mine["hi"], interval["x"][1], rtol=1e-9)
        np.testing.assert_allclose(mine["progress"], 100 * np.arange(1, 9) / 8, rtol=1e-12)


def test_the_gain_over_h0_is_yuens_test_on_the_end_of_training_scores():
    t = syn.learning_curves(envs=("inverted_pendulum",), methods=("sac-ce-oracle",), horizons=(0, 3), seeds=5,
                            num_evals=20, diverge=False)
    out = ag.final_performance(t, ["sac-ce-oracle"]).set_index("horizon")
    scores = {h: _smoke_scores(t, ("inverted_pendulum",), "sac-ce-oracle", h)[:, 0, -2:].mean(axis=-1)
              for h in (0, 3)}  # 20 checkpoints: the last 2
    assert ag.final_window(20) == 2
    ref = scipy.stats.ttest_ind(scores[3], scores[0], trim=0.25, equal_var=False).confidence_interval(0.95)
    assert [out.loc[3, "gain_lo"], out.loc[3, "gain_hi"]] == pytest.approx([ref.low, ref.high], rel=1e-10)
    assert out.loc[3, "score"] == pytest.approx(scipy.stats.trim_mean(scores[3], 0.25), rel=1e-12)
    assert np.isnan(out.loc[0, "gain"])


def test_bootstrap_is_reproducible_and_leaves_the_global_rng_alone():
    t = syn.learning_curves(envs=("inverted_pendulum", "hopper"), methods=("sac-retrace",), horizons=(0, 1),
                            seeds=3, num_evals=6)
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    a = ag.aggregate_curves(t, reps=40, seed=0)
    assert np.array_equal(np.random.get_state()[1], before)
    b = ag.aggregate_curves(t, reps=40, seed=0)
    c = ag.aggregate_curves(t, reps=40, seed=1)
    pd.testing.assert_frame_equal(a, b)
    assert not np.allclose(a["lo"], c["lo"])


def test_rliable_ignores_random_state_which_is_why_we_seed_globally():
    """Guard: rliable 1.2.0 draws from numpy's global RNG. If this starts failing, rliable
    honours random_state and interval_estimate could pass one instead."""
    x = np.random.default_rng(0).normal(size=(6, 3))
    f = lambda s: np.array([metrics.aggregate_iqm(s)])  # noqa: E731
    with pytest.warns(FutureWarning):
        r1 = rly.get_interval_estimates({"x": x}, f, reps=30, random_state=np.random.RandomState(1))[1]["x"]
    with pytest.warns(FutureWarning):
        r2 = rly.get_interval_estimates({"x": x}, f, reps=30, random_state=np.random.RandomState(1))[1]["x"]
    assert not np.allclose(r1, r2)


def test_diverged_seeds_zero_last_and_alive():
    spec = {("a", "sac", 0): {s: [1, 2, 3, 4] for s in range(4)},
            ("a", "sac-ae-oracle", 10): {0: [1, 2, 3, 4], 1: [1, 2], 2: [1, 2, 3, 4]}}  # seed 3: no rows at all
    t = make_table(spec)
    (rc,) = [r for r in ag.run_curves(t, ["sac-ae-oracle"]) if r.horizon == 10]
    np.testing.assert_array_equal(rc.values[1], [1, 2, 0, 0])
    np.testing.assert_array_equal(rc.values[3], [0, 0, 0, 0])
    np.testing.assert_array_equal(rc.alive[1], [True, True, False, False])
    assert not rc.alive[3].any()
    (last,) = [r for r in ag.run_curves(t, ["sac-ae-oracle"], diverged="last") if r.horizon == 10]
    np.testing.assert_array_equal(last.values[1], [1, 2, 2, 2])
    c = ag.env_curves(t, ["sac-ae-oracle"], horizons=[10]).set_index("step")
    assert c["alive"].tolist() == [0.75, 0.75, 0.5, 0.5]
    # IQM of [0, 0, 3, 3] at step 300 under 'zero'; survivors only under 'drop'.
    assert c.loc[300, "iqm"] == pytest.approx(1.5)
    d = ag.env_curves(t, ["sac-ae-oracle"], horizons=[10], diverged="drop").set_index("step")
    assert d.loc[300, "iqm"] == pytest.approx(3.0)
    # Final performance counts the failures as 0.
    fp = ag.final_performance(t, ["sac-ae-oracle"], per_env=True).set_index("horizon")["final"]
    assert fp[10] == pytest.approx(2.0 / 4)  # per-step IQM 1, 2, 1.5, 2; C = 4
    with pytest.raises(ValueError, match="diverged"):
        ag.final_performance(t, ["sac-ae-oracle"], diverged="drop")


def test_aggregated_alive_fraction_and_unequal_seeds():
    t = syn.learning_curves(envs=("inverted_pendulum", "hopper"), methods=("sac-ae-oracle",), horizons=(0, 10),
                            seeds=4, num_evals=8, rng_seed=2)
    a = ag.aggregate_curves(t, reps=20)
    assert a.loc[a.horizon == 0, "alive"].eq(1.0).all()
    assert (a.loc[a.horizon == 10, "alive"].diff().dropna() <= 0).all()
    fewer = t[~((t.env == "inverted_pendulum") & (t.seed == 3))]  # 3 seeds there, 4 on hopper
    with pytest.raises(ValueError, match="same number of seeds"):
        ag.aggregate_curves(fewer, reps=5)


def test_ambiguous_runs_raise_and_select_keeps_the_baseline():
    t = syn.learning_curves(envs=("inverted_pendulum",), methods=("sac-ce-oracle",), horizons=(0, 1), seeds=2,
                            num_evals=4)
    more = syn.learning_curves(envs=("inverted_pendulum",), methods=("sac-ce-oracle",), horizons=(1,), seeds=2,
                               num_evals=4, particles=30)
    both = pd.concat([t, more[more.horizon > 0]])
    with pytest.raises(ValueError, match="particles"):
        ag.env_curves(both, ["sac-ce-oracle"])
    sel = ag.select(both, particles=30)
    assert set(sel.horizon) == {0, 1} and set(sel.loc[sel.horizon > 0, "particles"]) == {30}
    assert len(ag.env_curves(sel, ["sac-ce-oracle"]))


def test_final_performance_gap_is_zero_for_identical_runs():
    t = syn.learning_curves(envs=("inverted_pendulum", "hopper"), methods=("sac-ce-oracle",), horizons=(0, 1, 3),
                            seeds=3, num_evals=6, diverge=False)
    twin = t[t.horizon > 0].assign(method="sac-ce-ensemble", model="ensemble",
                                   key=lambda d: d["key"] + "-ens")
    g = ag.final_performance_gap(pd.concat([t, twin]), "sac-ce-oracle", "sac-ce-ensemble")
    assert g["horizon"].tolist() == [1, 3]
    assert np.allclose(g["estimate"], 0.0)
    assert (g["lo"] <= 0).all() and (g["hi"] >= 0).all()


def test_model_gaps_pair_each_expansion_with_its_learned_model_only_where_both_ran():
    t = syn.learning_curves(envs=("inverted_pendulum",), methods=("sac-ce-oracle", "sac-ae-oracle"), horizons=(0, 1, 3),
                            seeds=3, num_evals=6, diverge=False)
    ce_nn = t[(t.horizon > 0) & (t.method == "sac-ce-oracle")].assign(method="sac-ce-ensemble", model="ensemble",
                                                                      key=lambda d: d["key"] + "-ens")
    both = pd.concat([t, ce_nn])
    assert ag.model_pairs(both) == [("sac-ce-oracle", "sac-ce-ensemble")]  # AE has no learned-model runs
    assert ag.model_pairs(both, "ddpg") == []
    gaps = ag.model_gaps(both)
    assert list(gaps) == ["SAC-CE"]
    assert gaps["SAC-CE"]["horizon"].tolist() == [1, 3] and np.allclose(gaps["SAC-CE"]["estimate"], 0.0)


def test_final_model_fit_is_the_iqm_over_seeds_at_each_runs_last_checkpoint():
    t = make_table({("a", "sac-ce-ensemble", 1): {s: [0, 0, 0, 0] for s in range(4)},
                    ("a", "sac", 0): {s: [0, 0, 0, 0] for s in range(4)}})
    nll = {0: 9.0, 1: 2.0, 2: 4.0, 3: -50.0}  # last checkpoint; IQM over 4 seeds = mean of the middle two = 3
    t["model_nll"] = np.where(t.step == STEPS[-1], t.seed.map(nll), 1e6)  # earlier checkpoints must not count
    t["model_mse"] = np.where(t.step == STEPS[-1], t.seed.map({0: 1.0, 1: np.nan, 2: 3.0, 3: 2.0}), 1e6)
    fit = ag.final_model_fit(t)
    assert fit.index.tolist() == [("a", "sac-ce-ensemble", 1)]  # the oracle-free baseline has no model
    assert fit.loc[("a", "sac-ce-ensemble", 1), "model_nll"] == pytest.approx(3.0)
    assert fit.loc[("a", "sac-ce-ensemble", 1), "model_mse"] == pytest.approx(2.0)  # finite values 1, 2, 3: IQM 2
    assert ag.final_model_fit(t[t.method == "sac"]).empty


# ----- tables ---------------------------------------------------------------------------------
def test_hyperparameter_table_comes_from_the_config():
    raw = tables.hyperparameter_table(formatted=False)
    assert list(raw.columns) == ["InvertedPendulum", "Cartpole SwingUp", "Hopper", "Walker2d", "HalfCheetah"]
    assert list(raw.index[:10]) == [label for label, _ in tables._PAPER_ROWS]
    for env, col in zip(CONTINUOUS_ENVS, raw.columns):
        cfg = Config(env=env, budget="paper")
        assert raw.loc["discount γ", col] == cfg.gamma
        assert raw.loc["min replay size", col] == cfg.min_replay
        assert raw.loc["minibatch size", col] == cfg.batch_size
        assert raw.loc["policy learning rate", col] == cfg.continuous.actor_lr
        assert raw.loc["action repeat", col] == cfg.action_repeat
    fmt = tables.hyperparameter_table()
    assert fmt.loc["min replay size", "Hopper"] == "2^16"
    assert fmt.loc["policy learning rate", "Hopper"] == "3e-4"
    assert fmt.loc["model: ensemble members", "Hopper"] == "5"
    quick = tables.hyperparameter_table(budget="quick", formatted=False)
    assert quick.loc["env steps (collected transitions)", "Hopper"] == Config(env="hopper", budget="quick").total_steps
    dqn = tables.hyperparameter_table(DISCRETE_ENVS, formatted=False)
    assert dqn.loc["learning rate", "Breakout"] == Config(env="breakout", agent="dqn").dqn.lr
    with pytest.raises(ValueError, match="mix"):
        tables.hyperparameter_table(["hopper", "breakout"])


def test_computation_time_table_layout():
    rec = syn.computation_records(envs=("inverted_pendulum", "hopper", "walker2d"), horizons=(0, 1, 5), seeds=3)
    tab = tables.computation_time_table(rec, formatted=False)
    assert list(tab.columns) == [0, 1, 5]
    assert list(tab.index.get_level_values("group").unique()) == ["InvertedPendulum", "Hopper & Walker2d"]
    assert list(tab.loc["InvertedPendulum"].index) == ["SAC-CE (oracle)", "SAC-AE (oracle)", "SAC-Retrace"]
    assert (tab[0].loc["InvertedPendulum"] == 360.0).all()  # the baseline fills H = 0 of every method
    hw = rec[(rec.env.isin(["hopper", "walker2d"])) & (rec.method == "sac-retrace") & (rec.horizon == 5)]
    assert tab.loc[("Hopper & Walker2d", "SAC-Retrace"), 5] == pytest.approx(hw.run_s.mean())
    per_seed = tables.computation_time_table(rec, formatted=False, per_seed=True, include_compile=True)
    assert per_seed.loc[("InvertedPendulum", "SAC-CE (oracle)"), 0] == pytest.approx((360 + 10) / 3)
    assert tables.computation_time_table(rec).loc[("InvertedPendulum", "SAC-CE (oracle)"), 0] == "6m"
    two = pd.concat([rec, rec.assign(device="cpu")])
    assert tables.computation_time_table(two).index.names == ["device", "group", "method"]


@pytest.mark.parametrize("s, text", [(45, "45s"), (360, "6m"), (4800, "1h20m"), (7200, "2h"), (1_000_800, "278h"),
                                     (float("nan"), "–")])
def test_format_duration(s, text):
    assert tables.format_duration(s) == text


def test_by_horizon_reads_a_result_table_one_column_per_horizon():
    """Cells by hand; a cell without a row stays empty rather than disappearing."""
    t = pd.DataFrame({"env": ["a", "a", "a", "b", "b"], "method": ["m", "m", "m", "m", "n"],
                      "horizon": [0, 1, 1, 0, 1], "iqm": [1.0, 2.0, 5.0, 3.0, 4.0]})
    peak = ag.by_horizon(t, "iqm", index=("env", "method"), agg="max")
    assert list(peak.columns) == [0, 1]
    assert peak.loc[("a", "m"), 1] == 5.0 and peak.loc[("b", "m"), 0] == 3.0
    assert np.isnan(peak.loc[("b", "n"), 0])
    mean = ag.by_horizon(t, "iqm", index=("env",))
    assert mean.loc["a", 1] == 3.5 and mean.loc["b", 1] == 4.0
