"""The dynamics models that do not learn and the one rollout that every expansion uses.

A model (:class:`~dimreturn.rl.contracts.DynamicsModel`) turns a replay entry into a rollout
state (:meth:`start`) and steps it (:meth:`step`), returning the next state, observation, reward and termination. The
**oracle** restarts the simulator from the stored snapshot, so its rollouts are the true
dynamics (and differentiable: actor expansion back-propagates through the physics). The
**ensemble** (``dimreturn.rl.ensemble``) predicts from observations alone.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dimreturn.config import Config
from dimreturn.rl.contracts import DynamicsModel, RolloutPolicy, Schedule
from dimreturn.envs.base import Env, tree_where

#: ``jax.named_scope`` of each model step in :func:`rollout`: it names those operations in the
#: jaxpr (metadata only, the computation is the same), so that :mod:`dimreturn.campaign.flops` can count
#: the model's share of an update (the simulator's, for the oracle).
MODEL_SCOPE = "dynamics_model"


class Unlearned:
    """The lifecycle of a model that does not learn: no parameters, nothing to fit or report."""

    learned = False
    replay_fields: dict[str, bool] = {}

    def __init__(self, env: Env):
        self.env = env

    @classmethod
    def for_run(cls, config: Config, env: Env, schedule: Schedule) -> "Unlearned":
        """The model of a run (a :data:`~dimreturn.rl.contracts.ModelFactory`): it needs the env alone."""
        del config, schedule
        return cls(env)

    def init(self, key: jax.Array, obs_shape: tuple[int, ...], action_size: int) -> tuple[None, None]:
        del key, obs_shape, action_size
        return None, None

    def pretrain(self, params: Any, opt: Any, norm: Any, replay: Any, key: jax.Array) -> tuple[Any, Any]:
        del norm, replay, key
        return params, opt

    def fit(self, params: Any, opt: Any, norm: Any, replay: Any, key: jax.Array, step: jax.Array
            ) -> tuple[Any, Any, dict]:
        del norm, replay, key, step
        return params, opt, {}

    def metrics(self, params: Any, norm: Any, replay: Any, key: jax.Array) -> dict:
        del params, norm, replay, key
        return {}


class NoModel(Unlearned):
    """No model: the plain agents (H = 0) and Retrace, which expand over replayed data."""

    needs_snapshots = False

    def start(self, snapshot: Any, obs: jax.Array, key: jax.Array) -> Any:
        raise TypeError("no dynamics model is configured (config.model is None)")

    def step(self, params: Any, state: Any, action: jax.Array, key: jax.Array):
        raise TypeError("no dynamics model is configured (config.model is None)")


class Oracle(Unlearned):
    """The simulator itself, restarted from replay snapshots (auto-reset off)."""

    needs_snapshots = True

    def start(self, snapshot: Any, obs: jax.Array, key: jax.Array) -> Any:
        # Fresh simulator randomness per rollout (stochastic MinAtar games): each particle
        # samples its own future, as the true dynamics would.
        return self.env.restore(snapshot).replace(key=key)

    def step(self, params: Any, state: Any, action: jax.Array, key: jax.Array):
        del params, key
        nxt = self.env.step(state, action)
        return nxt, nxt.obs, nxt.reward, nxt.terminated


@struct.dataclass
class Rollout:
    """``horizon`` model steps: rewards, entropies and terminations of steps ``0..H-1``."""

    rewards: jax.Array  # [H]
    entropies: jax.Array  # [H]
    terminated: jax.Array  # [H] bool
    obs: jax.Array  # [H+1, ...] observations s_0..s_H
    last_state: Any


def rollout(model: DynamicsModel, params: Any, state: Any, obs: jax.Array, policy: RolloutPolicy,
            horizon: int, key: jax.Array, done: jax.Array | bool = False) -> Rollout:
    """Roll ``policy`` through ``model`` for ``horizon`` steps from one start.

    After a termination the state is frozen (``jnp.where``), so the simulator never runs more
    than one step past a terminal state and no NaN from beyond it reaches values or gradients.
    ``done`` marks a start that is itself terminal (its rollout is frozen from the outset).
    """

    def body(carry, k):
        state, obs, done = carry
        k_pi, k_model = jax.random.split(k)
        action, entropy = policy(obs, k_pi)
        with jax.named_scope(MODEL_SCOPE):
            nstate, nobs, reward, term = model.step(params, state, action, k_model)
        nstate = tree_where(done, state, nstate)
        nobs = jnp.where(done, obs, nobs)
        reward = jnp.where(done, 0.0, reward)
        entropy = jnp.where(done, 0.0, entropy)
        term = done | term
        return (nstate, nobs, term), (reward, entropy, term, nobs)

    init = (state, obs, jnp.asarray(done, bool))
    (last_state, _, _), (rewards, entropies, terms, next_obs) = jax.lax.scan(
        body, init, jax.random.split(key, horizon))
    return Rollout(rewards, entropies, terms, jnp.concatenate([obs[None], next_obs]), last_state)
