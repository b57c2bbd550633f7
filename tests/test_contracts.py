"""The agent and model contracts (:mod:`dimreturn.rl.contracts`): a toy agent and a toy learned
model, written against the protocols alone and built by their factories, go through
:class:`~dimreturn.rl.train.Train`; every agent and model implements its protocol with the
protocol's signatures, and is made by the factory that the config names."""

from __future__ import annotations

import dataclasses
import functools
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dimreturn.rl import replay as rb
from dimreturn.config import Config
from dimreturn.rl.contracts import SNAPSHOT_FIELDS, Agent, DynamicsModel, schedule
from dimreturn.rl.continuous import ContinuousAgent
from dimreturn.rl.dqn import DQNAgent
from dimreturn.rl.ensemble import Ensemble
from dimreturn.rl.factories import AGENTS, MODELS, make_agent, make_model
from dimreturn.rl.models import NoModel, Oracle
from dimreturn.rl.train import Train
from toy import LinearEnv, ToyAgent, ToyModel


def _methods(protocol) -> dict[str, inspect.Signature]:
    """The protocol's methods and their signatures (``self`` and the return annotation aside)."""
    own = {name for name in vars(protocol) if not name.startswith("_") and callable(vars(protocol)[name])}
    return {name: inspect.signature(vars(protocol)[name]) for name in own}


def _parameters(signature: inspect.Signature) -> list[str]:
    return [p.name for p in signature.parameters.values() if p.name != "self"]


@pytest.mark.parametrize("cls, protocol", [(ContinuousAgent, Agent), (DQNAgent, Agent), (ToyAgent, Agent),
                                           (NoModel, DynamicsModel), (Oracle, DynamicsModel),
                                           (Ensemble, DynamicsModel), (ToyModel, DynamicsModel)])
def test_every_agent_and_model_implements_its_protocol_with_its_signatures(cls, protocol):
    """Each method of the protocol, with the protocol's parameters in its order: a caller that
    reads the contract (the loop, the analyses) can call any implementation."""
    methods = _methods(protocol)
    assert len(methods) >= 5 and ("critic_target" in methods or protocol is DynamicsModel)
    for name, signature in methods.items():
        assert _parameters(inspect.signature(getattr(cls, name))) == _parameters(signature), (cls.__name__, name)


@pytest.mark.parametrize("config", [
    Config("inverted_pendulum", agent="sac", budget="smoke"),
    Config("inverted_pendulum", agent="ddpg", expansion="critic", horizon=3, budget="smoke"),
    Config("inverted_pendulum", agent="sac", expansion="critic", horizon=3, model="ensemble", budget="smoke"),
    Config("breakout", agent="dqn", expansion="critic", horizon=3, budget="smoke"),
])
def test_the_config_names_the_factories_of_its_agent_and_model(config):
    """One kind of factory: ``Train`` builds the agent and model that
    :data:`dimreturn.rl.factories.AGENTS` and :data:`~dimreturn.rl.factories.MODELS` name for the
    config, the agent holding the run's model."""
    tr = Train(config)
    assert type(tr.model) is {None: NoModel, "oracle": Oracle, "ensemble": Ensemble}[config.model]
    assert type(tr.agent) is (DQNAgent if config.agent == "dqn" else ContinuousAgent)
    assert tr.agent.model is tr.model and tr.agent.env is tr.env
    for obj, protocol in ((tr.agent, Agent), (tr.model, DynamicsModel)):  # the declared attributes
        assert all(hasattr(obj, name) for name in protocol.__annotations__), type(obj).__name__
    built = make_model(config, tr.env, tr.schedule)
    assert type(built) is type(tr.model) and type(make_agent(config, tr.env, built)) is type(tr.agent)
    assert set(AGENTS.values()) == {ContinuousAgent, DQNAgent} and MODELS["ensemble"] is Ensemble


def test_a_train_is_fixed_at_construction():
    """Env, schedule, model and agent come through the constructor; replacing one afterwards
    raises (the jitted update, the programs and the agent's model would disagree with it)."""
    env = LinearEnv()
    cfg = Config("inverted_pendulum", agent="sac", budget="smoke")
    cut = dataclasses.replace(schedule(cfg), steps_per_interval=4)
    tr = Train(cfg, env=env, schedule=cut)
    assert tr.env is env and tr.schedule == cut and tr.agent.model is tr.model
    for name, value in [("schedule", schedule(cfg)), ("env", LinearEnv()), ("model", tr.model),
                        ("agent", tr.agent), ("something_new", 1)]:
        with pytest.raises(AttributeError, match="fixed at construction"):
            setattr(tr, name, value)
    assert tr.schedule == cut and tr.env is env


@pytest.mark.parametrize("agent, env_name", [("sac", "inverted_pendulum"), ("ddpg", "inverted_pendulum"),
                                             ("dqn", "breakout")])
def test_the_one_step_target_bootstraps_from_the_target_value(agent, env_name):
    """At H = 0 each agent's critic target is ``r + gamma (1 - d) V(s')`` with the ``V`` of its
    ``target_value`` (arXiv 2412.20537 ``eq:max_ent_critic_loss``; DQN's ``max_a Q'``), the key
    passed through; DDPG's ``V(s')`` is ``target_q`` at its target policy's action, DQN's the
    largest ``target_q`` over the actions."""
    cfg = Config(env_name, agent=agent, budget="smoke")
    tr = Train(cfg)
    rs = jax.jit(lambda k: tr.warmup(tr.init(k)))(jax.random.PRNGKey(0))
    state, norm = rs.agent, rs.norm
    # the online networks moved away from the targets (a copy at init), so that the two cannot be confused
    moved = lambda tree: jax.tree_util.tree_map(lambda x: 1.5 * x + 0.1, tree)  # noqa: E731
    if agent == "dqn":
        state = state.replace(online=moved(state.online))
    else:
        state = state.replace(params=state.params.replace(critic=moved(state.params.critic)))
    batch = rb.sample(rs.replay, jax.random.PRNGKey(1), 32)
    key = jax.random.PRNGKey(2)
    y, var = tr.agent.critic_target(state, rs.model, norm, batch, key)
    v = tr.agent.target_value(state, norm, batch["next_obs"], key)
    expected = batch["reward"] + cfg.gamma * (1.0 - batch["terminated"]) * v
    np.testing.assert_allclose(np.asarray(y), np.asarray(expected), rtol=1e-6, atol=1e-6)
    if agent != "dqn":  # the target critic, not the online one
        a, _ = tr.agent.target_policy(state, norm)(batch["next_obs"], key)
        online = tr.agent.critic_net.apply(state.params.critic, norm(batch["next_obs"]), a).min(-1)
        assert not np.allclose(np.asarray(online), np.asarray(tr.agent.target_q(state, norm, batch["next_obs"], a)))
    assert float(jnp.abs(var).max()) == 0.0
    obs = batch["next_obs"]
    if agent == "ddpg":
        a, _ = tr.agent.target_policy(state, norm)(obs, key)
        np.testing.assert_allclose(np.asarray(v), np.asarray(tr.agent.target_q(state, norm, obs, a)), rtol=1e-6)
    if agent == "dqn":
        every = jnp.stack([tr.agent.target_q(state, norm, obs, jnp.full(obs.shape[:1], i, jnp.int32))
                           for i in range(tr.env.num_actions)], -1)
        np.testing.assert_array_equal(np.asarray(v), np.asarray(every.max(-1)))
        assert not np.allclose(np.asarray(every), np.asarray(tr.agent.q_values(state.online, obs)))


def test_a_toy_agent_and_model_go_through_the_loop():
    env = LinearEnv(limit=float("inf"), episode_steps=12)
    cfg = Config("inverted_pendulum", agent="sac", budget="smoke", seeds=2, num_envs=2, num_evals=3,
                 total_steps=32 + 3 * 16)
    tr = Train(cfg, env=env, make_model=ToyModel, make_agent=functools.partial(ToyAgent, horizon=2))
    assert isinstance(tr.model, ToyModel) and isinstance(tr.agent, ToyAgent) and tr.agent.model is tr.model
    # The replay keeps what the agent and the model ask for, and nothing else.
    assert tr.replay_fields == {"snapshot": True, "next_snapshot": False}
    assert set(SNAPSHOT_FIELDS) == set(tr.replay_fields)

    keys = tr.keys()
    final, res = tr.execute(tr.compile(keys), keys)
    m = res.metrics
    sch, n = tr.schedule, cfg.num_envs
    assert [s.status for s in res.seeds] == ["ok", "ok"]
    # Pretrained once after the warm-up, then one fit per vectorised env step.
    assert (m["toy_model_pretrained"] == 1.0).all()
    steps_after_warmup = (m["step"] - sch.warmup_steps * n) // n
    np.testing.assert_array_equal(m["toy_model_fits"], steps_after_warmup)
    assert list(m["step"].unique()) == [sch.interval_end(i, n) for i in range(sch.num_intervals)]
    # The model learns the linear dynamics; the agent's loss and the evaluation are recorded.
    mse = m.groupby("step")["toy_model_mse"].mean()
    assert np.isfinite(mse).all() and mse.iloc[-1] < mse.iloc[0]
    assert np.isfinite(m[["critic_loss", "target_mean", "eval_return", "toy_model_mse"]].to_numpy()).all()
    # The runner state carries the model beside the agent; the replay stored the snapshots.
    assert final.model["W"].shape == (2, 3, 5) and int(final.model_opt[0]) == 1 + int(m["toy_model_fits"].max())
    stored = rb.fields(jax.tree_util.tree_map(lambda x: x[0], final.replay))
    assert "snapshot" in stored and "next_snapshot" not in stored
    np.testing.assert_array_equal(np.asarray(stored["snapshot"].sim), np.asarray(stored["obs"]))
    assert jnp.all(final.agent["w"] != 0.0)
