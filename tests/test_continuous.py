"""SAC/DDPG targets and objectives against independent computations on a toy linear system."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dimreturn.rl import replay as rb
from dimreturn.config import Config
from dimreturn.rl.factories import make_agent
from dimreturn.rl.train import SEED_AXIS, Train
from toy import LinearEnv


def warm(config, env=None):
    """A Train and one seed's runner state after warm-up (replay filled, normaliser set)."""
    tr = Train(config, env=env or LinearEnv())
    rs = jax.jit(lambda k: tr.warmup(tr.init(k)))(jax.random.PRNGKey(3))
    return tr, rs


def batch_of(tr, rs, key, size=8):
    return jax.tree_util.tree_map(lambda x: x[:, 0], rb.sample_windows(rs.replay, key, size, 1))


@pytest.mark.parametrize("expansion,horizon", [("none", 0), ("critic", 2), ("retrace", 2)])
def test_critic_targets_carry_no_gradient(expansion, horizon):
    """With the target critic tied to the critic, the gradient equals that of a constant target."""
    cfg = Config("inverted_pendulum", agent="sac", expansion=expansion, horizon=horizon, budget="smoke")
    tr, rs = warm(cfg)
    ag = tr.agent
    p = rs.agent.params
    k_b, k_t = jax.random.split(jax.random.PRNGKey(0))
    batch = rb.sample_windows(rs.replay, k_b, 8, ag.window)
    if expansion != "retrace":
        batch = jax.tree_util.tree_map(lambda x: x[:, 0], batch)

    def with_target(critic):  # the agent's state with this target critic
        return rs.agent.replace(params=p.replace(target_critic=critic))

    def tied(critic):  # the critic also appears inside the target
        return ag.critic_loss(critic, with_target(critic), None, rs.norm, batch, k_t)[0]

    y, _ = ag.critic_target(with_target(p.critic), None, rs.norm, batch, k_t)
    first = jax.tree_util.tree_map(lambda x: x[:, 0], batch) if expansion == "retrace" else batch

    def constant(critic):
        q = ag.critic_net.apply(critic, rs.norm(first["obs"]), first["action"])
        return 0.5 * jnp.mean((q - y[:, None]) ** 2)

    g_tied, g_const = jax.grad(tied)(p.critic), jax.grad(constant)(p.critic)
    leaves = jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda a, b: jnp.abs(a - b).max(), g_tied, g_const))
    assert max(float(x) for x in leaves) < 1e-6
    # ... and the target does depend on the target critic (so the test above can fail).
    dy = jax.grad(lambda c: ag.critic_target(with_target(c), None, rs.norm, batch, k_t)[0].sum())(p.critic)
    assert max(float(jnp.abs(x).max()) for x in jax.tree_util.tree_leaves(dy)) > 0


@pytest.mark.parametrize("horizon", [1, 3])
def test_ddpg_critic_expansion_target_by_hand(horizon):
    """Deterministic policy and dynamics: the CE target is the discounted sum along the oracle
    rollout of the target policy from the real next state, plus the target critic's bootstrap."""
    env = LinearEnv(limit=float("inf"))  # no terminations
    cfg = Config("inverted_pendulum", agent="ddpg", expansion="critic", horizon=horizon, budget="smoke")
    tr, rs = warm(cfg, env)
    ag, p, norm = tr.agent, rs.agent.params, rs.norm
    batch = batch_of(tr, rs, jax.random.PRNGKey(1))
    y, _ = ag.critic_target(rs.agent, None, norm, batch, jax.random.PRNGKey(2))

    mu = lambda s: jnp.tanh(ag.policy_net.apply(p.target_policy, norm(s)))  # noqa: E731
    gamma = cfg.gamma
    for i in range(batch["reward"].shape[0]):
        s = batch["next_obs"][i]
        total = float(batch["reward"][i])
        for t in range(1, horizon + 1):
            a = mu(s)
            s, r = env.sim_step(s, a)
            total += gamma**t * float(r)
        q = ag.critic_net.apply(p.target_critic, norm(s), mu(s)).min()
        total += gamma ** (horizon + 1) * float(q)
        assert float(y[i]) == pytest.approx(total, rel=1e-4, abs=1e-4)


@pytest.mark.parametrize("agent", ["sac", "ddpg"])
def test_actor_expansion_gradient_matches_finite_differences(agent):
    """The AE gradient back-propagates through the model: compare with central differences (x64)."""
    with jax.enable_x64(True):
        env = LinearEnv(limit=float("inf"))
        cfg = Config("inverted_pendulum", agent=agent, expansion="actor", horizon=3, budget="smoke")
        tr, rs = warm(cfg, env)
        ag = tr.agent
        to64 = lambda t: jax.tree_util.tree_map(lambda x: x.astype(jnp.float64) if x.dtype == jnp.float32 else x, t)  # noqa: E731
        p = to64(rs.agent.params)
        norm = to64(rs.norm)
        batch = to64(batch_of(tr, rs, jax.random.PRNGKey(5), 4))
        key = jax.random.PRNGKey(7)
        loss = lambda pp: ag.actor_loss(pp, p, None, norm, batch, key)[0]  # noqa: E731
        g = jax.grad(loss)(p.policy)
        direction = jax.tree_util.tree_map(lambda x: jax.random.normal(jax.random.PRNGKey(x.size), x.shape, x.dtype), p.policy)
        analytic = sum(float((a * d).sum()) for a, d in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(direction)))
        eps = 1e-6
        plus = jax.tree_util.tree_map(lambda x, d: x + eps * d, p.policy, direction)
        minus = jax.tree_util.tree_map(lambda x, d: x - eps * d, p.policy, direction)
        numeric = (float(loss(plus)) - float(loss(minus))) / (2 * eps)
        assert analytic == pytest.approx(numeric, rel=1e-5, abs=1e-8)
        # The expanded objective differs from the H = 0 one (the model is really used).
        plain = Config("inverted_pendulum", agent=agent, budget="smoke")
        tr0 = Train(plain, env=env)
        assert abs(float(loss(p.policy)) - float(tr0.agent.actor_loss(p.policy, p, None, norm, batch, key)[0])) > 1e-6


class PoisonedAgent:
    """Wraps the agent that the config names: from step ``at`` on, seed 0's ``metric`` (default
    its critic loss) is NaN, and so is every parameter its update returns (an injected
    divergence). Its constructor is an agent factory (``functools.partial`` sets ``at``)."""

    def __init__(self, config, env, model, at, metric="critic_loss"):
        self.inner, self.at, self.metric = make_agent(config, env, model), at, metric

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def update(self, state, model, norm, replay, key, step):
        new, metrics = self.inner.update(state, model, norm, replay, key, step)
        poison = (jax.lax.axis_index(SEED_AXIS) == 0) & (step >= self.at)
        metrics[self.metric] = jnp.where(poison, jnp.nan, metrics[self.metric])
        new = new.replace(params=jax.tree_util.tree_map(lambda x: jnp.where(poison, jnp.nan, x), new.params))
        return new, metrics


def test_divergence_terminates_only_that_seed():
    cfg = Config("inverted_pendulum", agent="sac", budget="smoke", num_evals=4, total_steps=32 + 64)
    at = 48
    tr = Train(cfg, env=LinearEnv(), make_agent=functools.partial(PoisonedAgent, at=at))
    res = tr.run(progress=False)
    fate = {s.seed: s for s in res.seeds}
    assert fate[0].status == "diverged" and fate[0].reason == "non-finite loss" and fate[0].terminated_at == at
    assert fate[1].status == "ok"
    m = res.metrics
    assert m[m.seed == 0].step.max() <= at < m[m.seed == 1].step.max()
    assert len(m[m.seed == 1]) == cfg.num_evals
    assert np.isfinite(m[m.seed == 1].critic_loss).all()


@pytest.mark.parametrize("at", [40, 48])  # inside and at the end of the first log interval
def test_a_diverged_seed_gets_back_the_agent_it_had_at_the_start_of_that_interval(at):
    """The poisoned (NaN) updates are undone at the end of the log interval they begin in:
    seed 0 has the finite agent of that interval's start at every interval's end after it,
    while seed 1 trains on."""
    cfg = Config("inverted_pendulum", agent="sac", budget="smoke", num_evals=4, total_steps=32 + 64)
    # Warm-up 32 transitions, then intervals of 16: the first interval's updates are at 33..48.
    tr = Train(cfg, env=LinearEnv(), make_agent=functools.partial(PoisonedAgent, at=at, metric="actor_grad_std"))
    keys = tr.keys()
    start, advance = tr.compile(keys)
    rs = start(keys)
    before = jax.tree_util.tree_map(np.asarray, rs.agent.params)
    after = []
    for _ in range(tr.schedule.num_intervals):
        rs, _ = advance(rs)
        after.append(jax.tree_util.tree_map(np.asarray, rs.agent.params))
    assert int(rs.reason[0]) == 2 and int(rs.terminated_at[0]) == at and int(rs.reason[1]) == 0
    leaves = [jax.tree_util.tree_leaves(p) for p in (before, after[0], after[-1])]
    assert len(leaves[0]) == len(leaves[1]) > 0
    for b, a, c in zip(*leaves):
        for x in (a, c):  # the diverged seed: the agent of the first interval's start
            np.testing.assert_array_equal(x[0], b[0])
        assert not np.array_equal(a[1], b[1])  # the other seed learns
    fate = {s.seed: s for s in tr.execute((start, advance), keys)[1].seeds}
    assert fate[0].status == "diverged" and fate[0].reason == "non-finite gradient" and fate[0].terminated_at == at
    assert fate[1].status == "ok"


def test_the_gradient_std_flags_an_update_before_a_parameter_can_overflow():
    """Why no parameter is checked (``Train.update``): a finite gradient element whose square
    overflows float32 already makes the gradient's std non-finite; NaN and inf elements make
    every statistic non-finite."""
    from dimreturn.rl.train_utils import grad_stats

    grads = {"w": jnp.zeros((16, 16)), "b": jnp.zeros(16)}

    def stats(x):
        return {k: bool(jnp.isfinite(v)) for k, v in grad_stats({**grads, "b": grads["b"].at[3].set(x)}).items()}

    assert stats(1e3) == {"mean": True, "abs_mean": True, "std": True}
    assert stats(1e20) == {"mean": True, "abs_mean": True, "std": False}
    assert stats(jnp.inf) == {"mean": False, "abs_mean": False, "std": False}
    assert stats(jnp.nan) == {"mean": False, "abs_mean": False, "std": False}


def test_the_gradient_statistics_are_those_of_all_parameters_as_one_vector():
    """``grad_stats`` sums leaf by leaf; the numbers are numpy's over the concatenated gradient
    (in float64), for leaves of different shapes, sizes and offsets."""
    from dimreturn.rl.train_utils import grad_stats

    k = jax.random.split(jax.random.PRNGKey(3), 3)
    grads = {"w": 0.01 * jax.random.normal(k[0], (64, 32)) + 0.003, "b": jax.random.normal(k[1], (32,)) - 0.5,
             "head": {"w": 2.0 * jax.random.normal(k[2], (5, 7))}}
    flat = np.concatenate([np.asarray(x, np.float64).ravel() for x in jax.tree_util.tree_leaves(grads)])
    stats = grad_stats(grads)
    assert float(stats["mean"]) == pytest.approx(flat.mean(), rel=1e-5)
    assert float(stats["abs_mean"]) == pytest.approx(np.abs(flat).mean(), rel=1e-5)
    assert float(stats["std"]) == pytest.approx(flat.std(), rel=1e-5)


def _tanh_gaussian_log_prob(mean, std, raw):
    """log density of ``tanh(u)``, ``u ~ N(mean, std^2)`` (diagonal), in float64."""
    mean, std, raw = (np.asarray(x, np.float64) for x in (mean, std, raw))
    gauss = -0.5 * (((raw - mean) / std) ** 2 + np.log(2 * np.pi)) - np.log(std)
    return float(np.sum(gauss - np.log1p(-np.tanh(raw) ** 2)))


@pytest.mark.parametrize("agent", ["sac", "ddpg"])
def test_retrace_target_on_replay_windows_matches_the_recursive_definition(agent):
    """eq:n_step_retrace in its recursive form, backwards along each replayed window:
    ``G_t = r_t + gamma (V(s_{t+1}) + c_{t+1} (G_{t+1} - Q'(s_{t+1}, a_{t+1})))``, ``G_H = r_H + gamma V(s_{H+1})``;
    a termination at ``t`` leaves ``G_t = r_t``, a truncation ``G_t = r_t + gamma V(s_{t+1})`` of the real
    next observation. ``c_t = min(1, pi(a_t|s_t) / mu(a_t|s_t))`` from the replayed ``obs[t]`` (the
    agent may read ``next_obs[t-1]``), pi in float64 from the policy's mean and std; ``V`` is the
    agent's value function (the SAC target of ``test_critic_targets_carry_no_gradient``) with the
    same key, as SAC's ``V`` is one action sample."""
    H = 4
    env = LinearEnv(limit=2.0, episode_steps=6)  # windows with terminations and truncations
    cfg = Config("inverted_pendulum", agent=agent, expansion="retrace", horizon=H, budget="smoke")
    tr, rs = warm(cfg, env)
    ag, p, norm = tr.agent, rs.agent.params, rs.norm
    w = jax.device_get(rb.sample_windows(rs.replay, jax.random.PRNGKey(1), 64, H + 1))
    key = jax.random.PRNGKey(2)
    v = np.asarray(ag.value(p, p.target_critic, norm, jnp.asarray(w["next_obs"]), key), np.float64)
    q = np.asarray(ag.critic_net.apply(p.target_critic, norm(jnp.asarray(w["obs"])), jnp.asarray(w["action"])).min(-1),
                   np.float64)
    mean, std = (np.asarray(x) for x in ag.dist(p.policy if agent == "sac" else p.target_policy,
                                                   norm(jnp.asarray(w["obs"]))))
    # A behaviour density that makes pi/mu = exp(-u), u ~ U(-1, 1): half the ratios clipped at 1
    # (uniform warm-up actions alone give ratios of 1e-30 for DDPG's narrow noise).
    offsets = np.random.default_rng(0).uniform(-1, 1, w["log_prob"].shape)
    w["log_prob"] = np.asarray([[_tanh_gaussian_log_prob(mean[i, t], std[i, t], w["raw_action"][i, t]) + offsets[i, t]
                                 for t in range(H + 1)] for i in range(offsets.shape[0])], np.float32)
    y = np.asarray(ag.retrace_target(p, norm, jax.tree_util.tree_map(jnp.asarray, w), key))
    gamma, kinds, traces = cfg.gamma, set(), []
    for i in range(y.shape[0]):
        ends = [t for t in range(H + 1) if w["terminated"][i, t] or w["truncated"][i, t]]
        last = ends[0] if ends else H
        kinds.add("terminated" if ends and w["terminated"][i, last] else "truncated" if ends else "full")
        g = float(w["reward"][i, last])
        if not w["terminated"][i, last]:
            g += gamma * v[i, last]
        for t in range(last - 1, -1, -1):
            c = min(1.0, np.exp(_tanh_gaussian_log_prob(mean[i, t + 1], std[i, t + 1], w["raw_action"][i, t + 1])
                                - float(w["log_prob"][i, t + 1])))
            traces.append(c)
            g = float(w["reward"][i, t]) + gamma * (v[i, t] + c * (g - q[i, t + 1]))
        assert float(y[i]) == pytest.approx(g, rel=1e-4, abs=1e-4), (i, last)
    assert kinds == {"terminated", "truncated", "full"}, kinds
    assert min(traces) < 0.9 and max(traces) == 1.0  # some ratios clipped, some not
