"""The authors' locomotion tasks (dimreturn.envs.locomotion): the system carries their definition,
and reward, termination and observation equal what the definition gives, computed by hand (numpy)
from the simulator's own state. Snapshot exactness and the termination function on observations
are tested for every env in tests/test_envs.py."""

from __future__ import annotations

import contextlib
import io

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dimreturn import envs
from dimreturn.compile_cache import UNOPTIMIZED, WITHOUT_FUSION_EMITTERS
from dimreturn.envs.locomotion import TASKS

with contextlib.redirect_stdout(io.StringIO()):
    import brax.envs  # noqa: F401

FAST_COMPILE = {**UNOPTIMIZED, **WITHOUT_FUSION_EMITTERS}
STEPS = 40


def _rollout(name):
    """A random-action trajectory of one simulator step at a time: the Brax env's states and outputs."""
    env = envs.make(name)
    brax_env = env.brax_env

    def run(key):
        state = brax_env.reset(key)

        def body(state, key):
            action = jax.random.uniform(key, (brax_env.action_size,), minval=-1, maxval=1)
            nxt = brax_env.step(state, action)
            return nxt, (state.pipeline_state, nxt.pipeline_state, action, nxt.obs, nxt.reward, nxt.done)

        return jax.lax.scan(body, state, jax.random.split(key, STEPS))[1]

    return env, jax.device_get(compile_fast(run, jax.random.PRNGKey(0))(jax.random.PRNGKey(3)))


def compile_fast(fn, *args):
    return jax.jit(fn).lower(*args).compile(FAST_COMPILE)


_CACHE = {}


def rollout(name):
    if name not in _CACHE:
        _CACHE[name] = _rollout(name)
    return _CACHE[name]


@pytest.mark.parametrize("name", list(TASKS))
def test_the_system_carries_the_authors_definition(name):
    env, _ = rollout(name)
    task, sys = TASKS[name], env.brax_env.sys
    assert env.backend == "positional"
    assert float(env.brax_env.dt) == pytest.approx(task.dt)  # one simulator step
    assert env.brax_env._n_frames == task.substeps
    assert float(sys.opt.timestep) == pytest.approx(task.dt / task.substeps)
    np.testing.assert_allclose(sys.link.inertia.mass, task.masses, rtol=1e-6)
    np.testing.assert_allclose(sys.link.inertia.i, np.asarray(task.inertia)[:, None, None] * np.eye(3), rtol=1e-6)
    np.testing.assert_allclose(sys.actuator.gear, task.strength)
    np.testing.assert_allclose(sys.link.constraint_ang_damping, task.joint_damping)
    np.testing.assert_allclose(sys.geom_friction[:, 0], task.friction, rtol=1e-6)
    assert float(sys.vel_damping) == pytest.approx(task.vel_damping)
    assert float(sys.ang_damping) == pytest.approx(task.ang_damping)
    # Every body collides with the floor and with nothing else (the authors' collide_include), but
    # the geoms the task keeps off it (HalfCheetah's head), by MuJoCo's rule: geoms i, j collide if
    # contype_i & conaffinity_j or contype_j & conaffinity_i.
    contype, conaffinity = np.asarray(sys.geom_contype), np.asarray(sys.geom_conaffinity)
    n = len(contype)
    pairs = {(i, j) for i in range(n) for j in range(i + 1, n)
             if (contype[i] & conaffinity[j]) or (contype[j] & conaffinity[i])}
    floor = int(np.flatnonzero(np.asarray(sys.geom_type) == 0)[0])  # mjGEOM_PLANE
    off = {g for g in range(n) if sys.mj_model.geom(g).name in task.floorless}
    assert len(off) == len(task.floorless)
    assert pairs == {tuple(sorted((floor, g))) for g in range(n) if g != floor and g not in off}


@pytest.mark.parametrize("name", list(TASKS))
def test_reward_and_done_are_the_authors_formulas(name):
    env, (before, after, action, obs, reward, done) = rollout(name)
    task = TASKS[name]
    mass = np.asarray(task.masses)
    if task.forward == "com":  # centre-of-mass x-velocity (Hopper, Walker2d)
        com = lambda pos: (pos[..., 0] * mass).sum(-1) / mass.sum()  # noqa: E731
        velocity = (com(after.x.pos) - com(before.x.pos)) / task.dt
    else:  # torso x-velocity (HalfCheetah)
        velocity = (after.x.pos[:, 0, 0] - before.x.pos[:, 0, 0]) / task.dt
    expected = velocity + task.healthy_reward - task.ctrl_cost * (action**2).sum(-1)
    np.testing.assert_allclose(reward, expected, rtol=1e-5, atol=1e-5)
    z = after.x.pos[:, 0, 2]
    if task.healthy_z is None:
        assert not done.any()
    else:
        low, high = task.healthy_z
        np.testing.assert_array_equal(done, ((z < low) | (z > high)).astype(np.float32))


@pytest.mark.parametrize("name", list(TASKS))
def test_observation_is_the_authors_layout(name):
    env, (_, after, _, obs, _, _) = rollout(name)
    task = TASKS[name]
    joints = after.q.shape[-1] - 3  # rootx, rootz, rooty, then the actuated joints
    parts = [after.x.pos[:, 0, 2:], after.x.rot[:, 0], after.q[:, 3:], after.xd.vel[:, 0]]
    if task.observe_angular_velocity:
        parts.append(after.xd.ang[:, 0])
    parts.append(after.qd[:, 3:])
    np.testing.assert_array_equal(obs, np.concatenate(parts, axis=-1))
    assert obs.shape[-1] == 1 + 4 + joints + 3 + (3 if task.observe_angular_velocity else 0) + joints
    assert env.obs_shape == (obs.shape[-1],)


@pytest.mark.parametrize("name", list(TASKS))
def test_reset_noise_is_the_authors(name):
    env, _ = rollout(name)
    task, brax_env = TASKS[name], env.brax_env
    keys = jax.random.split(jax.random.PRNGKey(5), 256)
    states = compile_fast(jax.vmap(brax_env.reset), keys)(keys).pipeline_state
    q, qd, init = np.asarray(states.q), np.asarray(states.qd), np.asarray(brax_env.sys.init_q)
    offset = q[:, 3:] - init[3:]
    assert np.all(np.abs(offset) <= task.reset_noise) and np.all(np.abs(qd[:, 3:]) <= task.reset_noise)
    assert np.abs(offset).max() > 0.9 * task.reset_noise  # uniform over the whole range
    np.testing.assert_array_equal(q[:, :3], np.broadcast_to(init[:3], q[:, :3].shape))
    np.testing.assert_array_equal(qd[:, :3], 0.0)


@pytest.mark.parametrize("name", ["hopper", "halfcheetah"])
def test_torque_sign_is_the_authors(name):
    # The authors' Hopper and Walker2d apply -action to the joints, HalfCheetah +action: one env
    # step equals one pipeline step with that control.
    env, (before, after, action, _, _, _) = rollout(name)
    brax_env = env.brax_env
    first = jax.tree.map(lambda x: x[0], before)
    control = TASKS[name].torque_sign * jnp.asarray(action[0])
    step = compile_fast(brax_env.pipeline_step, first, control)
    np.testing.assert_allclose(step(first, control).q, after.q[0], rtol=0, atol=1e-6)
    assert np.abs(np.asarray(step(first, -control).q) - after.q[0]).max() > 1e-4


def _top_speed(name: str, batch: int = 4, steps: int = 400) -> float:
    """The largest body speed (m/s) along ``batch`` random-action episodes of ``steps`` simulator
    steps from reset, never reset again (HalfCheetah has no termination)."""
    brax_env = envs.make(name).brax_env

    def run(key):
        state = jax.vmap(brax_env.reset)(jax.random.split(key, batch))

        def body(state, key):
            action = jax.random.uniform(key, (batch, brax_env.action_size), minval=-1, maxval=1)
            state = jax.vmap(brax_env.step)(state, action)
            return state, jnp.max(jnp.linalg.norm(state.pipeline_state.xd.vel, axis=-1))

        return jnp.max(jax.lax.scan(body, state, jax.random.split(key, steps))[1])

    return float(compile_fast(run, jax.random.PRNGKey(0))(jax.random.PRNGKey(11)))


def test_a_random_halfcheetah_stays_physically_sane():
    """Under a random policy no body of HalfCheetah moves faster than 20 m/s (Brax 0.14's own
    HalfCheetah stays under 8). With both of the torso's capsules against the floor, as the authors'
    config has them, `positional` throws the torso to 45 m/s and a body passes 20 m/s in about 10 %
    of steps: the task keeps the head's capsule off the floor (``Task.floorless``)."""
    assert TASKS["halfcheetah"].floorless == ("head",)
    assert _top_speed("halfcheetah") < 20.0
