"""Cartpole swing-up on Brax, as the paper's authors defined it (their public code for arXiv 2412.20537).

Brax has no swing-up task. The system is ``assets/cartpole_swingup.xml``: Brax's inverted
pendulum cart and pole on an unlimited hinge (see the XML's header for every difference).
The pole starts hanging down, ``theta = pi + U(-0.01, 0.01)``, ``theta_dot = U(-0.01, 0.01)``,
the cart at rest at 0; observation ``[x, cos theta, sin theta, x_dot, theta_dot]``; reward
dm_control's smooth swing-up product; termination ``|x| > 1``. One env step is 0.04 s of
simulated time on every backend (the authors' Brax v1 system: dt 0.04, 8 substeps).
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp

ASSET = Path(__file__).parent / "assets" / "cartpole_swingup.xml"


def tolerance(x, bounds=(0.0, 0.0), margin=0.0, sigmoid="gaussian", value_at_margin=0.1):
    """dm_control's ``utils.rewards.tolerance``: 1 inside ``bounds``, a sigmoid of the distance outside.

    With ``d = distance(x, bounds) / margin``:
      - ``gaussian``:  ``exp(-0.5 * (d * s)^2)`` with ``s = sqrt(-2 ln(value_at_margin))``;
      - ``quadratic``: ``1 - (d * s)^2`` where ``|d * s| < 1``, else 0, with ``s = sqrt(1 - value_at_margin)``;
    so the value at distance ``margin`` is ``value_at_margin``. ``margin = 0`` gives the indicator
    of ``bounds``. (dm_control/utils/rewards.py, ``tolerance`` and ``_sigmoids``.)
    """
    lower, upper = bounds
    if lower > upper:
        raise ValueError(f"tolerance: lower bound {lower} > upper bound {upper}")
    if margin < 0:
        raise ValueError(f"tolerance: margin {margin} must be >= 0")
    x = jnp.asarray(x, jnp.float32)
    in_bounds = (lower <= x) & (x <= upper)
    if margin == 0:
        return jnp.where(in_bounds, 1.0, 0.0)
    d = jnp.where(x < lower, lower - x, x - upper) / margin
    if sigmoid == "gaussian":
        if not 0 < value_at_margin < 1:
            raise ValueError(f"tolerance: gaussian needs 0 < value_at_margin < 1, got {value_at_margin}")
        scale = math.sqrt(-2.0 * math.log(value_at_margin))
        value = jnp.exp(-0.5 * (d * scale) ** 2)
    elif sigmoid == "quadratic":
        if not 0 <= value_at_margin < 1:
            raise ValueError(f"tolerance: quadratic needs 0 <= value_at_margin < 1, got {value_at_margin}")
        scaled = d * math.sqrt(1.0 - value_at_margin)
        value = jnp.where(jnp.abs(scaled) < 1.0, 1.0 - scaled**2, 0.0)
    else:
        raise ValueError(f"tolerance: sigmoid {sigmoid!r} not implemented; allowed: 'gaussian', 'quadratic'")
    return jnp.where(in_bounds, 1.0, value)


def swingup_reward(obs: jax.Array, action: jax.Array) -> jax.Array:
    """dm_control cartpole ``_get_reward(smooth=True)`` on ``obs = [x, cos, sin, x_dot, theta_dot]``."""
    upright = (obs[..., 1] + 1.0) / 2.0
    centered = (1.0 + tolerance(obs[..., 0], margin=2)) / 2.0
    small_control = tolerance(action[..., 0], margin=1, value_at_margin=0, sigmoid="quadratic")
    small_control = (4.0 + small_control) / 5.0
    small_velocity = (1.0 + tolerance(obs[..., 4], margin=5)) / 2.0
    return upright * centered * small_control * small_velocity


def _make_class():
    # Brax is imported lazily: `import brax.envs` is slow and prints to stdout.
    from brax.envs.base import PipelineEnv, State
    from brax.io import mjcf

    class CartpoleSwingup(PipelineEnv):
        """The swing-up task as a Brax ``PipelineEnv`` (so :class:`BraxEnv` wraps it like the others)."""

        def __init__(self, backend: str = "generalized", **kwargs):
            sys = mjcf.load(str(ASSET))
            n_frames = 2  # timestep 0.02
            if backend in ("spring", "positional"):
                sys = sys.tree_replace({"opt.timestep": 0.005})
                n_frames = 8
            kwargs["n_frames"] = kwargs.get("n_frames", n_frames)
            super().__init__(sys=sys, backend=backend, **kwargs)

        def reset(self, rng: jax.Array) -> State:
            rng_q, rng_qd = jax.random.split(rng)
            theta = jnp.pi + jax.random.uniform(rng_q, (), minval=-0.01, maxval=0.01)
            theta_dot = jax.random.uniform(rng_qd, (), minval=-0.01, maxval=0.01)
            pipeline_state = self.pipeline_init(jnp.array([0.0, theta]), jnp.array([0.0, theta_dot]))
            zero = jnp.zeros(())
            return State(pipeline_state, self._get_obs(pipeline_state), zero, zero, {}, {})

        def step(self, state: State, action: jax.Array) -> State:
            low, high = self.sys.actuator.ctrl_range[:, 0], self.sys.actuator.ctrl_range[:, 1]
            ctrl = (action + 1) * (high - low) * 0.5 + low
            pipeline_state = self.pipeline_step(state.pipeline_state, ctrl)
            obs = self._get_obs(pipeline_state)
            reward = swingup_reward(obs, action)
            done = jnp.where(jnp.abs(obs[0]) > 1.0, 1.0, 0.0)
            return state.replace(pipeline_state=pipeline_state, obs=obs, reward=reward, done=done)

        @property
        def action_size(self) -> int:
            return 1

        def _get_obs(self, pipeline_state) -> jax.Array:
            x, theta = pipeline_state.q[0], pipeline_state.q[1]
            x_dot, theta_dot = pipeline_state.qd[0], pipeline_state.qd[1]
            return jnp.stack([x, jnp.cos(theta), jnp.sin(theta), x_dot, theta_dot])

    return CartpoleSwingup


def __getattr__(name):
    if name == "CartpoleSwingup":
        cls = _make_class()
        globals()["CartpoleSwingup"] = cls
        return cls
    raise AttributeError(name)
