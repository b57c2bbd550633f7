"""Environment benchmarks: the numbers behind book/envs.md.

    JAX_PLATFORMS=cpu .venv/bin/python benchmarks/envs.py              # every env, chosen backend
    JAX_PLATFORMS=cpu .venv/bin/python benchmarks/envs.py --backends   # the backend choice
    JAX_PLATFORMS=cpu .venv/bin/python benchmarks/envs.py --mujoco     # free-running vs MuJoCo

Default table, per env on its chosen backend: simulator steps/s at batch 1 and 128 inside
``lax.scan`` (median over repeats, compilation excluded); the cost of restoring 256 snapshots
and rolling each H=5 agent steps with random actions (what the oracle does per update);
snapshot size in numbers per state.

``--backends``, per Brax env and backend (generalized, positional, spring, mjx): steps/s;
one-step agreement with MuJoCo (from MuJoCo's own states along a random-action trajectory,
MuJoCo run with the backend's timestep and gear); snapshot fidelity (max error of the next
observation after restore, along random rollouts with resets) and size; and differentiability
(the gradient of a 10-step return with respect to the actions, from 8 states reached by
random play: finite or not, and its median magnitude).

Prints markdown. Stepping uses one core; run nothing else alongside for clean numbers.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import io
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

with contextlib.redirect_stdout(io.StringIO()):  # brax prints "Failed to import warp" on stdout
    import brax.envs  # noqa: F401

from dimreturn import config, envs


def median_time(fn, *args, repeats=5):
    jax.block_until_ready(fn(*args))  # compile and warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def steps_per_second(env: envs.Env, batch: int, steps: int) -> float:
    """Simulator steps per second (agent steps x action repeat) of random actions in a scan."""

    @jax.jit
    def run(key):
        state = jax.vmap(env.reset)(jax.random.split(key, batch))

        def body(state, key):
            action = jax.vmap(env.random_action)(jax.random.split(key, batch))
            return jax.vmap(env.step)(state, action), None

        return jax.lax.scan(body, state, jax.random.split(key, steps))[0].reward

    return batch * steps * env.action_repeat / median_time(run, jax.random.PRNGKey(0))


def random_snapshots(env: envs.Env, batch: int, steps: int, key):
    """Snapshots of ``batch`` states after ``steps`` random steps (with resets)."""

    @jax.jit
    def run(key):
        state = jax.vmap(env.reset)(jax.random.split(key, batch))

        def body(state, key):
            ka, kr = jax.random.split(key)
            action = jax.vmap(env.random_action)(jax.random.split(ka, batch))
            nxt = jax.vmap(env.step)(state, action)
            fresh = jax.vmap(env.reset)(jax.random.split(kr, batch))
            return jax.vmap(envs.tree_where)(nxt.terminated | nxt.truncated, fresh, nxt), None

        return jax.vmap(env.snapshot)(jax.lax.scan(body, state, jax.random.split(key, steps))[0])

    return run(key)


def restore_rollout_seconds(env: envs.Env, batch=256, horizon=5) -> float:
    snaps = random_snapshots(env, batch, 20, jax.random.PRNGKey(1))

    @jax.jit
    def run(snaps, key):
        state = jax.vmap(env.restore)(snaps)

        def body(state, key):
            action = jax.vmap(env.random_action)(jax.random.split(key, batch))
            state = jax.vmap(env.step)(state, action)
            return state, state.reward

        return jax.lax.scan(body, state, jax.random.split(key, horizon))[1]

    return median_time(run, snaps, jax.random.PRNGKey(2))


def fmt_rate(x: float) -> str:
    return f"{x / 1e6:.2f}M" if x >= 1e6 else f"{x / 1e3:.1f}k" if x >= 1e3 else f"{x:.0f}"


def default_table(names) -> None:
    print("| env | backend | AR | sim steps/s, batch 1 | sim steps/s, batch 128 | restore + H=5 rollouts, 256 snapshots | snapshot (numbers) | full state |")
    print("|---|---|---|---|---|---|---|---|")
    for name in names:
        env = envs.make(name)
        b1 = steps_per_second(env, 1, 200)
        b128 = steps_per_second(env, 128, 20)
        rr = restore_rollout_seconds(env)
        print(f"| {name} | {env.backend} | {env.action_repeat} | {fmt_rate(b1)} | {fmt_rate(b128)} | {rr * 1e3:.1f} ms "
              f"| {env.snapshot_size} | {env.layout.full_size} |", flush=True)


# --------------------------------------------------------------------------------------------
# backend choice


def mujoco_one_step_error(env: envs.Env, steps=200, seed=0) -> float:
    """Max |Brax one env step - MuJoCo one env step| in (q, qd), from MuJoCo's states.

    MuJoCo runs the backend's timestep, frame count and gear, with random controls, and
    restarts from a reset-like state whenever the env's termination rule holds (so the
    comparison stays where the env is used: the pendulum inside 0.2 rad, the cart inside
    |x| < 1). Hinge-angle differences are wrapped (positional reports angles in [-pi, pi]).
    """
    import mujoco

    benv = env.brax_env
    sys_ = benv.sys
    model = copy.deepcopy(sys_.mj_model)  # leave the env's own model alone
    model.opt.timestep = float(sys_.opt.timestep)
    model.actuator_gear[:, 0] = np.asarray(sys_.actuator.gear)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(seed)
    low, high = np.asarray(sys_.actuator.ctrl_range).T
    nq = model.nq
    observe = jax.jit(lambda q, qd: benv._get_obs(benv.pipeline_init(q, qd)))

    def restart():
        data.qpos[:] = np.asarray(sys_.init_q) + rng.uniform(-0.005, 0.005, nq)
        data.qvel[:] = rng.uniform(-0.005, 0.005, model.nv)
        if env.name == "cartpole_swingup":
            data.qpos[1] = np.pi + rng.uniform(-0.01, 0.01)
        mujoco.mj_forward(model, data)

    restart()
    starts, ctrls, targets = [], [], []
    for _ in range(steps):
        ctrl = rng.uniform(low, high)
        starts.append(np.r_[data.qpos, data.qvel])
        data.ctrl[:] = ctrl
        for _ in range(benv._n_frames):
            mujoco.mj_step(model, data)
        ctrls.append(ctrl)
        targets.append(np.r_[data.qpos, data.qvel])
        obs = observe(jnp.asarray(data.qpos, jnp.float32), jnp.asarray(data.qvel, jnp.float32))
        if bool(env.termination_fn(obs, None, obs)):
            restart()
    starts, ctrls, targets = (np.asarray(x, np.float32) for x in (starts, ctrls, targets))

    @jax.jit
    def one_step(start, ctrl):
        ps = benv.pipeline_init(start[:nq], start[nq:])
        ps = benv.pipeline_step(ps, ctrl)
        return jnp.concatenate([ps.q, ps.qd])

    out = np.asarray(jax.vmap(one_step)(starts, ctrls))
    diff = out - targets
    hinge = np.r_[model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE, np.zeros(model.nv, bool)]
    diff[:, hinge] = (diff[:, hinge] + np.pi) % (2 * np.pi) - np.pi  # positional wraps angles
    return float(np.max(np.abs(diff))) if np.all(np.isfinite(out)) else float("nan")


def mujoco_free_running_error(env: envs.Env, steps=250, seed=0) -> tuple[int, float]:
    """(n, max |Brax - MuJoCo| in (q, qd)) over one trajectory that both run freely from the same
    start with the same controls, until the env's termination rule holds (at most ``steps``).
    Controls: random plus a pull to the centre that keeps a cart inside |x| < 1."""
    import mujoco

    benv = env.brax_env
    sys_ = benv.sys
    model = copy.deepcopy(sys_.mj_model)  # leave the env's own model alone
    model.opt.timestep = float(sys_.opt.timestep)
    model.actuator_gear[:, 0] = np.asarray(sys_.actuator.gear)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(seed)
    low, high = np.asarray(sys_.actuator.ctrl_range).T
    data.qpos[:] = np.asarray(sys_.init_q) + rng.uniform(-0.005, 0.005, model.nq)
    if env.name == "cartpole_swingup":
        data.qpos[1] = np.pi + 0.005
    start = np.r_[data.qpos, data.qvel].astype(np.float32)
    nq = model.nq
    observe = jax.jit(lambda q, qd: benv._get_obs(benv.pipeline_init(q, qd)))
    ctrls, ref = [], []
    for _ in range(steps):
        ctrl = np.clip(rng.uniform(low, high) - (high - low) * data.qpos[0], low, high)
        data.ctrl[:] = ctrl
        for _ in range(benv._n_frames):
            mujoco.mj_step(model, data)
        ctrls.append(ctrl)
        ref.append(np.r_[data.qpos, data.qvel])
        obs = observe(jnp.asarray(data.qpos, jnp.float32), jnp.asarray(data.qvel, jnp.float32))
        if bool(env.termination_fn(obs, None, obs)):
            break

    @jax.jit
    def run(start, ctrls):
        def body(ps, ctrl):
            ps = benv.pipeline_step(ps, ctrl)
            return ps, jnp.concatenate([ps.q, ps.qd])
        return jax.lax.scan(body, benv.pipeline_init(start[:nq], start[nq:]), ctrls)[1]

    out = np.asarray(run(jnp.asarray(start), jnp.asarray(np.asarray(ctrls, np.float32))))
    diff = out - np.asarray(ref)
    hinge = np.r_[model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE, np.zeros(model.nv, bool)]
    diff[:, hinge] = (diff[:, hinge] + np.pi) % (2 * np.pi) - np.pi
    diff = np.where(np.isfinite(diff), np.abs(diff), np.inf)
    return len(ctrls), float(diff.max())


def mujoco_free_table(names, backends) -> None:
    print("| env | backend | env steps compared (until termination, at most 250) | max error vs MuJoCo |")
    print("|---|---|---|---|")
    for name in names:
        for backend in backends:
            result = attempt(mujoco_free_running_error, envs.make(name, action_repeat=1, backend=backend))
            cells = [result, ""] if isinstance(result, str) else [str(result[0]), f"{result[1]:.1e}"]
            print(f"| {name} | {backend} | " + " | ".join(cells) + " |", flush=True)


def snapshot_fidelity(env: envs.Env, batch=16, steps=64) -> float:
    @jax.jit
    def run(key):
        state = jax.vmap(env.reset)(jax.random.split(key, batch))

        def body(state, key):
            ka, kr = jax.random.split(key)
            action = jax.vmap(env.random_action)(jax.random.split(ka, batch))
            nxt = jax.vmap(env.step)(state, action)
            again = jax.vmap(env.step)(jax.vmap(env.restore)(jax.vmap(env.snapshot)(state)), action)
            err = jnp.max(jnp.abs(nxt.obs - again.obs))
            fresh = jax.vmap(env.reset)(jax.random.split(kr, batch))
            return jax.vmap(envs.tree_where)(nxt.terminated | nxt.truncated, fresh, nxt), err

        return jnp.max(jax.lax.scan(body, state, jax.random.split(key, steps))[1])

    return float(run(jax.random.PRNGKey(3)))


def return_gradient(env: envs.Env, batch=8, horizon=10):
    """(all finite, mean |dJ/d action|) from states reached by 10 random steps, where J is
    the return over ``horizon`` agent steps plus the sum of the last observation (a stand-in
    for the critic at the end of an actor-expansion rollout; the pendulum's reward is constant,
    so its return alone has zero gradient)."""
    snaps = random_snapshots(env, batch, 10, jax.random.PRNGKey(4))

    def objective(snap, actions):
        def body(state, action):
            state = env.step(state, action)
            return state, state.reward
        last, rewards = jax.lax.scan(body, env.restore(snap), actions)
        return jnp.sum(rewards) + jnp.sum(last.obs)

    actions = jax.random.uniform(jax.random.PRNGKey(5), (batch, horizon, env.action_size), minval=-1, maxval=1)
    grad = np.asarray(jax.jit(jax.vmap(jax.grad(objective, argnums=1)))(snaps, actions))
    return bool(np.all(np.isfinite(grad))), float(np.nanmean(np.abs(grad)))


def attempt(fn, *args):
    """``fn(*args)``, or the reason it failed as a table cell."""
    try:
        return fn(*args)
    except Exception as err:  # a backend that cannot do something is a result too
        return f"failed: {type(err).__name__}: {str(err).splitlines()[0][:70]}"


def cell(x, spec):
    """A measured number as a table cell by ``spec`` (a format or a function); a failure's text as it is."""
    return x if isinstance(x, str) else format(x, spec) if not callable(spec) else spec(x)


BACKEND_COLUMNS = {
    "steps1": "env steps/s, batch 1",
    "steps128": "env steps/s, batch 128",
    "mujoco": "one-step error vs MuJoCo",
    "snapshot": "snapshot error",
    "size": "snapshot (numbers)",
    "gradient": "gradient finite, mean abs",
}


def backend_table(names, backends, columns=tuple(BACKEND_COLUMNS)) -> None:
    print("| env | backend | dt | " + " | ".join(BACKEND_COLUMNS[c] for c in columns) + " |")
    print("|---|---|---|" + "---|" * len(columns))
    for name in names:
        for backend in backends:
            env = envs.make(name, action_repeat=1, backend=backend)  # raw env steps
            cells = []
            for column in columns:
                if column == "steps1":
                    cells.append(cell(attempt(steps_per_second, env, 1, 200), fmt_rate))
                elif column == "steps128":
                    cells.append(cell(attempt(steps_per_second, env, 128, 20), fmt_rate))
                elif column == "mujoco":
                    cells.append(cell(attempt(mujoco_one_step_error, env), ".1e"))
                elif column == "snapshot":
                    cells.append(cell(attempt(snapshot_fidelity, env), ".1e"))
                elif column == "size":
                    cells.append(str(env.snapshot_size))
                elif column == "gradient":
                    grad = attempt(return_gradient, envs.make(name, backend=backend))
                    cells.append(grad if isinstance(grad, str) else f"{'yes' if grad[0] else 'NO'}, {grad[1]:.1e}")
            print(f"| {name} | {backend} | {float(env.brax_env.dt):.3f} | " + " | ".join(cells) + " |", flush=True)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backends", action="store_true", help="the backend-choice table (Brax envs)")
    parser.add_argument("--mujoco", action="store_true",
                        help="free-running agreement with MuJoCo (inverted pendulum, cartpole swing-up)")
    parser.add_argument("--envs", nargs="*", default=None, help="subset of envs")
    parser.add_argument("--backend-list", nargs="*", default=list(envs.BRAX_BACKENDS))
    parser.add_argument("--columns", nargs="*", default=list(BACKEND_COLUMNS), choices=list(BACKEND_COLUMNS),
                        help="columns of the --backends table")
    args = parser.parse_args(argv)
    print(f"<!-- jax {jax.__version__}, {jax.devices()[0].device_kind}, {time.strftime('%Y-%m-%d')} -->")
    if args.mujoco:
        mujoco_free_table(args.envs or ["inverted_pendulum", "cartpole_swingup"], args.backend_list)
    elif args.backends:
        backend_table(args.envs or list(config.CONTINUOUS_ENVS), args.backend_list, args.columns)
    else:
        default_table(args.envs or list(config.ENVS))


if __name__ == "__main__":
    main(sys.argv[1:])
