"""A tiny differentiable env implementing the adapter, for tests that need hand-checkable dynamics.

Linear point mass: ``s' = A s + B a``, reward ``-|s'|^2 - 0.1|a|^2``, terminated when
``|s'_0| > limit``. Snapshots are the state itself (plus t and key), so restore is trivially exact.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dimreturn.envs.base import Env, EnvState, Snapshot


class LinearEnv(Env):
    name = "linear"
    discrete = False
    num_actions = 0
    backend = "toy"

    def __init__(self, dim=3, action_size=2, action_repeat=1, episode_steps=50, limit=3.0, seed=0):
        k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
        self.A = 0.9 * jnp.eye(dim) + 0.05 * jax.random.normal(k1, (dim, dim))  # stable
        self.B = 0.5 * jax.random.normal(k2, (dim, action_size))
        self.obs_shape = (dim,)
        self.action_size = action_size
        self.action_repeat = action_repeat
        self.episode_steps = episode_steps
        self.limit = limit

    def reset(self, key):
        s = jax.random.uniform(key, self.obs_shape, minval=-0.5, maxval=0.5)
        return EnvState(sim=s, obs=s, reward=jnp.zeros(()), terminated=jnp.zeros((), bool),
                        truncated=jnp.zeros((), bool), t=jnp.int32(0), key=key)

    def sim_step(self, s, a):
        s2 = self.A @ s + self.B @ a
        return s2, -jnp.sum(s2**2) - 0.1 * jnp.sum(a**2)

    def step(self, state, action):
        def sub(carry, _):
            s, r, done = carry
            s2, ri = self.sim_step(s, action)
            term = jnp.abs(s2[0]) > self.limit
            s2 = jnp.where(done, s, s2)
            return (s2, r + jnp.where(done, 0.0, ri), done | term), None

        (s, r, term), _ = jax.lax.scan(sub, (state.sim, jnp.zeros(()), jnp.zeros((), bool)), None,
                                       length=self.action_repeat)
        t = state.t + 1
        return EnvState(sim=s, obs=s, reward=r, terminated=term,
                        truncated=(t >= self.episode_steps) & ~term, t=t, key=state.key)

    def snapshot(self, state):
        return Snapshot(sim=state.sim, t=state.t, key=state.key, terminated=state.terminated)

    def restore(self, snap):
        return EnvState(sim=snap.sim, obs=snap.sim, reward=jnp.zeros(()), terminated=snap.terminated,
                        truncated=jnp.zeros((), bool), t=snap.t, key=snap.key)

    def termination_fn(self, obs, action, next_obs):
        return jnp.abs(next_obs[..., 0]) > self.limit
