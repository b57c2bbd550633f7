"""What the training loop asks of an agent and of a dynamics model, and the loop's schedule.

:class:`~dimreturn.rl.train.Train` holds one :class:`Agent` and one :class:`DynamicsModel` and
calls them only through these protocols. The runner state carries the agent's state and,
beside it, the model's parameters and optimiser state; the agent's update reads the model's
parameters (its rollouts), the model's own lifecycle (:meth:`DynamicsModel.pretrain`,
:meth:`~DynamicsModel.fit`, :meth:`~DynamicsModel.metrics`) updates them. A model that does
not learn (the oracle, or none) does nothing in its lifecycle.

The replay row is declared once, by :meth:`dimreturn.rl.train.Train.row`: the transition, the
agent's ``extras`` of the action, and the simulator snapshots that the agent's targets, the
model's metrics or the Q3 analysis restart the simulator from (:data:`SNAPSHOT_FIELDS`, each
asked for through ``replay_fields``).

Agents and models are made by one kind of factory: an :data:`AgentFactory` ``(config, env,
model)`` and a :data:`ModelFactory` ``(config, env, schedule)``. Those that a config names are
in :mod:`dimreturn.rl.factories`; a :class:`~dimreturn.rl.train.Train` may be given others in its
constructor (a test's toy agent, a benchmark's model variant), and never has its agent or model
replaced after it is built.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Protocol

import jax

from dimreturn.config import Config
from dimreturn.envs.base import Env
from dimreturn.rl.networks import Normalizer
from dimreturn.rl.replay import Replay

#: Snapshots a replay row may keep: of ``s`` (``snapshot``) and of ``s'`` (``next_snapshot``).
SNAPSHOT_FIELDS = ("snapshot", "next_snapshot")


@dataclass(frozen=True)
class Schedule:
    """The loop's schedule, worked out once per config (:func:`schedule`)."""

    warmup_steps: int  # vectorised env steps with the uniform policy
    steps_per_interval: int  # vectorised env steps per log interval
    updates_per_step: int  # gradient updates per vectorised env step
    num_intervals: int

    def interval_end(self, i: int, num_envs: int) -> int:
        return (self.warmup_steps + (i + 1) * self.steps_per_interval) * num_envs


def schedule(config: Config) -> Schedule:
    n = config.num_envs
    warmup = math.ceil(config.min_replay / n)
    per = max(1, (config.total_steps - warmup * n) // (n * config.num_evals))
    ups = n * (config.continuous or config.dqn).updates_per_step
    return Schedule(warmup, per, ups, config.num_evals)


class DynamicsModel(Protocol):
    """A model of the environment for value expansion: the rollout step and its own training.

    Rollouts: :meth:`start` turns a replay entry into a rollout state, :meth:`step` steps it
    (:func:`dimreturn.rl.models.rollout`). Lifecycle, called by the loop: :meth:`init` once,
    :meth:`pretrain` after the warm-up, :meth:`fit` after every vectorised env step when
    ``learned``, :meth:`metrics` at the end of every log interval.
    """

    #: Rollouts restart the simulator from replayed snapshots (the oracle).
    needs_snapshots: bool
    #: The model is trained by the loop (:meth:`fit` runs after every vectorised env step).
    learned: bool
    #: Snapshots its :meth:`metrics` need stored, by name (:data:`SNAPSHOT_FIELDS`).
    replay_fields: Mapping[str, bool]

    def start(self, snapshot: Any, obs: jax.Array, key: jax.Array) -> Any: ...

    def step(self, params: Any, state: Any, action: jax.Array, key: jax.Array
             ) -> tuple[Any, jax.Array, jax.Array, jax.Array]:
        """``(next state, next observation, reward, terminated)`` of one rollout state."""

    def init(self, key: jax.Array, obs_shape: tuple[int, ...], action_size: int) -> tuple[Any, Any]:
        """``(params, optimiser state)``; ``(None, None)`` for a model that does not learn."""

    def pretrain(self, params: Any, opt: Any, norm: Normalizer, replay: Replay, key: jax.Array
                 ) -> tuple[Any, Any]:
        """Fit on the warm-up data, before the agent's first update."""

    def fit(self, params: Any, opt: Any, norm: Normalizer, replay: Replay, key: jax.Array,
            step: jax.Array) -> tuple[Any, Any, dict]:
        """Train after one vectorised env step; ``(params, opt, training metrics)``. The record
        keeps the model's quality from :meth:`metrics`, not these."""

    def metrics(self, params: Any, norm: Normalizer, replay: Replay, key: jax.Array) -> dict:
        """The model's quality at the end of a log interval (``{}`` for one that does not learn)."""


class Agent(Protocol):
    """A value-expansion agent: behaviour, evaluation, one gradient update, its targets.

    ``state`` is the agent's own (networks, optimisers); ``model`` the dynamics model's
    parameters that its rollouts read (``None`` for the oracle and for no model); ``norm`` the
    loop's running observation normaliser.
    """

    #: Snapshots its targets restart the simulator from, by name (:data:`SNAPSHOT_FIELDS`).
    replay_fields: Mapping[str, bool]
    #: Replayed windows per update sample ``window`` consecutive transitions (Retrace: ``H + 1``).
    window: int
    #: Whether the loop draws a PRNG key for the model's pretraining and end-of-interval metrics
    #: whatever the model: the continuous agents do, DQN does not. Every later key of a run
    #: follows from which keys were drawn, so this keeps the records as they were made.
    draws_model_keys: bool

    def init(self, key: jax.Array, obs_shape: tuple[int, ...]) -> Any: ...

    def random_act(self, key: jax.Array) -> tuple[jax.Array, dict]:
        """The warm-up's uniform action and its ``extras`` (stored in the replay row)."""

    def act(self, state: Any, norm: Normalizer, obs: jax.Array, key: jax.Array, step: jax.Array
            ) -> tuple[jax.Array, dict]:
        """The behaviour policy's action of one observation and its ``extras``."""

    def eval_act(self, state: Any, norm: Normalizer, obs: jax.Array, key: jax.Array) -> jax.Array:
        """The evaluation policy's action of one observation."""

    def update(self, state: Any, model: Any, norm: Normalizer, replay: Replay, key: jax.Array,
               step: jax.Array) -> tuple[Any, dict]:
        """One gradient update on a sampled minibatch: the new state and its metrics (losses
        named ``*_loss`` and gradient statistics ``*_grad_*``, which divergence detection reads)."""

    def critic_target(self, state: Any, model: Any, norm: Normalizer, batch: Mapping[str, jax.Array],
                      key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The stop-gradient targets ``y [B]`` of the replayed ``(s_0, a_0)`` that the critic is
        regressed on (arXiv 2412.20537: critic expansion's H-step target ``eq:h_step_critic_loss``,
        Retrace's ``eq:n_step_retrace``, or at ``H = 0`` the one-step target of
        ``eq:max_ent_critic_loss``), and their variance over the model's particles ``[B]`` (zero
        where one particle is drawn).

        ``batch``: replay rows ``[B]``, or windows ``[B, window]`` where :attr:`window` > 1
        (Retrace); ``model``: the dynamics model's parameters, as in :meth:`update`."""

    def target_q(self, state: Any, norm: Normalizer, obs: jax.Array, action: jax.Array) -> jax.Array:
        """The target critic's ``Q'(s, a)`` of observations ``obs [B, ...]`` and actions
        ``action [B, ...]``: ``[B]`` (SAC and DDPG the smaller of their twin critics)."""

    def target_value(self, state: Any, norm: Normalizer, obs: jax.Array, key: jax.Array) -> jax.Array:
        """The bootstrap ``V(s)`` of the targets, from the target critic, of ``obs [B, ...]``:
        ``[B]`` (arXiv 2412.20537 ``eq:n_step_q``: SAC ``min Q'(s, a) - alpha log pi(a|s)`` with one
        action drawn, DDPG ``min Q'(s, mu'(s))``, DQN ``max_a Q'(s, a)``)."""

    def policy(self, state: Any, norm: Normalizer) -> RolloutPolicy:
        """The current policy without exploration noise, as a rollout takes it
        (``obs, key -> (action, entropy bonus)``; :func:`dimreturn.rl.models.rollout`): SAC a sample
        of its policy with ``-alpha log pi(a|s)``, DDPG its online mean, DQN the greedy action
        of its online network (bonus zero without an entropy term)."""

    def target_policy(self, state: Any, norm: Normalizer) -> RolloutPolicy:
        """The policy whose value the critic targets estimate, as a rollout takes it: the one
        that the critic-expansion rollouts of :meth:`critic_target` follow (SAC its policy with
        the entropy bonus, DDPG its target policy, DQN greedy in its target network)."""


#: ``policy(obs, key) -> (action, entropy bonus -alpha log pi(a|obs))``: a policy as the rollouts
#: of value expansion (:func:`dimreturn.rl.models.rollout`) and the analyses take it.
RolloutPolicy = Callable[[jax.Array, jax.Array], tuple[jax.Array, jax.Array]]

#: Builds the agent of a run: ``(config, env, model) -> Agent``; ``model`` the run's dynamics
#: model, whose rollouts the agent's targets or objective read. An agent class is one.
AgentFactory = Callable[[Config, Env, DynamicsModel], Agent]
#: Builds the dynamics model of a run: ``(config, env, schedule) -> DynamicsModel``.
ModelFactory = Callable[[Config, Env, Schedule], DynamicsModel]
