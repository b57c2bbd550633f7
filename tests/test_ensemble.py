"""The learned ensemble: its loss by hand, its bounds, its member draw, its training inside the
compiled loop on a linear system, the compounding-error metric, and smoke runs of CE and AE."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from dimreturn.config import Config, EnsembleHyper
from dimreturn.rl.ensemble import (COMPOUNDING_HORIZONS, Ensemble, Holdout, gaussian_nll, mixture_nll,
                                open_loop_error, soft_bound, training_objective)
from dimreturn.rl.models import Oracle
from dimreturn.rl.train import Train
from toy import LinearEnv

ENSEMBLE_COLUMNS = ["model_loss", "model_nll", "model_mse"] + [f"compounding_error_h{h}" for h in COMPOUNDING_HORIZONS]


def test_nll_and_objective_by_hand():
    rng = np.random.default_rng(0)
    M, B, D = 2, 3, 2
    mean, logvar, y = rng.normal(size=(M, B, D)), rng.normal(size=(M, B, D)), rng.normal(size=(B, D))
    lo, hi = np.array([-10.0, -9.0]), np.array([0.5, 0.4])
    # Gaussian NLL against scipy's density, element by element.
    nll = np.asarray(gaussian_nll(mean[0], logvar[0], y))
    ref = -stats.norm.logpdf(y, mean[0], np.exp(0.5 * logvar[0])).sum(-1)
    np.testing.assert_allclose(nll, ref, rtol=1e-5)
    # MBPO's objective: mean over members and rows of sum_d (mu - y)^2 / var + log var, plus 0.01 (sum hi - sum lo).
    total = 0.0
    for m in range(M):
        for b in range(B):
            total += sum((mean[m, b, d] - y[b, d]) ** 2 / np.exp(logvar[m, b, d]) + logvar[m, b, d] for d in range(D))
    by_hand = total / (M * B) + 0.01 * (hi.sum() - lo.sum())
    got = training_objective(mean, logvar, np.broadcast_to(y, (M, B, D)), lo, hi, 0.01)
    assert float(got) == pytest.approx(by_hand, rel=1e-5)
    # The predictive mixture's NLL: -log of the average member density.
    dens = np.stack([stats.norm.pdf(y, mean[m], np.exp(0.5 * logvar[m])).prod(-1) for m in range(M)])
    np.testing.assert_allclose(np.asarray(mixture_nll(mean, logvar, y)), -np.log(dens.mean(0)), rtol=1e-5)


def test_logvar_soft_bounds_hold():
    lo, hi = jnp.float32(-10.0), jnp.float32(0.5)
    raw = jnp.linspace(-1e4, 1e4, 20001)
    lv = soft_bound(raw, lo, hi)
    assert float(lv.min()) >= -10.0 and float(lv.max()) <= 0.5 + float(jax.nn.softplus(lo - hi)) + 1e-6
    assert bool(jnp.all(jnp.diff(lv) >= 0))  # monotone: it bounds, never reorders
    assert float(soft_bound(jnp.float32(-3.0), lo, hi)) == pytest.approx(-3.0, abs=0.05)  # ~identity inside


def _ensemble(env=None, **overrides):
    cfg = Config("inverted_pendulum", expansion="critic", horizon=1, model="ensemble", budget="smoke")
    env = env or LinearEnv()
    return Ensemble(cfg, env, **overrides), env


def test_member_draw_is_uniform_and_bounds_hold_in_predictions():
    model, env = _ensemble()
    params, _ = model.init(jax.random.PRNGKey(0), env.obs_shape, env.action_size)
    D = model.out_size
    nets = params.weights["nets"]
    last = sorted(nets["params"])[-1]
    # member m predicts a change of exactly m in every dimension, with the smallest variance
    bias = jnp.concatenate([jnp.arange(model.members, dtype=jnp.float32)[:, None] * jnp.ones((1, D)),
                            jnp.full((model.members, D), -1e3)], axis=1)
    nets["params"][last] = {"kernel": jnp.zeros_like(nets["params"][last]["kernel"]), "bias": bias}
    params = params.replace(weights={**params.weights, "nets": nets})
    obs = jnp.zeros(env.obs_shape)
    action = jnp.zeros(env.action_size)
    n = 5000
    nxt, _, reward, _ = jax.jit(jax.vmap(lambda k: model.step(params, obs, action, k)))(
        jax.random.split(jax.random.PRNGKey(42), n))
    member = np.rint(np.asarray(nxt[:, 0])).astype(int)
    np.testing.assert_array_equal(member, np.rint(np.asarray(reward)).astype(int))  # one member per step
    counts = np.bincount(member, minlength=model.members)
    assert counts.sum() == n
    chi2 = stats.chisquare(counts)
    assert chi2.pvalue > 1e-3, counts
    # Extreme inputs and weights: log-variances stay inside the (learned) bounds.
    wild = jax.tree_util.tree_map(lambda x: 1e3 * x, params.weights["nets"])
    _, lv = model.predict(params.replace(weights={**params.weights, "nets": wild}), 1e3 * jnp.ones(env.obs_shape), action)
    assert float(lv.min()) >= model.hp.logvar_min_init - 1e-6
    assert float(lv.max()) <= model.hp.logvar_max_init + 1e-4


def test_holdout_rows_partition_the_buffer():
    h = Holdout(period=10, block=4)
    size = 173
    n_train, n_held = (int(x) for x in h.counts(jnp.int32(size)))
    held = np.asarray(h.held_out(jnp.arange(size)))
    assert (n_train, n_held) == (int((~held).sum()), int(held.sum()))
    np.testing.assert_array_equal(np.asarray(h.train_row(jnp.arange(n_train))), np.flatnonzero(~held))
    np.testing.assert_array_equal(np.asarray(h.held_row(jnp.arange(n_held))), np.flatnonzero(held))


def run_compiled(tr, executables, keys):
    """Run the compiled ``(start, advance)`` of ``tr`` from ``keys``: final state and record."""
    return tr.execute(executables, keys)


def seed_keys(n):
    return jax.vmap(jax.random.PRNGKey)(jnp.arange(n))


def test_linear_system_trained_in_loop_and_oracle_compounding_error_is_zero():
    """SAC-CE with the ensemble on s' = A s + B a: the model trained by the loop predicts one step
    ahead to a small held-out error, while a perfect model (the oracle) has zero compounding error."""
    env = LinearEnv(limit=float("inf"))
    cfg = Config("inverted_pendulum", expansion="critic", horizon=1, model="ensemble", budget="smoke",
                 seeds=1, min_replay=128, total_steps=128 + 200, ensemble=EnsembleHyper(pretrain_steps=300))
    tr = Train(cfg, env=env)
    final, res = run_compiled(tr, tr.compile(seed_keys(1)), seed_keys(1))
    m = res.metrics
    assert np.isfinite(m[["eval_return", "critic_loss", "actor_loss"] + ENSEMBLE_COLUMNS].to_numpy()).all()
    last = m.iloc[-1]
    # Held-out one-step error of the mixture mean, per dimension in units of the target std
    # (an untrained model scores about 1): the model explains > 90% of the one-step change,
    # although SAC keeps moving the data (the reward -|s'|^2 is not linear).
    assert last.model_mse < 0.1, last
    assert last.compounding_error_h1 < 0.15, last
    one = jax.tree_util.tree_map(lambda x: x[0], final)  # seed 0
    windows, valid = tr.model.held_out_starts(one.replay, jax.random.PRNGKey(0), 64, max(COMPOUNDING_HORIZONS))
    assert bool(valid.any())
    first = jax.tree_util.tree_map(lambda x: x[:, 0], windows)
    args = (env, one.norm, first["snapshot"], first["obs"], windows["action"], COMPOUNDING_HORIZONS,
            jax.random.PRNGKey(1), valid)
    perfect = open_loop_error(Oracle(env), None, *args)
    assert all(float(e) == 0.0 for e in perfect.values()), perfect
    learned = open_loop_error(tr.model, one.model, *args)
    assert all(float(e) > 0.0 for e in learned.values()), learned  # so the check above can fail


@pytest.mark.parametrize("agent,expansion", [("sac", "actor"), ("ddpg", "critic"), ("ddpg", "actor")])
def test_smoke_runs_with_the_ensemble(agent, expansion):
    """CE and AE with the ensemble (SAC-CE: the test above) finish with finite metrics, and a
    seed's curves depend on its key alone: rerunning the compiled program with the seeds'
    keys swapped swaps their tables exactly (one compile serves both runs)."""
    cfg = Config("inverted_pendulum", agent=agent, expansion=expansion, horizon=3, model="ensemble", budget="smoke")
    tr = Train(cfg, env=LinearEnv(limit=float("inf")))
    keys = seed_keys(cfg.seeds)
    executables = tr.compile(keys)

    def table(k):
        _, res = run_compiled(tr, executables, k)
        assert not res.diverged
        return res.metrics

    m = table(keys)
    assert len(m) == cfg.seeds * cfg.num_evals
    cols = ["eval_return", "critic_loss", "actor_loss"] + ENSEMBLE_COLUMNS
    assert np.isfinite(m[cols].to_numpy()).all(), m[cols]
    swapped = table(keys[::-1])
    for s in range(cfg.seeds):
        a = m[m.seed == s].drop(columns="seed").to_numpy()
        b = swapped[swapped.seed == cfg.seeds - 1 - s].drop(columns="seed").to_numpy()
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(m[m.seed == 0].critic_loss, m[m.seed == 1].critic_loss)  # seeds differ
