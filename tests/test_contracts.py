"""The agent and model contracts (:mod:`dimreturn.contracts`): a toy agent and a toy learned
model, written against the protocols alone, go through :class:`~dimreturn.train.Train`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dimreturn import replay as rb
from dimreturn.config import Config
from dimreturn.contracts import SNAPSHOT_FIELDS
from dimreturn.train import Train
from toy import LinearEnv, ToyAgent, ToyModel


def test_a_toy_agent_and_model_go_through_the_loop():
    env = LinearEnv(limit=float("inf"), episode_steps=12)
    cfg = Config("inverted_pendulum", agent="sac", budget="smoke", seeds=2, num_envs=2, num_evals=3,
                 total_steps=32 + 3 * 16)
    tr = Train(cfg, env=env)
    tr.model = ToyModel(env)
    tr.agent = ToyAgent(env, tr.model, horizon=2)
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
