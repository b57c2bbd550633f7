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
    # The locomotion tasks are the authors' definitions (envs/locomotion.py), on the successor of
    # the pbd solver they ran; closeness to MuJoCo is not the criterion there (book/envs.md).
    "hopper": "positional",
    "walker2d": "positional",
    "halfcheetah": "positional",
}

#: Termination rules on observations, the same comparisons the Brax envs make on their state.
#: Obs layouts: inverted_pendulum [q(2), qd(2)]; the locomotion tasks [torso z, ...] (envs/locomotion.py).


def _terminates_inverted_pendulum(next_obs: jax.Array) -> jax.Array:
    return jnp.abs(next_obs[..., 1]) > 0.2


def _terminates_cartpole_swingup(next_obs: jax.Array) -> jax.Array:
    return jnp.abs(next_obs[..., 0]) > 1.0


def _terminates_locomotion(name: str) -> Callable[[jax.Array], jax.Array]:
    # The authors' rule on the torso height, the observation's first entry.
    def terminates(next_obs: jax.Array) -> jax.Array:
        from dimreturn.envs.locomotion import TASKS, terminates

        return terminates(TASKS[name], next_obs[..., 0])

    return terminates


TERMINATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "inverted_pendulum": _terminates_inverted_pendulum,
    "cartpole_swingup": _terminates_cartpole_swingup,
    "hopper": _terminates_locomotion("hopper"),
    "walker2d": _terminates_locomotion("walker2d"),
    "halfcheetah": _terminates_locomotion("halfcheetah"),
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
        if name in ("hopper", "walker2d", "halfcheetah"):
            from dimreturn.envs.locomotion import AuthorsLocomotion

            return AuthorsLocomotion(name, backend=backend)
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
