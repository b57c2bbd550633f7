"""Every figure function draws from a synthetic table (smoke size, and with methods / envs /
horizons missing), with the expected axes and one labelled line per horizon; saving writes a
non-empty PNG and PDF."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

from dimreturn.analysis import figures as F  # noqa: E402
from dimreturn.analysis import synthetic as syn  # noqa: E402

REPS = 20
ENVS = ("inverted_pendulum", "hopper")
H = (0, 1, 3, 10)


def curves(ax) -> list[str]:
    """Labels of the data lines of an axes (reference lines have '_' labels)."""
    return [ln.get_label() for ln in ax.get_lines() if not ln.get_label().startswith("_")]


def points(ax) -> list[str]:
    return [c.get_label() for c in ax.containers if not str(c.get_label()).startswith("_")]


@pytest.fixture(scope="module")
def smoke():
    return syn.learning_curves(envs=ENVS, horizons=H, seeds=2, num_evals=6, rng_seed=1)


@pytest.fixture(autouse=True)
def _close():
    yield
    plt.close("all")


def test_learning_curves_grid_layout(smoke):
    fig = F.learning_curves_grid(smoke, reps=REPS)
    axes = fig.axes
    assert len(axes) == 5 * (1 + len(ENVS))
    grid = [axes[r * 3:(r + 1) * 3] for r in range(5)]
    for row in grid:
        assert row[0].get_facecolor()[:3] == pytest.approx(matplotlib.colors.to_rgb(F.AGG_FACE))
        for ax in row:
            assert curves(ax) == [f"H={h}" for h in H]
    assert grid[0][1].get_title() == "InvertedPendulum"
    assert "CE (oracle)" in grid[0][0].get_ylabel() and "AE (NN)" in grid[4][0].get_ylabel()
    legend_labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert legend_labels == ["H=0 (SAC)", "H=1", "H=3", "H=10"]


def test_learning_curves_grid_with_missing_methods_envs_horizons(smoke):
    t = smoke[smoke.method.isin(["sac", "sac-ce-oracle", "sac-retrace"])]
    t = t[~((t.env == "hopper") & (t.method == "sac-retrace"))]  # Retrace only on one env
    with pytest.warns(UserWarning, match="sac-ae-oracle"):
        fig = F.learning_curves_grid(t, rows=["sac-ce-oracle", "sac-retrace", "sac-ae-oracle"], horizons=[0, 3, 30],
                                     reps=REPS)
    assert len(fig.axes) == 2 * 3
    ce, rt = fig.axes[:3], fig.axes[3:]
    assert all(curves(ax) == ["H=0", "H=3"] for ax in ce)
    assert curves(rt[1]) == ["H=0", "H=3"] and curves(rt[2]) == ["H=0"]  # hopper: baseline only
    assert any(t.get_text() == "no expansion runs here" for t in rt[2].texts)


def test_curves_end_where_most_seeds_died():
    t = syn.learning_curves(envs=("inverted_pendulum",), methods=("sac-ae-oracle",), horizons=(0, 10), seeds=4,
                            num_evals=12, diverge=False)
    mid = sorted(t.step.unique())[5]
    t = t[~((t.horizon == 10) & (t.seed < 3) & (t.step > mid))]  # 3 of 4 seeds terminate at `mid`
    fig = F.learning_curves_grid(t, reps=REPS)
    for ax in fig.axes:
        (h10,) = [ln for ln in ax.get_lines() if ln.get_label() == "H=10"]
        (h0,) = [ln for ln in ax.get_lines() if ln.get_label() == "H=0"]
        assert h10.get_xdata()[-1] < h0.get_xdata()[-1]  # ends early ...
        assert len(ax.collections) >= 3  # ... marked with an x (bands + the marker)
    env_ax = fig.axes[1]
    assert [ln for ln in env_ax.get_lines() if ln.get_label() == "H=10"][0].get_xdata()[-1] == mid
    kept = F.learning_curves_grid(t, reps=REPS, min_alive=0.25)  # drawn to the end when 1 of 4 suffices
    assert [ln for ln in kept.axes[1].get_lines() if ln.get_label() == "H=10"][0].get_xdata()[-1] == t.step.max()


def test_one_env_one_horizon_smoke():
    t = syn.learning_curves(envs=("hopper",), methods=("sac-ce-oracle",), horizons=(0, 1), seeds=2, num_evals=2)
    fig = F.learning_curves_grid(t, reps=REPS)
    assert len(fig.axes) == 2 and all(curves(ax) == ["H=0", "H=1"] for ax in fig.axes)
    assert len(F.final_performance(t).axes) == 1


def test_final_performance_and_learning_speed(smoke):
    for fn in (F.final_performance, F.learning_speed):
        fig = fn(smoke)
        assert len(fig.axes) == 5
        assert [ax.get_title() for ax in fig.axes][:2] == ["SAC-CE (oracle)", "SAC-CE (NN)"]
        for ax in fig.axes:
            # the paper's statistic a point per H, the per-seed statistic beside it with its interval
            assert curves(ax) == [f"H={h}" for h in H]
            assert [c.get_label() for c in ax.containers] == ["_score"] * len(H)
            assert [t.get_text() for t in ax.get_xticklabels()] == [str(h) for h in H]
    ticks = [t.get_text() for t in F.learning_speed(smoke).axes[0].get_yticklabels()]
    assert ticks[-1] == "never"
    fig = F.final_performance(smoke, ["sac-retrace"], horizons=[0, 3])
    assert len(fig.axes) == 1 and curves(fig.axes[0]) == ["H=0", "H=3"]


def test_aggregated_and_discrete():
    d = syn.learning_curves(envs=("breakout", "freeway"), methods=syn.DQN_METHODS, horizons=(0, 1, 5), seeds=2,
                            num_evals=5)
    fig = F.discrete_aggregated(d, reps=REPS)
    assert len(fig.axes) == 2
    assert [ax.get_title() for ax in fig.axes] == ["DQN-CE (oracle)  (2 envs)", "DQN-Retrace  (2 envs)"]
    assert all(curves(ax) == ["H=0", "H=1", "H=5"] for ax in fig.axes)
    assert [t.get_text() for t in fig.legends[0].get_texts()][0] == "H=0 (DQN)"
    only_ce = F.discrete_aggregated(d[d.method != "dqn-retrace"], methods=["dqn-ce-oracle"], reps=REPS)
    assert len(only_ce.axes) == 1
    dd = syn.learning_curves(envs=ENVS, methods=("ddpg-ce-oracle", "ddpg-ae-oracle"), horizons=(0, 3), seeds=2,
                             num_evals=5)
    fig = F.aggregated_learning_curves(dd, reps=REPS)
    assert [ax.get_title().split()[0] for ax in fig.axes] == ["DDPG-CE", "DDPG-AE"]


def test_gradient_stats(smoke):
    fig = F.gradient_stats(smoke, "actor")
    assert len(fig.axes) == 2 * 2 * len(ENVS)  # (std, mean) x (oracle, NN) rows, one column per env
    assert "clipped at 1e+02" in fig._suptitle.get_text()
    for ax in fig.axes:
        assert ax.get_yscale() == "log"
        assert curves(ax) == [f"H={h}" for h in H]
        for ln in ax.get_lines():
            if not ln.get_label().startswith("_"):
                assert max(ln.get_ydata()) <= 1e2
    no_ae = F.gradient_stats(smoke[~smoke.method.str.contains("-ae-")], "actor")
    assert "no actor-expansion runs of SAC" in no_ae.axes[0].texts[0].get_text()
    crit = F.gradient_stats(smoke, "critic", envs=["hopper"], stats=("std",), clip=None)
    assert len(crit.axes) == 2 and "clipped" not in crit._suptitle.get_text()
    sel = F.selected_gradients(smoke, envs=("hopper", "walker2d"))  # walker2d absent: left out
    assert len(sel.axes) == 2 * 2 and "clipped at 1e+00" in sel._suptitle.get_text()
    for ln in sel.axes[2].get_lines():
        assert max(ln.get_ydata()) <= 1.0
    with pytest.raises(ValueError, match="kind"):
        F.gradient_stats(smoke, "model")


def test_target_distribution():
    t = syn.target_checkpoints(horizons=(0, 1, 5), checkpoints=6)
    fig = F.target_distribution(t)
    assert len(fig.axes) == 4
    assert curves(fig.axes[0]) == ["return"]
    assert all(curves(ax) == ["H=0", "H=1", "H=5"] for ax in fig.axes[1:])
    assert fig.axes[3].get_yscale() == "log"
    two = F.target_distribution(syn.target_checkpoints(horizons=(0, 3), checkpoints=4, envs=["hopper", "walker2d"]))
    assert len(two.axes) == 8
    with pytest.raises(ValueError, match="wasserstein"):
        F.target_distribution(t.drop(columns="wasserstein"))


def test_discount_ablation():
    d = syn.learning_curves(envs=("inverted_pendulum",), methods=("sac-ce-oracle",), horizons=(0, 1, 3), seeds=2,
                            num_evals=5, gammas=(0.9, 0.99))
    fig = F.discount_ablation(d)
    assert [ax.get_title() for ax in fig.axes] == ["γ = 0.9", "γ = 0.99"]
    assert all(curves(ax) == ["H=0", "H=1", "H=3"] for ax in fig.axes)


def test_compounding_error(smoke):
    fig = F.compounding_error(smoke)
    left, right = fig.axes
    assert curves(left) == ["InvertedPendulum", "Hopper"]
    assert points(right) == ["SAC-CE", "SAC-AE"]
    only_ce = F.compounding_error(smoke[~smoke.method.str.contains("ae")])
    assert points(only_ce.axes[1]) == ["SAC-CE"]
    none = F.compounding_error(smoke.drop(columns=[c for c in smoke if c.startswith("compounding")]))
    assert "no learned-model runs of SAC" in none.axes[0].texts[0].get_text()
    assert "no learned-model runs of DDPG" in F.compounding_error(smoke, agent="ddpg").axes[0].texts[0].get_text()


def test_save_writes_png_and_pdf(smoke, tmp_path):
    fig = F.final_performance(smoke, ["sac-ce-oracle"])
    paths = F.save(fig, tmp_path / "sub" / "final")
    assert [p.suffix for p in paths] == [".png", ".pdf"]
    assert all(p.exists() and p.stat().st_size > 1000 for p in paths)
    from matplotlib import image
    png = image.imread(paths[0])
    assert png.shape[1] >= 1.5 * fig.get_figwidth() * 100 * 0.9  # dpi >= 150 (tight bbox may trim a little)


def test_palette_is_stable_and_baseline_black():
    a = F.horizon_palette([0, 5, 30])
    b = F.horizon_palette([0, 1, 3, 5, 10, 20, 30])
    assert a[5] == b[5] and a[30] == b[30]
    assert a[0][:3] == (0.0, 0.0, 0.0)
    assert F.method_label("sac-ae-ensemble") == "SAC-AE (NN)" and F.method_label("dqn-retrace") == "DQN-Retrace"
    assert F._steps_fmt(1_000_000) == "1M" and F._steps_fmt(2500) == "2.5k"


def test_figure_from_a_stored_style_table(smoke):
    """The grid accepts the H = 0 rows under a method label too (not only under the agent)."""
    t = smoke[smoke.method.isin(["sac", "sac-retrace"])].copy()
    t.loc[t.horizon == 0, "method"] = "sac-retrace"
    fig = F.learning_curves_grid(t, reps=REPS)
    assert all(curves(ax) == [f"H={h}" for h in H] for ax in fig.axes)


def test_probability_of_improvement_and_performance_profiles(smoke):
    from dimreturn.analysis import beyond

    fig = F.probability_of_improvement(smoke, reps=REPS)
    assert [ax.get_title() for ax in fig.axes][:2] == ["SAC-CE (oracle)", "SAC-CE (NN)"]
    for ax in fig.axes:
        assert points(ax) == list(beyond.COMPARISONS)
        assert [t.get_text() for t in ax.get_xticklabels()] == [str(h) for h in H if h > 0]
    fig = F.performance_profiles(smoke, reps=REPS)
    assert len(fig.axes) == 5 and all(curves(ax) == [f"H={h}" for h in H] for ax in fig.axes)
    baseline_only = smoke[smoke.horizon == 0]
    for fn in (F.probability_of_improvement, F.performance_profiles):
        assert len(fn(baseline_only, reps=REPS).axes) == 1  # one "no runs" panel


def test_cost_of_return(smoke):
    timing = syn.timings(smoke, device="gpu: NVIDIA H100", flops=True)
    fig = F.cost_of_return(smoke, timing)
    assert len(fig.axes) == 2 and all(ax.get_xscale() == "log" for ax in fig.axes)
    assert points(fig.axes[0]) == ["CE (oracle)", "CE (NN)", "Retrace", "AE (oracle)", "AE (NN)", "H=0 (SAC)"]
    assert fig.axes[0].get_title() == "measured on gpu: NVIDIA H100"
    fig = F.cost_of_return(smoke, timing.drop(columns="flops_per_update"), ["sac-retrace"])
    assert len(fig.axes) == 1 and points(fig.axes[0]) == ["Retrace", "H=0 (SAC)"]


def test_a_grid_with_only_the_baseline_gets_a_panel_saying_so(smoke):
    baseline = smoke[smoke.method == "sac"]
    for draw in (F.learning_curves_grid, F.aggregated_learning_curves):
        fig = draw(baseline, agent="sac", title="SAC with particles per target")
        texts = [t.get_text() for ax in fig.axes for t in ax.texts]
        assert len(fig.axes) == 1 and any("no expansion runs (H > 0) in this build" in t for t in texts)
