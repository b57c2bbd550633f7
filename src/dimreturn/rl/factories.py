"""Which agent and which dynamics model a config names, and the one way each is made.

Every agent and model of a run is built by a factory of :mod:`dimreturn.rl.contracts`: an
:data:`~dimreturn.rl.contracts.AgentFactory` ``(config, env, model) -> Agent`` (the agent classes'
constructors) and a :data:`~dimreturn.rl.contracts.ModelFactory` ``(config, env, schedule) ->
DynamicsModel`` (the ensemble's constructor; ``for_run`` of the models that need the env alone).
:func:`make_agent` and :func:`make_model` are the factories of ``config.agent`` and
``config.model``; :class:`~dimreturn.rl.train.Train` and the probes build through them.
"""

from __future__ import annotations

from dimreturn.config import Config
from dimreturn.rl.continuous import ContinuousAgent
from dimreturn.rl.contracts import Agent, AgentFactory, DynamicsModel, ModelFactory, Schedule
from dimreturn.rl.dqn import DQNAgent
from dimreturn.rl.ensemble import Ensemble
from dimreturn.envs.base import Env
from dimreturn.rl.models import NoModel, Oracle

#: ``config.agent`` -> the factory of its agent: SAC and DDPG are one family (:mod:`dimreturn.rl.continuous`).
AGENTS: dict[str, AgentFactory] = {"sac": ContinuousAgent, "ddpg": ContinuousAgent, "dqn": DQNAgent}
#: ``config.model`` -> the factory of its dynamics model (``None``: no model, H = 0 and Retrace).
MODELS: dict[str | None, ModelFactory] = {None: NoModel.for_run, "oracle": Oracle.for_run, "ensemble": Ensemble}


def make_agent(config: Config, env: Env, model: DynamicsModel) -> Agent:
    """The agent that ``config.agent`` names, for a run of ``config`` on ``env`` with ``model``."""
    return AGENTS[config.agent](config, env, model)


def make_model(config: Config, env: Env, schedule: Schedule) -> DynamicsModel:
    """The dynamics model that ``config.model`` names, for a run of ``config`` on ``env``."""
    return MODELS[config.model](config, env, schedule)
