"""Brax's continuous-control envs (and our cartpole swing-up) behind :class:`SimulatorEnv`.

The backend of each env is chosen by measurement (``benchmarks/envs.py --backends``, numbers
in ``book/envs.md``): a reverse-mode gradient through the simulator first (actor expansion
needs it), then agreement with MuJoCo, then speed. Snapshots are exact on every backend (see
:class:`~dimreturn.envs.base.SnapshotLayout`), so they do not decide. Brax's default dynamics
are kept (``matrix_inv_iterations`` untouched).
"""

from __future__ import annotations

import contextlib
import io
import warnings
from typing import Callable

import jax
import jax.numpy as jnp

from dimreturn.envs.base import SimulatorEnv

#: The backend each env runs on (numbers: book/envs.md, ``benchmarks/envs.py --backends``).
#: mjx is MuJoCo itself but has no reverse-mode gradient (its solver is a ``while_loop``) and
#: actor expansion back-propagates through the simulator; of the three differentiable
#: backends, ``generalized`` (Brax's default) is the closest to MuJoCo in every env. The
#: quoted errors are the max over 200 transitions of |one env step - MuJoCo's| in (q, qd),
#: from MuJoCo's states, inside the env's termination region.
BACKENDS: dict[str, str] = {
    # generalized 9e-2 (explicit joint damping; MuJoCo's Euler is implicit), positional 0.7,
    # spring 1.0, mjx 1e-6.
    "inverted_pendulum": "generalized",
    # generalized 5e-7 per step and 1e-5 over 250 free-running steps (our XML has no damping),
    # positional 0.7, spring 1.0, mjx 5e-7.
    "cartpole_swingup": "generalized",
    # generalized 0.33, positional 4.9, spring 3.4, mjx 1e-5.
    "hopper": "generalized",
    # generalized 11, positional 28, spring 22, mjx 0.18.
    "walker2d": "generalized",
    # generalized 8.9 (4.0 with an exact mass-matrix solve), positional 34, spring 61, mjx 2.5e-4.
    "halfcheetah": "generalized",
}

#: Termination rules on observations, the same comparisons the Brax envs make on their state.
#: Brax obs layouts: inverted_pendulum [q(2), qd(2)]; hopper/walker2d [z, q[2:], clip(qd, 10)].


def _terminates_inverted_pendulum(next_obs: jax.Array) -> jax.Array:
    return jnp.abs(next_obs[..., 1]) > 0.2


def _terminates_cartpole_swingup(next_obs: jax.Array) -> jax.Array:
    return jnp.abs(next_obs[..., 0]) > 1.0


def _terminates_hopper(next_obs: jax.Array) -> jax.Array:
    # Brax also terminates when any |q[2:]| or |qd| reaches 100; qd is clipped to +-10 in the
    # observation, so that part of the rule is invisible here (never met in our rollouts).
    z, angle, q_rest = next_obs[..., 0], next_obs[..., 1], next_obs[..., 1:5]
    healthy = jnp.all((-100.0 < q_rest) & (q_rest < 100.0), axis=-1)
    healthy &= (0.7 < z) & (z < jnp.inf) & (-0.2 < angle) & (angle < 0.2)
    return ~healthy


def _terminates_walker2d(next_obs: jax.Array) -> jax.Array:
    z, angle = next_obs[..., 0], next_obs[..., 1]
    return ~((0.8 < z) & (z < 2.0) & (-1.0 < angle) & (angle < 1.0))


def _never(next_obs: jax.Array) -> jax.Array:
    return jnp.zeros(next_obs.shape[:-1], bool)


TERMINATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "inverted_pendulum": _terminates_inverted_pendulum,
    "cartpole_swingup": _terminates_cartpole_swingup,
    "hopper": _terminates_hopper,
    "walker2d": _terminates_walker2d,
    "halfcheetah": _never,
}


def _brax_pipeline_env(name: str, backend: str):
    import mujoco

    # MuJoCo writes its warnings (halfcheetah.xml's deprecated 'settotalmass') to
    # MUJOCO_LOG.TXT in the working directory; send them to Python's warnings instead.
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: warnings.warn(f"MuJoCo: {message}", stacklevel=2))
    try:
        if name == "cartpole_swingup":
            from dimreturn.envs.cartpole import CartpoleSwingup

            return CartpoleSwingup(backend=backend)
        with contextlib.redirect_stdout(io.StringIO()):  # "Failed to import warp", on stdout
            import brax.envs

        return brax.envs.get_environment(name, backend=backend)
    finally:
        mujoco.set_mju_user_warning(previous)


class BraxEnv(SimulatorEnv):
    """A Brax ``PipelineEnv``; the simulator state is its pipeline state.

    Actions live in [-1, 1]^A (the Brax env scales them to its actuators). The reward and
    termination of a sub-step are the Brax env's own; its metrics and info are dropped.
    """

    discrete = False
    num_actions = 0

    def __init__(self, name: str, *, action_repeat: int, episode_steps: int, backend: str):
        self.name = name
        self.backend = backend
        self.action_repeat = action_repeat
        self.episode_steps = episode_steps
        self.brax_env = _brax_pipeline_env(name, backend)
        self.action_size = int(self.brax_env.action_size)
        self._termination = TERMINATIONS[name]
        self._build_layout()

    def _reset_sim(self, key):
        return self.brax_env.reset(key).pipeline_state

    def _observe(self, sim):
        return self.brax_env._get_obs(sim)

    def _sub_step(self, sim, key, action):
        from brax.envs.base import State

        zero = jnp.zeros((), jnp.float32)
        # A fresh State around the pipeline state: the Brax step reads only pipeline_state
        # (and rewrites metrics/info, which we drop).
        out = self.brax_env.step(State(sim, self._observe(sim), zero, zero, {}, {}), action)
        return out.pipeline_state, out.obs, jnp.asarray(out.reward, jnp.float32), out.done != 0

    def termination_fn(self, obs, action, next_obs):
        del obs, action
        return self._termination(next_obs)
