"""The checkpoint probes of Q4 and Q5 (dimreturn.rl.probes) against hand computation: the
actor-expansion gradient's std against central finite differences of the objective rolled out
by hand in float64, the critic-expansion target's variance and bias against their closed form
on a linear-Gaussian system, the config's validation, and a smoke run with probes."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dimreturn.config import Config, ContinuousHyper, Probes
from dimreturn.envs.base import EnvState
from dimreturn.rl import replay as rb
from dimreturn.rl.probes import CheckpointProbes
from dimreturn.rl.train import Train
from programs import compiled_program
from toy import LinearEnv

HIDDEN = (8,)  # small networks: the finite differences perturb every policy parameter


def _probed_run(env, horizons, models=("oracle",), samples=4, particles=2, mc_horizon=8, micro_batch=None):
    spec = Probes(samples=samples, particles=particles, mc_horizon=mc_horizon, horizons=horizons, models=models,
                  gradient_batches=1, fit_steps=4, chunk=samples, micro_batch=micro_batch)
    cfg = Config("inverted_pendulum", agent="ddpg", budget="smoke", continuous=ContinuousHyper(hidden=HIDDEN),
                 probes=spec)
    tr = Train(cfg, env=env)
    rs = jax.jit(lambda k: tr.warmup(tr.init(k)))(jax.random.PRNGKey(1))
    return tr, rs


# ----- the actor-expansion gradient ----------------------------------------------------------
def _mlp(params, x):
    """flax's Dense stack (ReLU between layers) in float64."""
    layers = [params[f"Dense_{i}"] for i in range(len(params))]
    for layer in layers[:-1]:
        x = np.maximum(x @ layer["kernel"] + layer["bias"], 0.0)
    return x @ layers[-1]["kernel"] + layers[-1]["bias"]


def _as_numpy(tree):
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), tree)


def _actor_loss_by_hand(policy, critic, env, mean, std, obs0, horizon, gamma):
    """Minus eq:h_step_actor_loss of DDPG through the linear system, divided by H + 1 as the
    agents' is: ``-(1/(H+1)) mean_b [sum_{t<H} gamma^t r_t + gamma^H min_i Q_i(s_H, mu(s_H))]``."""
    A, B = np.asarray(env.A, np.float64), np.asarray(env.B, np.float64)
    norm = lambda s: (s - mean) / std  # noqa: E731
    mu = lambda s: np.tanh(_mlp(policy["params"], norm(s)))  # noqa: E731
    total = 0.0
    for s in obs0:
        ret = 0.0
        for t in range(horizon):
            a = mu(s)
            s = A @ s + B @ a
            ret += gamma**t * (-np.sum(s**2) - 0.1 * np.sum(a**2))
        x = np.concatenate([norm(s), mu(s)])
        q = min(_mlp(critic["params"][f"q{i}"], x)[0] for i in range(2))
        total += ret + gamma**horizon * q
    return -total / len(obs0) / (horizon + 1)


@pytest.mark.parametrize("micro_batch", [None, 2])
def test_actor_gradient_std_matches_finite_differences(micro_batch):
    """DDPG on the deterministic linear system: the probe's std over all policy parameters of
    the gradient of actor expansion's objective, at H = 0, 1 and 3, against the std of a central
    finite-difference gradient of that objective computed by hand in float64; the same whether
    the minibatch of 6 is differentiated at once or in chunks of 2 (``micro_batch``)."""
    env = LinearEnv(limit=float("inf"))
    horizons = (0, 1, 3)
    tr, rs = _probed_run(env, horizons, micro_batch=micro_batch)
    batch = CheckpointProbes.sample(rs.probe, rs.replay, jax.random.PRNGKey(2), 6)
    got = tr.probes.actor_gradient_std(tr.agent, rs.agent, {"oracle": None}, rs.norm, batch, jax.random.PRNGKey(3))

    p = _as_numpy(rs.agent.params)
    mean, std = np.asarray(rs.norm.mean, np.float64), np.asarray(rs.norm.std, np.float64)
    obs0 = np.asarray(batch["obs"], np.float64)
    leaves, treedef = jax.tree_util.tree_flatten(p.policy)
    eps = 1e-6
    for h in horizons:
        grads = []
        for i, leaf in enumerate(leaves):
            for j in np.ndindex(leaf.shape):
                def loss(delta):
                    moved = [x.copy() for x in leaves]
                    moved[i][j] += delta
                    return _actor_loss_by_hand(jax.tree_util.tree_unflatten(treedef, moved), p.critic, env, mean,
                                               std, obs0, h, tr.config.gamma)
                grads.append((loss(eps) - loss(-eps)) / (2 * eps))
        want = np.std(np.array(grads))  # over all parameters, as grad_stats (ddof 0)
        assert want > 1e-3, h  # a gradient worth comparing
        assert float(got[f"probe_actor_grad_std_oracle_h{h}"]) == pytest.approx(want, rel=2e-4), h


# ----- the critic-expansion target -----------------------------------------------------------
class NoisyLinearEnv(LinearEnv):
    """``s' = A s + B a + sigma eps``, ``eps ~ N(0, I)`` from the state's key; reward ``c . s'``;
    no termination: every target and return is Gaussian with a closed-form mean and variance."""

    def __init__(self, sigma: float):
        super().__init__(limit=float("inf"))
        self.sigma = sigma
        self.c = jnp.array([1.0, -0.5, 0.25])

    def step(self, state, action):
        k_noise, k_next = jax.random.split(state.key)
        s = self.A @ state.sim + self.B @ action + self.sigma * jax.random.normal(k_noise, self.obs_shape)
        t = state.t + 1
        return EnvState(sim=s, obs=s, reward=self.c @ s, terminated=jnp.zeros((), bool),
                        truncated=t >= self.episode_steps, t=t, key=k_next)


def _gaussian_return(env, s0, a0, steps, gamma):
    """Mean and variance of ``sum_{t < steps} gamma^t c . s_{t+1}`` when ``a_0`` is given and
    every later action is zero: ``s_{t+1} = m_{t+1} + sigma sum_{k <= t} A^{t-k} eps_k`` with
    ``m_1 = A s_0 + B a_0``, ``m_{t+1} = A m_t``."""
    A, B, c = (np.asarray(x, np.float64) for x in (env.A, env.B, env.c))
    m, mean = A @ s0 + B @ a0, 0.0
    for t in range(steps):
        mean += gamma**t * c @ m
        m = A @ m
    # the noise of step k reaches every later reward: its weight w_k = sum_{t >= k} gamma^t (A^{t-k})^T c
    var = 0.0
    for k in range(steps):
        w = sum(gamma**t * np.linalg.matrix_power(A, t - k).T @ c for t in range(k, steps))
        var += env.sigma**2 * np.sum(w**2)
    return mean, var


def test_target_variance_and_bias_match_the_closed_form():
    """The policy's action is zero (zero weights, tanh(0)) and the critic a constant b (zero
    weights, output bias b), so the CE target at H is ``sum_{t<=H} gamma^t c . s_{t+1} +
    gamma^{H+1} b`` and the Monte Carlo return the same sum up to mc_horizon - 1 without b: the
    probe's variance over particles (expected (P-1)/P times the variance, jnp.var's), bias and
    Monte Carlo statistics against their closed form, within four standard errors of the
    particle estimates."""
    env = NoisyLinearEnv(sigma=0.3)
    horizons, T, N, P, b = (0, 1, 3, 7), 8, 32, 512, 2.0
    tr, rs = _probed_run(env, horizons, samples=N, particles=P, mc_horizon=T)
    zero = lambda tree: jax.tree_util.tree_map(jnp.zeros_like, tree)  # noqa: E731
    critic = zero(rs.agent.params.critic)
    critic = {"params": {q: {**layers, f"Dense_{len(HIDDEN)}": {**layers[f"Dense_{len(HIDDEN)}"],
                                                                "bias": jnp.full((1,), b)}}
                         for q, layers in critic["params"].items()}}
    params = rs.agent.params.replace(policy=zero(rs.agent.params.policy), target_policy=zero(rs.agent.params.policy),
                                     critic=critic, target_critic=critic)
    agent_state = rs.agent.replace(params=params)
    batch = CheckpointProbes.sample(rs.probe, rs.replay, jax.random.PRNGKey(2), N)
    got = jax.jit(lambda k: tr.probes.targets(tr.agent, agent_state, {"oracle": None}, rs.norm, batch, k))(
        jax.random.PRNGKey(3))

    g, shrink = tr.config.gamma, (P - 1) / P
    mc = [_gaussian_return(env, np.asarray(s, np.float64), np.asarray(a, np.float64), T, g)
          for s, a in zip(batch["obs"], batch["action"])]
    mc_var = mc[0][1]  # the variance does not depend on the start
    mc_mean = np.mean([m for m, _ in mc])
    assert float(got["probe_mc_return_mean"]) == pytest.approx(mc_mean, abs=4 * np.sqrt(mc_var / (N * P)))
    assert float(got["probe_mc_return_var"]) == pytest.approx(shrink * mc_var, rel=4 * np.sqrt(2 / (N * (P - 1))))
    for h in horizons:
        targets = [_gaussian_return(env, np.asarray(s, np.float64), np.asarray(a, np.float64), h + 1, g)
                   for s, a in zip(batch["obs"], batch["action"])]
        var = targets[0][1]
        bias = np.mean([m + g ** (h + 1) * b - m_mc for (m, _), (m_mc, _) in zip(targets, mc)])
        assert float(got[f"probe_target_var_oracle_h{h}"]) == pytest.approx(
            shrink * var, rel=4 * np.sqrt(2 / (N * (P - 1)))), h
        assert float(got[f"probe_target_bias_oracle_h{h}"]) == pytest.approx(
            bias, abs=4 * np.sqrt((var + mc_var) / (N * P))), h


# ----- the config ----------------------------------------------------------------------------
SMOKE = Probes.for_budget("smoke")


@pytest.mark.parametrize("change, field", [
    (dict(horizons=(0, 8)), "probes.horizons"),  # the CE target at 8 takes 9 > mc_horizon steps
    (dict(horizons=()), "probes.horizons"),
    (dict(horizons=(1, 1)), "probes.horizons"),
    (dict(models=("nn",)), "probes.models"),
    (dict(samples=0), "probes.samples"),
    (dict(gradient_batches=1.5), "probes.gradient_batches"),
    (dict(fit_steps=0), "probes.fit_steps"),
    (dict(micro_batch=3), "probes.micro_batch"),  # does not divide the smoke batch of 16
    (dict(micro_batch=0), "probes.micro_batch"),
    (dict(every=0), "probes.every"),
])
def test_bad_probe_settings_name_the_field_the_value_and_what_is_allowed(change, field):
    bad = dataclasses.replace(SMOKE, **change)
    value = repr(next(iter(change.values())))
    with pytest.raises(ValueError, match=rf"'{field}' = {__import__('re').escape(value)} is not allowed; allowed: "):
        Config("inverted_pendulum", budget="smoke", probes=bad)


def test_probes_belong_to_runs_that_train_no_model_on_continuous_envs():
    with pytest.raises(ValueError, match=r"'probes' = .* allowed: None with critic or actor expansion"):
        Config("inverted_pendulum", expansion="critic", horizon=3, budget="smoke", probes=SMOKE)
    with pytest.raises(ValueError, match=r"'probes' = .* allowed: None for discrete envs"):
        Config("breakout", agent="dqn", budget="smoke", probes=SMOKE)
    assert Config("inverted_pendulum", expansion="retrace", horizon=3, budget="smoke", probes=SMOKE).probes == SMOKE
    # without the ensemble nothing is fitted: fit_steps is not read
    Config("inverted_pendulum", budget="smoke", probes=dataclasses.replace(SMOKE, fit_steps=0, models=("oracle",)))


def test_probes_are_part_of_the_key_only_when_set_and_survive_a_round_trip():
    plain = Config("inverted_pendulum", budget="smoke")
    probed = plain.replace(probes=SMOKE)
    assert probed.key != plain.key and Config("inverted_pendulum", budget="smoke", probes=None).key == plain.key
    assert Config.from_dict(probed.to_dict()) == probed and Config.from_dict(probed.to_dict()).key == probed.key


# ----- a run with probes ---------------------------------------------------------------------
def test_the_probes_measure_at_every_every_th_checkpoint_and_at_the_last():
    from dimreturn.rl.probes import probed

    assert [i for i in range(1, 51) if probed(5, i, 50)] == list(range(5, 51, 5))
    assert [i for i in range(1, 11) if probed(3, i, 10)] == [3, 6, 9, 10]
    assert all(probed(1, i, 7) for i in range(1, 8))
    assert bool(probed(4, jnp.int32(8), 9)) and not bool(probed(4, jnp.int32(7), 9))


def test_a_smoke_run_with_probes_adds_finite_columns_and_trains_on_the_same_numbers():
    """InvertedPendulum at smoke with the smoke probes (``every = 2``): every documented column,
    NaN at the first of the two checkpoints (not probed) and finite at the last; the training
    metrics those of the same run without probes (same keys for training: the probes' are
    folded out apart), equal to float32 rounding (XLA rounds the larger program's updates
    otherwise, see dimreturn.rl.probes)."""
    probed = Config("inverted_pendulum", budget="smoke", probes=SMOKE)
    # the book's smoke runs (the probes grid's and sac_main's baseline), lowered as their kernels
    # lower them: one compile of each in the session's cache
    result = compiled_program(probed)[1]()
    plain = compiled_program(Config("inverted_pendulum", budget="smoke"))[1]()
    expected = {"probe_mc_return_mean", "probe_mc_return_var", "probe_model_loss", "probe_model_nll",
                "probe_model_mse"}
    for model in SMOKE.models:
        for h in SMOKE.horizons:
            expected |= {f"probe_actor_grad_std_{model}_h{h}", f"probe_target_var_{model}_h{h}",
                         f"probe_target_bias_{model}_h{h}"}
    table = result.metrics
    assert {c for c in table.columns if c.startswith("probe_")} == expected
    assert SMOKE.every == probed.num_evals == 2
    first = table["step"] == table["step"].min()
    assert np.isnan(table.loc[first, sorted(expected)].to_numpy()).all()
    assert np.isfinite(table.loc[~first, sorted(expected)].to_numpy()).all()
    assert len(table) == len(plain.metrics) == probed.seeds * probed.num_evals
    # at H = 0 the objective and the target use no model: one number for every model
    for kind in ("actor_grad_std", "target_var", "target_bias"):
        np.testing.assert_array_equal(table[f"probe_{kind}_oracle_h0"], table[f"probe_{kind}_ensemble_h0"])
    for col in plain.metrics.columns:
        np.testing.assert_allclose(table[col].to_numpy(), plain.metrics[col].to_numpy(), rtol=1e-5, atol=1e-7,
                                   err_msg=col)


class PlanarLinearEnv(LinearEnv):
    """:class:`LinearEnv` with a fourth observation that every state holds at exactly 0, as
    planar motion holds three of Hopper's."""

    def __init__(self):
        super().__init__(dim=4, limit=float("inf"))
        self.A = self.A.at[-1, :].set(0.0).at[:, -1].set(0.0)
        self.B = self.B.at[-1, :].set(0.0)

    def reset(self, key):
        state = super().reset(key)
        s = state.sim.at[-1].set(0.0)
        return state.replace(sim=s, obs=s)


def test_a_dimension_the_data_holds_constant_leaves_the_ensembles_gradient_the_size_of_the_oracles():
    """Actor expansion through the fitted ensemble on a system with a constant observation: the
    ensemble's draw in that dimension is its noise, not 0, and the agent's normaliser must not
    blow it up (it did, by its 1e-6 floor: 1e4 times the oracle's gradient std at H = 1 on
    Hopper). The data's constant standardises as 1 (as the model's target scale has it), and the
    gradient std through the ensemble (4 fit steps) stays within a factor 30 of the oracle's at
    H = 1 (1000 times with the floor of 1e-6)."""
    env = PlanarLinearEnv()
    tr, rs = _probed_run(env, (0, 1), models=("oracle", "ensemble"))
    assert float(jnp.abs(rb.fields(rs.replay)["obs"][..., -1]).max()) == 0.0  # the data holds it constant
    assert float(rs.norm.std[-1]) == pytest.approx(1.0, abs=1e-5)

    @jax.jit
    def gradient_stds(rs):  # the fit and the gradient probe of CheckpointProbes.measure, without its targets
        k_fit, k_batch, k_grad = jax.random.split(jax.random.PRNGKey(2), 3)
        fitted, _ = tr.probes.ensemble.pretrain(rs.probe.ensemble, rs.probe.ensemble_opt, rs.norm, rs.replay, k_fit)
        batch = CheckpointProbes.sample(rs.probe, rs.replay, k_batch, 8)
        return tr.probes.actor_gradient_std(tr.agent, rs.agent, {"oracle": None, "ensemble": fitted}, rs.norm,
                                            batch, k_grad)

    got = gradient_stds(rs)
    oracle, ensemble = float(got["probe_actor_grad_std_oracle_h1"]), float(got["probe_actor_grad_std_ensemble_h1"])
    assert oracle > 1e-3 and 1 / 30 < ensemble / oracle < 30, (oracle, ensemble)
