"""The probes' columns as pseudo-runs (analysis.tidy.probe_runs) and the figures that read them."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from dimreturn.analysis import aggregate as ag
from dimreturn.analysis import figures as fg
from dimreturn.analysis import tidy


def probed_run(env="hopper", seeds=(0, 1, 2), steps=(100, 200, 300), horizons=(0, 1, 3)):
    """A plain SAC run whose probes measured at the last two of three checkpoints: the value of
    each probe is a known function of (model, H, seed, step)."""
    rows = []
    for seed in seeds:
        for i, step in enumerate(steps):
            row = dict(key="k" + env, method="sac", env=env, agent="sac", expansion="none", model=None, horizon=0,
                       particles=1, gamma=0.99, budget="quick", seed=seed, step=step, eval_return=10.0 * i,
                       actor_grad_std=0.5)  # the run's own (in-training) actor gradient
            for m, scale in (("oracle", 1.0), ("ensemble", 10.0)):
                for h in horizons:
                    probed = i > 0
                    row[f"probe_actor_grad_std_{m}_h{h}"] = (scale * (h + 1) + seed + step / 1000) if probed else np.nan
                    row[f"probe_target_var_{m}_h{h}"] = (h + 1) * scale if probed else np.nan
                    row[f"probe_target_bias_{m}_h{h}"] = -h * scale if probed else np.nan
            rows.append(row)
    return pd.DataFrame(rows)


def test_each_probe_becomes_the_pseudo_run_of_the_agent_it_reproduces():
    runs = probed_run()
    grads = tidy.probe_runs(runs, "actor_grad_std")
    assert set(grads["source"]) == {"probe"}
    assert set(zip(grads["method"], grads["horizon"])) == {("sac", 0), ("sac-ae-oracle", 1), ("sac-ae-oracle", 3),
                                                           ("sac-ae-ensemble", 1), ("sac-ae-ensemble", 3)}
    assert set(grads["step"]) == {200, 300}  # the unprobed checkpoint is not a point of any curve
    one = grads[(grads["method"] == "sac-ae-ensemble") & (grads["horizon"] == 3) & (grads["seed"] == 2)
                & (grads["step"] == 300)]
    assert one["actor_grad_std"].tolist() == [10.0 * 4 + 2 + 0.3]
    assert (one[["expansion", "model"]].values.tolist() == [["actor", "ensemble"]])
    base = grads[grads["horizon"] == 0]
    assert len(base) == 3 * 2 and (base["method"] == "sac").all() and base["model"].isna().all()
    # The in-training column of the plain run does not leak into the pseudo-runs.
    assert not (grads["actor_grad_std"] == 0.5).any()
    # The figures and statistics of the expansion runs read them as they are.
    assert ag.present_methods(grads, "sac", "actor") == ["sac-ae-oracle", "sac-ae-ensemble"]
    targets = tidy.probe_runs(runs, "target_var")
    assert set(targets.loc[targets["horizon"] > 0, "method"]) == {"sac-ce-oracle", "sac-ce-ensemble"}
    with pytest.raises(ValueError, match="probe = 'nope' is not allowed; allowed: actor_grad_std"):
        tidy.probe_runs(runs, "nope")


def test_a_table_without_probes_gives_no_pseudo_run_and_the_figures_say_so():
    plain = probed_run().filter(regex="^(?!probe_)")
    empty = tidy.probe_runs(plain, "target_var")
    assert empty.empty and "target_var" in empty
    fig = fg.probe_targets(empty, tidy.probe_runs(plain, "target_bias"))
    assert "no run of this build measured the probes" in fig.axes[0].texts[0].get_text()


def test_the_target_figure_draws_each_model_from_h0_with_the_mean_over_seeds():
    runs = pd.concat([probed_run("hopper"), probed_run("halfcheetah")], ignore_index=True)
    fig = fg.probe_targets(tidy.probe_runs(runs, "target_var"), tidy.probe_runs(runs, "target_bias"))
    panels = [ax for ax in fig.axes if ax.get_title()]
    assert [ax.get_title() for ax in panels] == ["Hopper", "HalfCheetah"]
    var_lines = {ln.get_label(): ln for ln in panels[0].get_lines()}
    # variance (H + 1) * scale from H = 0 (the model-free one-step target: 1 for both models)
    np.testing.assert_allclose(var_lines["oracle"].get_ydata(), [1.0, 2.0, 4.0])
    np.testing.assert_allclose(var_lines["learned model (NN)"].get_xdata(), [0, 1, 3])
    np.testing.assert_allclose(var_lines["learned model (NN)"].get_ydata(), [1.0, 20.0, 40.0])


def test_the_gradient_figure_draws_the_probe_against_h_per_model():
    runs = probed_run("hopper")
    fig = fg.probe_gradients(tidy.probe_runs(runs, "actor_grad_std"))
    (panel,) = [ax for ax in fig.axes if ax.get_title()]
    lines = {ln.get_label(): ln for ln in panel.get_lines()}
    # per seed the mean over the two probed checkpoints (0.2, 0.3): scale (H + 1) + seed + 0.25; mean over seeds 0-2
    np.testing.assert_allclose(lines["oracle"].get_ydata(), [1.0 + 1.25, 2.0 + 1.25, 4.0 + 1.25])
    np.testing.assert_allclose(lines["learned model (NN)"].get_ydata(), [1.0 + 1.25, 20.0 + 1.25, 40.0 + 1.25])
    assert panel.get_yscale() == "log" and list(panel.get_xticks()) == [0, 1, 3]


def test_a_horizon_that_overflowed_is_marked_at_the_top_not_drawn():
    """Through the ensemble at H = 3 one seed's probe is inf: the ensemble's line ends at H = 1
    (its mean there as before), a hollow triangle marks H = 3 at the panel's top, and the legend
    says what it means; the oracle's line is whole."""
    runs = probed_run("hopper")
    runs.loc[(runs["seed"] == 1) & (runs["step"] == 300), "probe_actor_grad_std_ensemble_h3"] = np.inf
    fig = fg.probe_gradients(tidy.probe_runs(runs, "actor_grad_std"))
    (panel,) = [ax for ax in fig.axes if ax.get_title()]
    lines = {ln.get_label(): ln for ln in panel.get_lines()}
    np.testing.assert_allclose(lines["oracle"].get_ydata(), [1.0 + 1.25, 2.0 + 1.25, 4.0 + 1.25])
    np.testing.assert_allclose(lines["learned model (NN)"].get_ydata(), [1.0 + 1.25, 20.0 + 1.25, np.nan])
    (marker,) = [ln for ln in panel.get_lines() if ln.get_marker() == "^"]
    assert list(marker.get_xdata()) == [3] and list(marker.get_ydata()) == [0.97]
    assert "overflowed (inf) in a seed" in [t.get_text() for t in fig.legends[0].get_texts()]


def test_the_probes_give_the_actor_gradient_finding_a_verdict_of_their_own():
    """F5 from the probes alone: where the probed std is 4^H times a seed's own scale, it grows
    ×64 from H = 0 to 3 on both envs and the finding holds there; where it falls with H it does
    not hold; the AE runs' own finding has nothing to measure."""
    from dimreturn.analysis import findings

    grads = tidy.probe_runs(pd.concat([probed_run("hopper"), probed_run("halfcheetah")], ignore_index=True),
                            "actor_grad_std")
    none = grads.iloc[:0]
    growing = grads.assign(actor_grad_std=4.0 ** grads["horizon"] * (1 + 0.05 * grads["seed"]))
    found = findings.gradients(none, none, probes=growing)
    probed = found["Actor gradients, SAC-AE, probes"]
    assert probed.verdict == findings.HOLDS, probed.evidence
    assert probed.envs == ("hopper", "halfcheetah")
    assert found["Actor gradients, SAC-AE"].verdict == findings.UNMEASURED
    falling = grads.assign(actor_grad_std=0.5 ** grads["horizon"] * (1 + 0.05 * grads["seed"]))
    assert findings.gradients(none, none, probes=falling)["Actor gradients, SAC-AE, probes"].verdict == findings.FAILS
