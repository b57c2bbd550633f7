"""The paper's value-expansion estimators, as pure functions of one sample's time series.

Every return that dimreturn computes -- critic expansion, actor expansion, Retrace, and their
DQN counterparts -- is :func:`n_step_return` or :func:`retrace_target`; every H-step critic
target reaches the former through :func:`expansion_target`. Callers ``vmap`` them over a batch
(and over particles). Equation labels are those of the paper's LaTeX source (arXiv 2412.20537).

Time indexing: step ``t`` of a series is the transition ``(s_t, a_t, r_t, s_{t+1})``;
``terminated[t]`` says that ``s_{t+1}`` is terminal. The reward of the terminal step counts;
nothing after it does (no later reward, entropy or bootstrap). Masks are applied with
``jnp.where``, so a NaN that a simulator produces past a termination never reaches a target.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def alive_mask(terminated: jax.Array) -> jax.Array:
    """``alive[t] = 1`` iff no termination happened before step ``t``; length ``T + 1``.

    ``alive[0] = 1``; ``alive[t] = prod_{k<t} (1 - terminated[k])``.
    """
    dead_before = jnp.cumsum(terminated.astype(jnp.int32)) > 0
    return jnp.concatenate([jnp.ones((1,), bool), ~dead_before])


def n_step_return(
    rewards: jax.Array,
    entropies: jax.Array,
    terminated: jax.Array,
    bootstrap: jax.Array,
    gamma: float | jax.Array,
) -> jax.Array:
    """H-step value expansion, tex ``eq:n_step_q``, in the form all its uses share.

    ``sum_{t=0}^{T-1} gamma^t alive_t (r_t + e_t) + gamma^T alive_T * bootstrap``

    with ``e_t = -alpha log pi(a_t|s_t)`` the entropy bonus of step ``t`` (zero where the action
    is given, e.g. the replayed ``a_0`` of a critic target; zero for DDPG and DQN). The uses:

    * critic expansion (``eq:h_step_critic_loss``): the replayed transition then ``H`` model steps
      from ``s_1``; ``T = H + 1``, ``e_0 = 0``, bootstrap ``Q'(s_{H+1}, a) - alpha log pi(a|s_{H+1})``.
      ``H = 0`` is the SAC target ``r + gamma V(s')`` (``eq:max_ent_critic_loss``).
    * actor expansion (``eq:h_step_actor_loss``): ``H`` model steps from ``s_0`` with ``a_0 ~ pi``;
      ``T = H``, bootstrap ``Q(s_H, a_H) + e_H``; the actor loss is minus this. ``H = 0`` is the
      SAC actor objective ``Q(s, a) - alpha log pi(a|s)`` (``eq:max_ent_actor_loss``).

    Args:
      rewards, entropies, terminated: shape ``[T]``.
      bootstrap: scalar, the value of ``s_T`` (used only if no step terminated).
      gamma: discount.
    """
    T = rewards.shape[0]
    alive = alive_mask(terminated)
    discounts = gamma ** jnp.arange(T + 1, dtype=rewards.dtype)
    steps = jnp.where(alive[:T], discounts[:T] * (rewards + entropies), 0.0)
    tail = jnp.where(alive[T], discounts[T] * bootstrap, 0.0)
    return jnp.sum(steps) + tail


def retrace_target(
    rewards: jax.Array,
    q_values: jax.Array,
    values: jax.Array,
    traces: jax.Array,
    terminated: jax.Array,
    truncated: jax.Array,
    gamma: float | jax.Array,
    lam: float | jax.Array = 1.0,
) -> jax.Array:
    """H-step Retrace target of ``Q(s_0, a_0)``, tex ``eq:n_step_retrace`` (appendix A form):

    ``r_0 + sum_{t=1}^{H} gamma^t [c_t r_t + c_{t-1} V(s_t) - c_t Q(s_t, a_t)]
         + gamma^{H+1} c_H V(s_{H+1})``,  ``c_t = prod_{j=1}^t lambda min(1, pi(a_j|s_j)/mu(a_j|s_j))``.

    Over a replayed window of ``H + 1`` consecutive transitions of one env. A time-limit
    truncation at step ``k`` cuts the trace (``c_t = 0`` for ``t > k``) but ``V(s_{k+1})`` of the
    real next observation is still bootstrapped; a termination at step ``k`` also drops
    ``V(s_{k+1})``. With ``mu = pi`` and ``lambda = 1`` this equals :func:`n_step_return`
    (appendix ``appendix:retrace_to_maxent``).

    Args:
      rewards: ``[H+1]`` rewards ``r_0..r_H``.
      q_values: ``[H]`` target-critic ``Q(s_t, a_t)`` of the replayed actions, ``t = 1..H``.
      values: ``[H+1]`` ``V(s_t)``, ``t = 1..H+1``, from each step's real next observation
        (for SAC ``V = Q'(s, a~pi) - alpha log pi(a|s)``; for DQN ``max_a Q'(s, a)``).
      traces: ``[H]`` truncated ratios ``min(1, pi(a_t|s_t)/mu(a_t|s_t))``, ``t = 1..H``.
      terminated, truncated: ``[H+1]`` episode ends of steps ``0..H``.
    """
    H = q_values.shape[0]
    ended = terminated | truncated
    # c_t for t = 0..H: a trace continues only inside one episode.
    steps = lam * traces * (1.0 - ended[:H].astype(traces.dtype))
    c = jnp.concatenate([jnp.ones((1,), traces.dtype), jnp.cumprod(steps)])
    c = jax.lax.stop_gradient(c)
    # The bootstrap of s_t (t = 1..H+1) needs s_t non-terminal and the trace alive up to t - 1.
    alive = alive_mask(terminated)[1:]  # s_1..s_{H+1} not terminal
    discounts = gamma ** jnp.arange(H + 2, dtype=rewards.dtype)
    boot = jnp.where(alive & (c > 0), discounts[1:] * c * values, 0.0)
    corr = jnp.where(c[1:] > 0, discounts[1:H + 1] * c[1:] * (rewards[1:] - q_values), 0.0)
    return rewards[0] + jnp.sum(boot) + jnp.sum(corr)


def expansion_target(
    reward: jax.Array,
    terminated: jax.Array,
    rollout_rewards: jax.Array,
    rollout_terminated: jax.Array,
    bootstrap: jax.Array,
    gamma: float | jax.Array,
    rollout_entropies: jax.Array | None = None,
) -> jax.Array:
    """The H-step target of ``Q(s_0, a_0)``, tex ``eq:n_step_q``: a given first transition, then
    ``H`` steps of the policy, then the bootstrap.

    ``r_0 + sum_{t=1}^{H} gamma^t (r_t + e_t) + gamma^{H+1} bootstrap``, masked after a
    termination (:func:`n_step_return` with ``T = H + 1`` and ``e_0 = 0``: ``a_0`` is given, not
    drawn from the policy). The first transition ``(reward, terminated)`` is the replayed one for
    the agents' critic targets (``eq:h_step_critic_loss``; DQN's H-step target) and the
    simulator's step from a restored ``s_0`` for the Q3 analysis; the ``H`` steps
    (``rollout_*``, ``[H]``) are model steps from ``s_1`` or, in the appendix-A check, the
    replayed steps of a window. ``bootstrap``: ``V(s_{H+1})``. ``rollout_entropies``: the
    steps' ``-alpha log pi(a_t|s_t)``; ``None`` for none (``alpha = 0``: DDPG, DQN). ``H = 0``
    (empty rollout) is the one-step target ``r_0 + gamma V(s_1)`` (``eq:max_ent_critic_loss``).
    """
    rewards = jnp.concatenate([reward[None], rollout_rewards])
    ended = jnp.concatenate([terminated[None], rollout_terminated])
    entropies = (jnp.zeros_like(rewards) if rollout_entropies is None
                 else jnp.concatenate([jnp.zeros((1,)), rollout_entropies]))
    return n_step_return(rewards, entropies, ended, bootstrap, gamma)
