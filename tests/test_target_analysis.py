"""Q3 target-distribution analysis against hand computation on the toy linear system."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import wasserstein_distance

from dimreturn.rl import replay as rb
from dimreturn.config import Config, TargetAnalysis
from dimreturn.rl.models import Oracle
from dimreturn.rl.target_analysis import measure_batch, wasserstein_1
from dimreturn.rl.train import Train
from toy import LinearEnv


def test_wasserstein_matches_scipy():
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, y = rng.normal(size=50), rng.standard_t(3, size=50) + 1.0
        assert float(wasserstein_1(jnp.array(x), jnp.array(y))) == pytest.approx(wasserstein_distance(x, y), rel=1e-5)


def test_deterministic_targets_by_hand():
    """DDPG (deterministic policy) on deterministic dynamics: no variance over particles, and every
    Q^H and the Monte Carlo return equal their hand-rolled sums."""
    env = LinearEnv(limit=float("inf"))
    spec = TargetAnalysis(samples=4, particles=3, mc_horizon=6, horizons=(0, 1, 3, 6), chunk=4)
    cfg = Config("inverted_pendulum", agent="ddpg", budget="smoke", target_analysis=spec)
    tr = Train(cfg, env=env)
    rs = jax.jit(lambda k: tr.warmup(tr.init(k)))(jax.random.PRNGKey(1))
    batch = rb.sample(rs.replay, jax.random.PRNGKey(2), spec.samples)
    out = measure_batch(tr.agent, Oracle(env), rs.agent, rs.norm, batch, jax.random.PRNGKey(3), spec, cfg.gamma)
    p, norm, ag, g = rs.agent.params, rs.norm, tr.agent, cfg.gamma
    mu = lambda s: jnp.tanh(ag.policy_net.apply(p.target_policy, norm(s)))  # noqa: E731
    q_target = lambda s, a: float(ag.critic_net.apply(p.target_critic, norm(s), a).min())  # noqa: E731

    expected = {h: [] for h in spec.horizons}
    mc = []
    for i in range(spec.samples):
        s0, a0 = batch["obs"][i], batch["action"][i]
        expected[0].append(q_target(s0, a0))
        s, total, a = s0, 0.0, a0
        for t in range(spec.mc_horizon):
            s, r = env.sim_step(s, a)
            total += g**t * float(r)
            a = mu(s)
            if t + 1 in spec.horizons:  # Q^H = sum_{t<H} g^t r_t + g^H Q'(s_H, mu(s_H))
                expected[t + 1].append(total + g ** (t + 1) * q_target(s, a))
        mc.append(total)
    for h in spec.horizons:
        assert float(out[f"target_var_h{h}"]) == pytest.approx(0.0, abs=1e-6 * max(1.0, abs(np.mean(expected[h]))))
        assert float(out[f"target_mean_h{h}"]) == pytest.approx(np.mean(expected[h]), rel=1e-4)
        w = np.mean(np.abs(np.array(expected[h]) - np.array(mc)))
        assert float(out[f"wasserstein_h{h}"]) == pytest.approx(w, rel=1e-4, abs=1e-4)
    assert float(out["mc_return_mean"]) == pytest.approx(np.mean(mc), rel=1e-4)
    assert float(out["mc_return_var"]) == pytest.approx(0.0, abs=1e-4)
