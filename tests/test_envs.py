"""dimreturn.envs: exact snapshot/restore on every env, action repeat, time limits, termination
rules, determinism, and the cartpole swing-up task.

Compilation dominates the cost of these tests on a CPU, so each env compiles one program: a
batched random-policy rollout (with resets) that records everything the tests below check,
compiled without XLA optimisation (compiles about twice as fast; the properties tested do
not depend on it).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dimreturn import config, envs
from dimreturn.compile_cache import UNOPTIMIZED, WITHOUT_FUSION_EMITTERS
from dimreturn.envs.cartpole import swingup_reward, tolerance

BATCH, STEPS = 4, 64  # 256 transitions per env: several episodes of the short ones
TOL = 1e-5
FAST_COMPILE = {**UNOPTIMIZED, **WITHOUT_FUSION_EMITTERS}  # these tests check logic, not rounding


def compile_fast(fn, *args):
    return jax.jit(fn).lower(*args).compile(FAST_COMPILE)


def rollout_program(env: envs.Env):
    """key -> per-step records of a random-policy rollout of BATCH envs with resets.

    Each step is taken twice in one batched call: from the state and from
    ``restore(snapshot(state))``.
    """

    def run(key):
        def body(carry, key):
            state, needs_reset = carry
            key_reset, key_action = jax.random.split(key)
            fresh = jax.vmap(env.reset)(jax.random.split(key_reset, BATCH))
            state = jax.vmap(envs.tree_where)(needs_reset, fresh, state)
            action = jax.vmap(env.random_action)(jax.random.split(key_action, BATCH))
            restored = jax.vmap(env.restore)(jax.vmap(env.snapshot)(state))
            both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), state, restored)
            stepped = jax.vmap(env.step)(both, jnp.concatenate([action, action]))
            nxt = jax.tree.map(lambda x: x[:BATCH], stepped)
            nxt_restored = jax.tree.map(lambda x: x[BATCH:], stepped)
            record = dict(
                obs=state.obs, restored_obs=restored.obs, action=action, next_obs=nxt.obs,
                reward=nxt.reward, terminated=nxt.terminated, truncated=nxt.truncated,
                r_next_obs=nxt_restored.obs, r_reward=nxt_restored.reward,
                r_terminated=nxt_restored.terminated, t=nxt.t, t_before=state.t,
            )
            return (nxt, nxt.terminated | nxt.truncated), record

        template = jax.tree.map(lambda s: jnp.zeros((BATCH,) + s.shape, s.dtype),
                                jax.eval_shape(env.reset, jax.random.PRNGKey(0)))
        init = (template, jnp.ones((BATCH,), bool))  # reset before the first step
        return jax.lax.scan(body, init, jax.random.split(key, STEPS))[1]

    return compile_fast(run, jax.random.PRNGKey(0))


_ROLLOUTS: dict[str, tuple] = {}


def rollouts(name: str):
    """Two rollouts with the same key and one with another key (one compilation per env)."""
    if name not in _ROLLOUTS:
        env = envs.make(name)
        program = rollout_program(env)
        a = jax.device_get(program(jax.random.PRNGKey(7)))
        b = jax.device_get(program(jax.random.PRNGKey(7)))
        c = jax.device_get(program(jax.random.PRNGKey(8)))
        _ROLLOUTS[name] = (env, a, b, c)
    return _ROLLOUTS[name]


# --------------------------------------------------------------------------------------------
# every env


@pytest.mark.parametrize("name", config.ENVS)
def test_snapshot_restore_is_exact_along_random_rollouts(name):
    env, rec, _, _ = rollouts(name)
    assert np.all(np.isfinite(rec["next_obs"])) and np.all(np.isfinite(rec["reward"]))
    np.testing.assert_allclose(rec["restored_obs"], rec["obs"], atol=TOL, rtol=0)
    np.testing.assert_allclose(rec["r_next_obs"], rec["next_obs"], atol=TOL, rtol=0)
    np.testing.assert_allclose(rec["r_reward"], rec["reward"], atol=TOL, rtol=0)
    np.testing.assert_array_equal(rec["r_terminated"], rec["terminated"])
    # The snapshot is no larger than the state it restarts, and holds only typed arrays.
    assert 0 < env.layout.size <= env.layout.full_size
    snap = jax.eval_shape(lambda k: env.snapshot(env.reset(k)), jax.random.PRNGKey(0))
    assert not any(x.weak_type for x in jax.tree.leaves(snap))
    assert sum(x.size for x in jax.tree.leaves(snap.sim)) == env.layout.size


@pytest.mark.parametrize("name", config.ENVS)
def test_same_key_same_rollout_bit_for_bit(name):
    _, a, b, c = rollouts(name)
    for field in a:
        np.testing.assert_array_equal(a[field], b[field], err_msg=field)
    assert not np.array_equal(a["next_obs"], c["next_obs"])


@pytest.mark.parametrize("name", config.CONTINUOUS_ENVS)
def test_termination_fn_agrees_with_env(name):
    env, rec, _, _ = rollouts(name)
    predicted = env.termination_fn(jnp.asarray(rec["obs"]), jnp.asarray(rec["action"]),
                                   jnp.asarray(rec["next_obs"]))
    np.testing.assert_array_equal(np.asarray(predicted), rec["terminated"])
    if name != "halfcheetah":  # it never terminates; the others must, under a random policy
        assert rec["terminated"].any(), "the rollout met no termination: the test proves nothing"


@pytest.mark.parametrize("name", config.DISCRETE_ENVS)
def test_minatar_termination_fn_says_why_it_is_missing(name):
    env = envs.make(name)
    obs = jnp.zeros(env.obs_shape)
    with pytest.raises(NotImplementedError, match="MinAtar"):
        env.termination_fn(obs, jnp.zeros((), jnp.int32), obs)


@pytest.mark.parametrize("name", config.ENVS)
def test_presets_episode_length_and_spaces(name):
    env, rec, _, _ = rollouts(name)
    preset = config.ENV_PRESETS[name]
    assert env.action_repeat == preset.action_repeat
    if preset.family == "brax":
        assert env.episode_steps == 1000 // preset.action_repeat
        assert not env.discrete and rec["action"].shape[-1] == env.action_size
        assert np.all(np.abs(rec["action"]) <= 1.0)
    else:
        assert env.action_repeat == 1 and env.discrete and env.num_actions >= 3
        assert env.episode_steps == (2500 if name == "freeway" else preset.episode_length)
        assert rec["obs"].dtype == np.float32 and rec["obs"].shape[-1] == env.obs_shape[-1] == env.obs_shape[2]
        assert np.all((rec["action"] >= 0) & (rec["action"] < env.num_actions))
    assert rec["obs"].shape[2:] == env.obs_shape


# --------------------------------------------------------------------------------------------
# action repeat, time limit, absorbing termination (inverted pendulum, cartpole swing-up)


CONSTANT_STEPS = 60
_CONSTANT: dict[tuple, object] = {}


def run_constant(env, action, t0=0, key=0):
    """The states of CONSTANT_STEPS agent steps with one action from ``reset(key)`` with ``t = t0``
    (one compilation per env; ``t`` does not change the dynamics, only the time limit)."""
    cache_key = (env.name, env.action_repeat, env.episode_steps)
    if cache_key not in _CONSTANT:
        def run(key, action, t0):
            state = env.reset(key).replace(t=t0)
            body = lambda s, _: (env.step(s, action), env.step(s, action))
            states = jax.lax.scan(body, state, None, length=CONSTANT_STEPS)[1]
            return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), state, states)

        _CONSTANT[cache_key] = compile_fast(run, jax.random.PRNGKey(0), jnp.zeros((env.action_size,)), jnp.int32(0))
    stacked = jax.device_get(_CONSTANT[cache_key](jax.random.PRNGKey(key), jnp.asarray(action, jnp.float32), jnp.int32(t0)))
    return [jax.tree.map(lambda x: x[i], stacked) for i in range(CONSTANT_STEPS + 1)]


def first_termination(states):
    return next(i for i, s in enumerate(states) if bool(s.terminated))


@pytest.mark.parametrize("name, push", [("cartpole_swingup", 0.7), ("inverted_pendulum", 0.01)])
def test_one_agent_step_is_action_repeat_raw_steps(name, push):
    env = envs.make(name)
    raw = envs.make(name, action_repeat=1)
    assert raw.episode_steps == 1000 and env.episode_steps == 1000 // env.action_repeat
    ar = env.action_repeat
    agent = run_constant(env, [push])
    sim = run_constant(raw, [push])
    n = min(CONSTANT_STEPS // ar, first_termination(agent) - 1 if any(s.terminated for s in agent) else 99)
    assert n >= 3
    for k in range(1, n + 1):
        np.testing.assert_allclose(agent[k].obs, sim[k * ar].obs, atol=1e-5)
        summed = sum(float(s.reward) for s in sim[(k - 1) * ar + 1: k * ar + 1])
        np.testing.assert_allclose(float(agent[k].reward), summed, rtol=1e-5)


def test_termination_inside_the_repeat_freezes_the_state_and_stops_reward():
    env = envs.make("inverted_pendulum")  # action repeat 4
    raw = envs.make("inverted_pendulum", action_repeat=1)
    sim = run_constant(raw, [1.0])
    first = first_termination(sim)
    assert first % env.action_repeat != 0, "pick a push that terminates mid-repeat"
    agent = run_constant(env, [1.0])
    k = first_termination(agent)
    assert k == math.ceil(first / env.action_repeat)
    # The agent step ends on the terminal sub-step: its observation, and the reward of the
    # sub-steps up to it (1 per sub-step in the pendulum).
    np.testing.assert_allclose(agent[k].obs, sim[first].obs, atol=1e-5)
    assert float(agent[k].reward) == first - (k - 1) * env.action_repeat


def test_terminated_state_is_absorbing_and_finite():
    """Brax's generalized pendulum reaches NaN 30-60 steps past its termination; ours stays put."""
    env = envs.make("inverted_pendulum")
    states = run_constant(env, [1.0])
    k = first_termination(states)
    terminal, after = states[k], states[-1]
    assert len(states) - 1 - k >= 25  # at least 100 simulator steps past the termination
    np.testing.assert_array_equal(after.obs, terminal.obs)
    assert bool(after.terminated) and not bool(after.truncated) and float(after.reward) == 0.0
    assert int(after.t) == int(terminal.t)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(after.sim) if x.dtype.kind == "f")
    # Its gradient is finite too (actor expansion back-propagates through such rollouts).
    before = jax.tree.map(jnp.asarray, states[k - 1])

    def ret(actions):
        def body(s, a):
            s = env.step(s, a)
            return s, s.reward + jnp.sum(s.obs)
        return jnp.sum(jax.lax.scan(body, before, actions)[1])

    actions = jnp.full((20, 1), 0.5)
    grad = compile_fast(jax.grad(ret), actions)(actions)
    assert bool(jnp.all(jnp.isfinite(grad))) and bool(jnp.any(grad != 0))


def test_truncation_at_the_time_limit_not_at_a_termination():
    assert envs.make("cartpole_swingup", episode_length=20).episode_steps == 10
    env = envs.make("cartpole_swingup")
    # Hanging and unforced, the cart never leaves |x| < 1: 10 steps before the limit ...
    still = run_constant(env, [0.0], t0=env.episode_steps - 10)[:13]
    assert [bool(s.truncated) for s in still[1:]] == [False] * 9 + [True] * 3
    assert not any(bool(s.terminated) for s in still)
    # A termination on the last step of the episode is a termination, not a truncation.
    pendulum = envs.make("inverted_pendulum")
    k = first_termination(run_constant(pendulum, [1.0]))
    states = run_constant(pendulum, [1.0], t0=pendulum.episode_steps - k)
    assert int(states[k].t) == pendulum.episode_steps
    assert bool(states[k].terminated) and not bool(states[k].truncated)
    assert not any(bool(s.truncated) for s in states)
    alive = run_constant(pendulum, [0.0], t0=pendulum.episode_steps - 1)[1]
    assert not bool(alive.terminated) and bool(alive.truncated)


# --------------------------------------------------------------------------------------------
# cartpole swing-up


def test_tolerance_matches_dm_control_formula():
    # gaussian, value_at_margin 0.1: exp(-0.5 (d s)^2), s = sqrt(-2 ln 0.1)
    s = math.sqrt(-2 * math.log(0.1))
    for x, margin in [(0.0, 2.0), (0.5, 2.0), (-2.0, 2.0), (3.0, 2.0), (5.0, 5.0), (-1.3, 5.0)]:
        expected = math.exp(-0.5 * (abs(x) / margin * s) ** 2)
        assert float(tolerance(x, margin=margin)) == pytest.approx(expected, rel=1e-6)
    assert float(tolerance(2.0, margin=2.0)) == pytest.approx(0.1, rel=1e-6)  # value at margin
    # quadratic, value_at_margin 0: 1 - d^2 inside the margin, 0 outside
    for a, expected in [(0.0, 1.0), (0.5, 0.75), (-0.5, 0.75), (1.0, 0.0), (1.5, 0.0)]:
        got = float(tolerance(a, margin=1, value_at_margin=0, sigmoid="quadratic"))
        assert got == pytest.approx(expected, abs=1e-7)
    assert float(tolerance(0.7, margin=1, value_at_margin=0.5, sigmoid="quadratic")) == pytest.approx(1 - 0.49 * 0.5)
    # bounds and margin 0
    assert float(tolerance(0.3, bounds=(0.0, 1.0))) == 1.0 and float(tolerance(1.3, bounds=(0.0, 1.0))) == 0.0
    assert float(tolerance(1.5, bounds=(0.0, 1.0), margin=0.5)) == pytest.approx(0.1, rel=1e-6)
    with pytest.raises(ValueError, match="sigmoid"):
        tolerance(0.0, margin=1.0, sigmoid="hyperbolic")


def test_swingup_reward_is_one_only_upright_centred_still_without_control():
    def obs(x=0.0, theta=0.0, x_dot=0.0, theta_dot=0.0):
        return jnp.array([x, math.cos(theta), math.sin(theta), x_dot, theta_dot])

    zero = jnp.array([0.0])
    assert float(swingup_reward(obs(), zero)) == pytest.approx(1.0, abs=1e-7)
    for o, a in [(obs(theta=0.3), zero), (obs(x=0.3), zero), (obs(theta_dot=0.5), zero), (obs(), jnp.array([0.3])),
                 (obs(theta=math.pi), zero)]:
        assert float(swingup_reward(o, a)) < 0.999
    assert float(swingup_reward(obs(theta=math.pi), zero)) == pytest.approx(0.0, abs=1e-7)  # hanging: upright = 0
    # The pieces, at a point: upright 0.75 (cos = 0.5), centred (1 + 0.1)/2 at |x| = 2 ...
    got = float(swingup_reward(jnp.array([2.0, 0.5, 0.8, 0.0, 5.0]), jnp.array([1.0])))
    assert got == pytest.approx(0.75 * 0.55 * 0.8 * 0.55, rel=1e-5)


def test_swingup_starts_hanging_down_and_terminates_off_the_rail():
    env, rec, _, _ = rollouts("cartpole_swingup")
    start = rec["obs"][rec["t_before"] == 0]  # the first observation of every episode
    assert len(start) >= BATCH
    x, cos, sin, x_dot, theta_dot = start.T
    assert np.all(x == 0) and np.all(x_dot == 0)
    theta = np.arctan2(sin, cos)  # near +-pi
    assert np.all(np.abs(np.abs(theta) - np.pi) <= 0.01 + 1e-6) and np.all(np.abs(theta_dot) <= 0.01)
    assert np.std(theta_dot) > 0  # randomised
    # pushed one way, the cart leaves |x| <= 1 and the episode terminates (before the rail's end)
    states = run_constant(env, [1.0])
    k = first_termination(states)
    assert 1.0 < float(states[k].obs[0]) < 1.5 and float(states[k - 1].obs[0]) <= 1.0
