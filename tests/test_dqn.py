"""DQN: the greedy H-step and Retrace targets by hand, the oracle against the real env, smoke runs.

Compilation dominates on a CPU, so the whole-run tests compile few programs, without XLA
optimisation: breakout {H=0 (through the CLI), CE H=3, Retrace H=3} and freeway {CE H=3,
Retrace H=3}, the book's smoke programs (one compile in the session's cache for both; freeway
draws randomness in its step, so the oracle's stored key runs too); the oracle is checked
against the real env on asterix (randomness in every step). H = 1, 5
and 10 run the same code with other shapes (the Retrace check on replayed windows uses H = 5,
the oracle check H = 10).
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from dimreturn import envs
from dimreturn.rl import replay as rb
from dimreturn.config import Config
from dimreturn.rl.dqn import PatchConv, greedy_retrace_target, greedy_traces
from dimreturn.rl.records import DQN_METRICS
from dimreturn.rl.train import Train
from programs import compiled_program

SECOND_GAME = "freeway"  # the book's second smoke game (grids.py)
G = 0.9
NAN = float("nan")


def f32(*x):
    return jnp.asarray(x, jnp.float32)


def b(*x):
    return jnp.asarray(x, bool)


# ----- the targets by hand ---------------------------------------------------------------------
def test_patch_conv_is_flax_conv():
    x = jax.random.uniform(jax.random.PRNGKey(0), (2, 3, 10, 10, 4))
    ours = PatchConv(16, 3)
    params = ours.init(jax.random.PRNGKey(1), x)
    ref = nn.Conv(16, (3, 3), strides=1, padding="VALID").apply(params, x)
    np.testing.assert_allclose(ours.apply(params, x), ref, atol=1e-5)
    assert ref.shape == (2, 3, 8, 8, 16)


def test_greedy_traces_cut_at_the_first_non_greedy_action():
    q = f32([1.0, 0.0], [0.0, 1.0], [2.0, 3.0])  # greedy actions 0, 1, 1
    eps, A = 0.1, 2
    mu_greedy, mu_other = eps / A + 1 - eps, eps / A
    actions = jnp.asarray([0, 0, 1])
    log_mu = jnp.log(f32(mu_greedy, mu_other, mu_greedy))
    np.testing.assert_array_equal(greedy_traces(q, actions, log_mu), f32(1.0, 0.0, 1.0))
    # A stored probability rounded above 1 (eps = 0) still gives a full trace.
    np.testing.assert_array_equal(greedy_traces(q[:1], actions[:1], f32(1e-7)), f32(1.0))


def retrace_case(actions, terminated=(False,) * 4, truncated=(False,) * 4, q_next=None):
    """H = 3, two actions. q_next rows: Q'(s_1), Q'(s_2), Q'(s_3), Q'(s_4); greedy 1, 0, 1, -."""
    rewards = f32(1.0, 2.0, 3.0, 4.0)
    if q_next is None:
        q_next = f32([0.0, 10.0], [20.0, 0.0], [0.0, 30.0], [40.0, 5.0])
    log_mu = jnp.log(f32(0.5, 0.95, 0.95, 0.95))
    return float(greedy_retrace_target(rewards, jnp.asarray(actions), log_mu, q_next, b(*terminated),
                                       b(*truncated), G, 1.0))


def test_greedy_retrace_target_by_hand():
    r = [1.0, 2.0, 3.0, 4.0]
    # All replayed actions greedy: the 3-step return, bootstrapped with max_a Q'(s_4, a) = 40.
    assert retrace_case([0, 1, 0, 1]) == pytest.approx(r[0] + G * r[1] + G**2 * r[2] + G**3 * r[3] + G**4 * 40)
    # a_2 not greedy: the trace is cut there; bootstrap max_a Q'(s_2, a) = 20.
    assert retrace_case([0, 1, 1, 1]) == pytest.approx(r[0] + G * r[1] + G**2 * 20)
    # a_1 not greedy: the one-step DQN target.
    assert retrace_case([1, 0, 0, 1]) == pytest.approx(r[0] + G * 10)
    # Later non-greedy actions do not matter once the trace is cut.
    assert retrace_case([1, 0, 1, 0]) == pytest.approx(r[0] + G * 10)
    # Termination at step 1 (s_2 terminal): r_1 counts, no bootstrap; Q' past it may be NaN.
    junk = f32([0.0, 10.0], [NAN, NAN], [NAN, NAN], [NAN, NAN])
    assert retrace_case([0, 1, 0, 1], terminated=(False, True, False, False), q_next=junk) == pytest.approx(
        r[0] + G * r[1])
    # Termination at step 0: the target is r_0 alone.
    assert retrace_case([0, 1, 0, 1], terminated=(True, False, False, False), q_next=junk * NAN) == pytest.approx(r[0])
    # Truncation (time limit) at step 1: the trace is cut but the real s_2 is bootstrapped.
    assert retrace_case([0, 1, 0, 1], truncated=(False, True, False, False)) == pytest.approx(
        r[0] + G * r[1] + G**2 * 20)
    # H = 0 is the DQN target.
    y0 = greedy_retrace_target(f32(1.0), jnp.asarray([0]), f32(0.0), f32([1.0, 2.0]), b(False), b(False), G)
    assert float(y0) == pytest.approx(1 + G * 2)


# ----- the agent's targets on replayed data ----------------------------------------------------
_WARM: dict = {}


def warm(env_name: str, expansion: str, horizon: int):
    """A Train and one seed's runner state after warm-up (replay filled with uniform play)."""
    key = (env_name, expansion, horizon)
    if key not in _WARM:
        cfg = Config(env_name, agent="dqn", expansion=expansion, horizon=horizon, budget="smoke",
                     min_replay=256, total_steps=256 + 4)
        tr = Train(cfg)
        rs = jax.jit(lambda k: tr.warmup(tr.init(k))).lower(jax.random.PRNGKey(3)).compile(cfg.compiler_options)(jax.random.PRNGKey(3))
        _WARM[key] = (tr, rs)
    return _WARM[key]


def test_retrace_target_on_replay_windows_matches_a_direct_computation():
    """Cut-at-first-non-greedy n-step returns, computed step by step from the replayed
    observations ``obs[t]`` (the agent reads ``next_obs[t-1]`` instead)."""
    H = 5
    tr, rs = warm("breakout", "retrace", H)
    ag, target = tr.agent, rs.agent.target
    w = jax.device_get(rb.sample_windows(rs.replay, jax.random.PRNGKey(1), 64, H + 1))
    y = np.asarray(ag.critic_target(rs.agent, None, rs.norm, jax.tree_util.tree_map(jnp.asarray, w),
                                    jax.random.PRNGKey(0))[0])
    q_fn = jax.jit(lambda o: ag.q_values(target, o))
    q = lambda o: np.asarray(q_fn(jnp.asarray(o)))  # noqa: E731
    gamma = tr.config.gamma
    kinds = set()
    for i in range(y.shape[0]):
        total = float(w["reward"][i, 0])
        for t in range(H + 1):  # r_0..r_t are in total
            if w["terminated"][i, t]:
                kinds.add("terminated")
                break
            if w["truncated"][i, t] or t == H:
                total += gamma ** (t + 1) * q(w["next_obs"][i, t]).max()
                kinds.add("truncated" if w["truncated"][i, t] else "full")
                break
            q_next = q(w["obs"][i, t + 1])
            if q_next.argmax() != w["action"][i, t + 1]:
                total += gamma ** (t + 1) * q_next.max()
                kinds.add(f"cut at {t + 1}")
                break
            total += gamma ** (t + 1) * float(w["reward"][i, t + 1])
        assert float(y[i]) == pytest.approx(total, rel=1e-5, abs=1e-5), i
    assert {"terminated", "cut at 1", "cut at 2"} <= kinds, kinds


@pytest.mark.parametrize("env_name", ["asterix"])  # its step draws randomness every frame
def test_oracle_rollout_equals_stepping_the_real_env(env_name):
    """Restored from snapshots with the same keys and greedy actions, the oracle's rollouts are the
    real env's, and the CE target is the discounted sum along them plus max_a Q'(s_{H+1}, a)."""
    H, B = 10, 16
    tr = Train(Config(env_name, agent="dqn", expansion="critic", horizon=H, budget="smoke"))
    ag, env = tr.agent, tr.env
    # Real env states (uniform play, with resets), stepped directly from here on.
    step = jax.jit(env.step)
    keys = jax.random.split(jax.random.PRNGKey(5), B)
    states = [env.reset(k) for k in keys]
    rng = np.random.default_rng(0)
    for i in range(B):
        for _ in range(int(rng.integers(0, 60))):
            nxt = step(states[i], jnp.int32(rng.integers(env.num_actions)))
            states[i] = env.reset(jax.random.fold_in(keys[i], 1)) if bool(nxt.terminated) else nxt
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)
    batch = dict(next_snapshot=jax.vmap(env.snapshot)(stacked), next_obs=stacked.obs,
                 reward=jnp.linspace(0.0, 1.0, B), terminated=jnp.zeros(B, bool).at[B - 1].set(True))
    agent_state = ag.init(jax.random.PRNGKey(11), env.obs_shape)  # a Q' with varied greedy actions
    params = agent_state.target
    key = jax.random.PRNGKey(9)
    both = jax.jit(lambda s, bt, k: (ag.oracle_rollouts(s.target, bt, k), ag.critic_target(s, None, None, bt, k)[0]))
    ro, y = jax.device_get(both(agent_state, batch, key))

    start_keys = jax.random.split(jax.random.split(key)[0], B)  # as DynamicsModel.start receives them
    q = jax.jit(lambda o: ag.q_values(params, o))
    gamma, seen_actions, ended = tr.config.gamma, set(), 0
    for i in range(B - 1):
        state, total, discount = states[i].replace(key=start_keys[i]), float(batch["reward"][i]), gamma
        for t in range(H):
            a = int(jnp.argmax(q(state.obs)))
            seen_actions.add(a)
            state = step(state, jnp.int32(a))
            assert float(ro.rewards[i, t]) == float(state.reward)
            assert bool(ro.terminated[i, t]) == bool(state.terminated)
            np.testing.assert_array_equal(ro.obs[i, t + 1], state.obs)
            total += discount * float(state.reward)
            discount *= gamma
            if state.terminated:
                ended += 1
                assert ro.terminated[i, t:].all() and (ro.rewards[i, t + 1:] == 0).all()
                break
        else:
            total += discount * float(q(state.obs).max())
        assert float(y[i]) == pytest.approx(total, rel=1e-5, abs=1e-5)
    assert len(seen_actions) > 1
    # A terminal s_1: frozen rollout, the target is r_0.
    assert ro.terminated[B - 1].all() and (ro.rewards[B - 1] == 0).all()
    assert float(y[B - 1]) == pytest.approx(float(batch["reward"][B - 1]))
    # Fresh simulator randomness per key: the game's future differs under another key.
    other = jax.device_get(both(agent_state, batch, jax.random.PRNGKey(10))[0])
    assert not np.array_equal(other.obs, ro.obs)


# ----- whole runs ------------------------------------------------------------------------------
def fast_run(config: Config, progress: bool = False):
    """``train.run`` without XLA optimisation (the CLI's run function in these tests)."""
    return compiled_program(config)[1]()


def check_finite(result):
    m = result.metrics
    assert set(DQN_METRICS) <= set(m.columns)
    assert all(s.status == "ok" for s in result.seeds)
    assert len(m) == result.config.seeds * result.config.num_evals
    for col in DQN_METRICS:
        if col != "train_return":  # NaN when no episode ended in an interval
            assert np.isfinite(m[col]).all(), col
    assert (m.epsilon <= 1.0).all() and (m.epsilon >= result.config.dqn.eps_end).all()


def test_cli_runs_dqn_and_stores_its_record(tmp_path, monkeypatch, capsys):
    from dimreturn import cli
    from dimreturn.campaign import sweep
    from dimreturn.campaign.store import Store

    monkeypatch.setenv("DIMRETURN_JAX_CACHE", "off")
    monkeypatch.setattr(sweep, "train_run", fast_run)
    out = str(tmp_path / "r")
    argv = ["run", "--agent", "dqn", "--env", "breakout", "--budget", "smoke", "--out", out, "--no-progress"]
    assert cli.main(argv) == 0, capsys.readouterr()
    config = Config("breakout", agent="dqn", budget="smoke")
    assert Store(out).has(config)
    table = pd.read_parquet(tmp_path / "r" / config.key / "metrics.parquet")
    assert set(DQN_METRICS) <= set(table.columns) and np.isfinite(table.eval_return).all()


@pytest.mark.parametrize("env_name,expansion,horizon", [
    ("breakout", "critic", 3), ("breakout", "retrace", 3), (SECOND_GAME, "critic", 3), (SECOND_GAME, "retrace", 3)])
def test_smoke_run_finite_and_deterministic(env_name, expansion, horizon):
    config = Config(env_name, agent="dqn", expansion=expansion, horizon=horizon, budget="smoke")
    tr, run = compiled_program(config)
    runs = [run(), run()]
    check_finite(runs[0])
    pd.testing.assert_frame_equal(runs[0].metrics, runs[1].metrics, check_exact=True)
    # The seeds differ (vmapped seeds get their own keys).
    m = runs[0].metrics
    assert not np.array_equal(m[m.seed == 0].critic_loss.values, m[m.seed == 1].critic_loss.values)
    assert tr.agent.window == (horizon + 1 if expansion == "retrace" else 1)
    assert tr.agent.replay_fields["next_snapshot"] == (expansion == "critic")


def test_target_network_is_copied_every_target_period():
    tr, rs = warm("breakout", "none", 0)
    ag = tr.agent
    period = ag.target_period_updates
    state = rs.agent

    def body(s, k):
        s, _ = ag.update(s, rs.model, rs.norm, rs.replay, k, rs.step)
        same = jnp.all(jnp.stack([jnp.all(a == c) for a, c in zip(jax.tree_util.tree_leaves(s.online),
                                                                     jax.tree_util.tree_leaves(s.target))]))
        return s, same

    _, same = jax.jit(lambda s: jax.lax.scan(body, s, jax.random.split(jax.random.PRNGKey(0), 2 * period)))(state)
    expected = np.zeros(2 * period, bool)
    expected[period - 1::period] = True
    np.testing.assert_array_equal(np.asarray(same), expected)
    assert period == tr.config.dqn.target_period


def test_epsilon_schedule_and_behaviour_probabilities():
    tr, rs = warm("breakout", "none", 0)
    ag, cfg = tr.agent, tr.config
    start, steps = cfg.min_replay, cfg.dqn.eps_steps
    eps = [float(ag.epsilon(jnp.int32(s))) for s in (0, start, start + steps // 2, start + steps, 10**7)]
    assert eps == pytest.approx([1.0, 1.0, 0.55, 0.1, 0.1])
    # The stored log-prob is that of the chosen action under epsilon-greedy.
    obs = rb.fields(rs.replay)["obs"][:8, 0]
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    step = jnp.int32(start + steps)
    a, extras = jax.vmap(lambda o, k: ag.act(rs.agent, rs.norm, o, k, step))(obs, keys)
    greedy = jnp.argmax(ag.q_values(rs.agent.online, obs), -1)
    A = ag.num_actions
    expected = np.where(np.asarray(a == greedy), 0.1 / A + 0.9, 0.1 / A)
    np.testing.assert_allclose(np.exp(extras["log_prob"]), expected, rtol=1e-6)
    assert math.isclose(float(ag.random_act(jax.random.PRNGKey(0))[1]["log_prob"]), -math.log(A), rel_tol=1e-6)
