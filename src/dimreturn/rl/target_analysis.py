"""Q3 of the paper: how the horizon shapes the distribution of ``Q^H`` targets.

At a checkpoint of a SAC (or DDPG) run, for replayed pairs ``(s, a)``: ``P`` particles of the
H-step target ``Q^H(s, a)`` (``eq:n_step_q``, oracle rollouts of the current policy, target
critic at ``s_H``) for every horizon, against ``P`` particles of the Monte Carlo return
``Q^inf(s, a)`` (rollouts of ``mc_horizon`` steps, no bootstrap). Reported per horizon, averaged
over the pairs: the Wasserstein-1 distance between the two particle sets, and the mean and
variance over particles of the targets (``fig:sac_h_target_wasserstein`` rows 2-4).

Every H shares one set of rollouts (``Q^H`` for all H are prefixes of one ``max(H)``-step
trajectory, as ``eq:n_step_q`` reads them); the Monte Carlo particles are independent
rollouts, so target and reference samples are not coupled. Both are
:func:`dimreturn.rl.estimators.expansion_target`, as the agents' targets: the simulator's step from
the restored ``s`` with the replayed ``a``, then the policy's steps, then the bootstrap (zero for
the Monte Carlo return).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from dimreturn.rl import replay as rb
from dimreturn.config import TargetAnalysis
from dimreturn.rl.estimators import expansion_target
from dimreturn.rl.models import Oracle, rollout


def wasserstein_1(x: jax.Array, y: jax.Array) -> jax.Array:
    """W1 between two empirical distributions of equally many particles: mean |sorted x - sorted y|."""
    return jnp.mean(jnp.abs(jnp.sort(x) - jnp.sort(y)))


def measure(agent: Any, oracle: Oracle, agent_state: Any, norm: Any, replay: rb.Replay, key: jax.Array,
            spec: TargetAnalysis, gamma: float) -> dict[str, jax.Array]:
    """The Q3 statistics at one checkpoint (one seed) on ``spec.samples`` replayed ``(s, a)``;
    the replay must keep snapshots of ``s``."""
    k_batch, k_roll = jax.random.split(key)
    batch = rb.sample(replay, k_batch, spec.samples)
    return measure_batch(agent, oracle, agent_state, norm, batch, k_roll, spec, gamma)


def first_step(oracle: Oracle, snapshot: Any, action: jax.Array, key: jax.Array):
    """The simulator restored at ``s`` takes the replayed ``a``: ``(state, obs, r_0, d_0)`` of ``s_1``."""
    state = oracle.start(snapshot, None, key)
    return oracle.step(None, state, action, key)


def monte_carlo(oracle: Oracle, policy: Any, snapshot: Any, action: jax.Array, key: jax.Array, mc_horizon: int,
                gamma: float) -> jax.Array:
    """One particle of ``Q^inf(s, a)``: ``sum_{t < T} gamma^t (r_t - alpha log pi_t)``, ``a_0 = a``
    replayed, then ``policy`` through the simulator, ``T = mc_horizon``, no bootstrap."""
    k_start, k_ro = jax.random.split(key)
    s1, obs1, r0, d0 = first_step(oracle, snapshot, action, k_start)
    ro = rollout(oracle, None, s1, obs1, policy, mc_horizon - 1, k_ro, done=d0)
    return expansion_target(r0, d0, ro.rewards, ro.terminated, jnp.zeros(()), gamma, rollout_entropies=ro.entropies)


def mean_over_samples(per_sample: Any, batch: dict, key: jax.Array, chunk: int) -> Any:
    """``per_sample(obs, snapshot, action, key)`` of every pair of ``batch`` (``[N, ...]``),
    ``chunk`` pairs at once (a ``lax.map`` over chunks bounds the memory), each output averaged
    over the ``N`` pairs."""
    n = batch["obs"].shape[0]
    chunk = min(chunk, n)
    n_chunks = -(-n // chunk)
    pad = n_chunks * chunk - n
    padded = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, x[:pad]]) if pad else x,
                                    {"obs": batch["obs"], "snapshot": batch["snapshot"], "action": batch["action"]})
    keys = jax.random.split(key, n_chunks * chunk)
    chunks = jax.tree_util.tree_map(lambda x: x.reshape((n_chunks, chunk) + x.shape[1:]),
                                    (padded["obs"], padded["snapshot"], padded["action"], keys))
    out = jax.lax.map(lambda c: jax.vmap(per_sample)(*c), chunks)
    return jax.tree_util.tree_map(lambda x: x.reshape((n_chunks * chunk,) + x.shape[2:])[:n].mean(0), out)


def measure_batch(agent: Any, oracle: Oracle, agent_state: Any, norm: Any, batch: dict, key: jax.Array,
                  spec: TargetAnalysis, gamma: float) -> dict[str, jax.Array]:
    """:func:`measure` on given pairs: ``batch`` has ``obs``, ``action``, ``snapshot`` ``[N, ...]``."""
    max_h = max(spec.horizons)

    policy = agent.policy(agent_state, norm)  # the current policy (DDPG: its online mean)

    def value(obs, k):  # V(s) = min Q'(s, a) - alpha log pi(a|s), a ~ pi
        return agent.target_value(agent_state, norm, obs, k)

    def targets(snapshot, action, k):
        """Q^H(s, a) for every H in spec.horizons, one particle."""
        k_start, k_ro, k_v = jax.random.split(k, 3)
        s1, obs1, r0, d0 = first_step(oracle, snapshot, action, k_start)
        ro = rollout(oracle, None, s1, obs1, policy, max_h - 1, k_ro, done=d0) if max_h > 1 else None
        out = []
        for h in spec.horizons:
            if h == 0:  # Q^0 := Q^pi, the critic itself: filled in by per_sample
                out.append(jnp.zeros(()))
                continue
            # every H shares one rollout: Q^H uses its first H - 1 policy steps
            steps = (ro.rewards[:h - 1], ro.terminated[:h - 1], ro.entropies[:h - 1]) if ro is not None else (
                jnp.zeros((0,)), jnp.zeros((0,), d0.dtype), jnp.zeros((0,)))
            s_h = ro.obs[h - 1] if h > 1 else obs1
            out.append(expansion_target(r0, d0, steps[0], steps[1], value(s_h, jax.random.fold_in(k_v, h)), gamma,
                                        rollout_entropies=steps[2]))
        return jnp.stack(out)

    def per_sample(obs, snapshot, action, k):
        k_t, k_mc = jax.random.split(k)
        keys_t = jax.random.split(k_t, spec.particles)
        q_h = jax.vmap(lambda kk: targets(snapshot, action, kk))(keys_t)  # [P, len(horizons)]
        q0 = agent.target_q(agent_state, norm, obs, action)
        q_h = jnp.where(jnp.asarray(spec.horizons) == 0, q0, q_h)
        q_mc = jax.vmap(lambda kk: monte_carlo(oracle, policy, snapshot, action, kk, spec.mc_horizon, gamma))(
            jax.random.split(k_mc, spec.particles))
        w = jax.vmap(lambda col: wasserstein_1(col, q_mc), in_axes=1)(q_h)
        return w, q_h.mean(0), q_h.var(0), q_mc.mean(), q_mc.var()

    w, mean, var, mc_mean, mc_var = mean_over_samples(per_sample, batch, key, spec.chunk)
    metrics = {"mc_return_mean": mc_mean, "mc_return_var": mc_var}
    for i, h in enumerate(spec.horizons):
        metrics[f"wasserstein_h{h}"] = w[i]
        metrics[f"target_mean_h{h}"] = mean[i]
        metrics[f"target_var_h{h}"] = var[i]
    return metrics
