"""Every (agent x expansion) of the continuous family at the smoke budget with the oracle: the
whole compiled program runs, logs finite metrics, and repeats itself bit for bit.

Every pair runs on InvertedPendulum, where its programs are the book's smoke runs (one compile in
the session's cache for both). A second env adds no code path to the agent or the expansion, only
the env's own (its step, snapshot and termination inside the training program, with the oracle
stepping it): SAC-CE through the oracle runs those on Cartpole swing-up. The envs themselves are
checked against the simulator in test_envs.py."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from dimreturn.config import Config
from dimreturn.rl.records import CONTINUOUS_METRICS
from programs import compiled_program

EXPANSIONS = [("none", 0), ("critic", 3), ("actor", 3), ("retrace", 3)]
CASES = [(agent, expansion, horizon, "inverted_pendulum")
         for agent in ("sac", "ddpg") for expansion, horizon in EXPANSIONS] + [("sac", "critic", 3, "cartpole_swingup")]
#: What DDPG does not have (alpha = 0, no temperature loss) is logged as NaN.
NOT_DDPG = {"alpha", "alpha_loss"}


@pytest.mark.parametrize("agent,expansion,horizon,env", CASES)
def test_smoke_run_finite_and_deterministic(agent, expansion, horizon, env):
    config = Config(env, agent=agent, expansion=expansion, model="oracle", horizon=horizon, budget="smoke")
    tr, run = compiled_program(config)
    first, second = run(), run()
    m = first.metrics
    assert all(s.status == "ok" for s in first.seeds), first.seeds
    assert len(m) == config.seeds * config.num_evals and set(m.seed) == set(range(config.seeds))
    for column in CONTINUOUS_METRICS:
        if column == "train_return":  # NaN in an interval where no episode ended
            continue
        if agent == "ddpg" and column in NOT_DDPG:
            assert m[column].isna().all(), column
        else:
            assert np.isfinite(m[column]).all(), (column, m[column].tolist())
    assert (m["target_var"] >= 0).all() and (m["critic_grad_std"] > 0).all()
    pd.testing.assert_frame_equal(first.metrics, second.metrics, check_exact=True)
    # The seeds are different runs (each has its own key).
    assert not np.array_equal(m[m.seed == 0].critic_loss.values, m[m.seed == 1].critic_loss.values)
