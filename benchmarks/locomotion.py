"""The simulator for the authors' locomotion tasks, chosen by measurement (book/envs.md).

    JAX_PLATFORMS=cpu .venv/bin/python benchmarks/locomotion.py [--envs hopper ...] [--backends positional ...]

Per task (``dimreturn.envs.locomotion``) and Brax pipeline (positional, spring, generalized):
- simulator steps/s at batch 128 inside ``lax.scan`` (``benchmarks/envs.py``);
- the CPU seconds of one SAC-CE (oracle) update at H = 3 and batch 256 with one env step
  (``dimreturn.campaign.costs.measure`` on a one-env, one-seed config: the median timed segment less its
  evaluation, per vectorised step);
- whether the reverse-mode gradient of a 30-step return with respect to the actions stays finite
  from states reached by random play (actor expansion back-propagates through H <= 30 steps),
  and its mean magnitude;
- whether a whole random-policy episode stays physically sane: every number finite, the torso
  between the floor and 3 m, no body faster than 50 m/s (range of torso heights and the largest
  speed shown);
- with ``--trained``, the same for an episode of a trained policy: SAC H = 0 trained on the task at
  the quick budget with one seed (minutes to an hour per task and pipeline here).

``--tasks`` prints, per task, the authors' definition (which ours is) beside Brax 0.14's env of
the same name, read from both systems, and the deviations that remain
(``dimreturn.envs.locomotion.deviations``): book/measured/locomotion_tasks.md.

Prints markdown. Stepping uses one core; run nothing heavy alongside for clean numbers.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

with contextlib.redirect_stdout(io.StringIO()):  # brax prints "Failed to import warp" on stdout
    import brax.envs  # noqa: F401

from dimreturn import envs
from dimreturn.envs import brax_envs, locomotion

_spec = importlib.util.spec_from_file_location("env_benchmarks", Path(__file__).with_name("envs.py"))
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def on_backend(name: str, backend: str) -> None:
    """Train and envs.make build ``name`` on ``backend`` from now on in this process (``envs.make``
    caches an env per backend, so the default's change is all it takes)."""
    brax_envs.BACKENDS[name] = backend


def update_cpu_seconds(name: str, horizon: int = 3) -> float:
    from dimreturn.config import Config
    from dimreturn.campaign.costs import measure

    config = Config(name, agent="sac", expansion="critic", model="oracle", horizon=horizon, budget="quick",
                    seeds=1, num_envs=1, batch_size=256, min_replay=256, total_steps=256 + 50 * 64,
                    episode_length=1000)
    return measure(config, segments=3).step_cpu_s


def episode(env: envs.Env, act=None, batch: int = 8) -> dict:
    """Torso height range, largest body speed and finiteness along ``batch`` whole episodes (no
    reset) under ``act(obs, key) -> action``; default: uniform random actions."""
    act = act or (lambda obs, key: env.random_action(key))

    @jax.jit
    def run(key):
        state = jax.vmap(env.reset)(jax.random.split(key, batch))

        def body(state, key):
            action = jax.vmap(act)(state.obs, jax.random.split(key, batch))
            state = jax.vmap(env.step)(state, action)
            xd = state.sim.xd.vel
            return state, (state.sim.x.pos[:, 0, 2], jnp.max(jnp.linalg.norm(xd, axis=-1), axis=-1),
                           jnp.all(jnp.isfinite(state.obs), axis=-1))

        return jax.lax.scan(body, state, jax.random.split(key, env.episode_steps))[1]

    z, speed, finite = map(np.asarray, run(jax.random.PRNGKey(11)))
    return dict(z_min=float(np.nanmin(z)), z_max=float(np.nanmax(z)), speed=float(np.nanmax(speed)),
                finite=bool(finite.all()), sane=bool(finite.all() and np.nanmin(z) > 0 and np.nanmax(z) < 3
                                                     and np.nanmax(speed) < 50))


def trained_episode(name: str, transitions: int | None = None) -> dict:
    """:func:`episode` under the evaluation policy (SAC's stochastic one) of SAC H = 0 trained on
    ``name`` at the quick budget with one seed (``transitions``: fewer than quick's), and that
    run's last evaluation return: a policy that moves the body as training makes it, which random
    actions do not (a hopper that hops, a cheetah that runs)."""
    from dimreturn.config import Config
    from dimreturn.rl.train import Train

    changes = {} if transitions is None else dict(total_steps=transitions)
    train = Train(Config(name, agent="sac", budget="quick", seeds=1, **changes))
    keys = train.keys()
    rs, result = train.execute(train.compile(keys), keys, progress=True)
    agent, norm = jax.tree_util.tree_map(lambda x: x[0], (rs.agent, rs.norm))  # the one seed
    out = episode(train.env, lambda obs, key: train.agent.eval_act(agent, norm, obs, key))
    return {**out, "eval_return": float(result.metrics["eval_return"].iloc[-1]), "transitions": train.config.total_steps}


def _sanity(ep) -> str:
    return ep if isinstance(ep, str) else (f"{'yes' if ep['sane'] else 'NO'}, {ep['z_min']:.2f} to "
                                           f"{ep['z_max']:.2f}, {ep['speed']:.1f}")


def _values(xs, digits=3) -> str:
    xs = [round(float(x), digits) for x in np.ravel(xs)]
    return str(xs[0]) if len(set(xs)) == 1 else ", ".join(map(str, xs))


def floor_contacts(sys) -> int:
    """Geoms that collide with the floor, by MuJoCo's rule (contype_i & conaffinity_j or the reverse)."""
    contype, conaffinity = np.asarray(sys.geom_contype), np.asarray(sys.geom_conaffinity)
    floor = int(np.flatnonzero(np.asarray(sys.geom_type) == 0)[0])  # the plane
    return sum(bool((contype[g] & conaffinity[floor]) or (contype[floor] & conaffinity[g]))
               for g in range(len(contype)) if g != floor)


def task_table(name: str) -> str:
    """The authors' definition (ours) against Brax 0.14's env of the same name, from both systems."""
    ours = envs.make(name).brax_env
    theirs = brax.envs.get_environment(name, backend=ours.backend)
    task, a = locomotion.TASKS[name], vars(theirs)
    z = task.healthy_z
    rows = [
        ("simulator step (s) x substeps", f"{float(ours.dt):.3f} x {ours._n_frames}",
         f"{float(theirs.dt):.3f} x {theirs._n_frames}"),
        ("body masses (kg), torso first", _values(ours.sys.link.inertia.mass), _values(theirs.sys.link.inertia.mass)),
        ("body inertias (spherical, kg m^2)", _values(ours.sys.link.inertia.i[:, 0, 0], 4),
         _values(theirs.sys.link.inertia.i[:, 0, 0], 4) + " (from the geoms)"),
        ("actuator strength", _values(ours.sys.actuator.gear), _values(theirs.sys.actuator.gear)),
        ("torque applied", "-action" if task.torque_sign < 0 else "+action", "+action"),
        ("joint damping", _values(ours.sys.link.constraint_ang_damping), _values(theirs.sys.link.constraint_ang_damping)),
        ("friction", _values(ours.sys.geom_friction[:, 0]), _values(theirs.sys.geom_friction[:, 0])),
        ("geoms that collide with the floor", f"{floor_contacts(ours.sys)} of {ours.sys.ngeom - 1}",
         f"{floor_contacts(theirs.sys)} of {theirs.sys.ngeom - 1}"),
        ("reward", f"{'centre-of-mass' if task.forward == 'com' else 'torso'} x-velocity"
         + (f" + {task.healthy_reward:g}" if task.healthy_reward else "") + f" - {task.ctrl_cost:g} |a|^2",
         "torso x-velocity" + (f" + {a['_healthy_reward']:g}" if a.get("_healthy_reward") else "")
         + f" - {a['_ctrl_cost_weight']:g} |a|^2"),
        ("termination", "none" if z is None else f"torso z outside ({z[0]:g}, {z[1]:g})",
         "none" if "_healthy_z_range" not in a else
         f"torso z outside {a['_healthy_z_range']}" + (f", torso angle outside {a['_healthy_angle_range']}"
                                                       if "_healthy_angle_range" in a else "")
         + (f", any joint state outside {a['_healthy_state_range']}" if "_healthy_state_range" in a else "")),
        ("observation", f"{ours.observation_size} numbers: torso z, quaternion, joint angles, torso velocity"
         + (", torso angular velocity" if task.observe_angular_velocity else "") + ", joint velocities",
         f"{theirs.observation_size} numbers: q without x, qd"),
        ("reset noise, joint angles and velocities", f"U(+-{task.reset_noise:g})",
         f"U(+-{a['_reset_noise_scale']:g}) on q" + (", N(0, 0.1^2) on qd" if name == "halfcheetah" else
                                                       ", U(+-0.005) on qd")
         + ", root joints included"),
    ]
    lines = [f"**{name}** (pipeline `{ours.backend}`)", "",
             "| | the authors' task (ours) | Brax 0.14's env of the same name |", "|---|---|---|"]
    lines += [f"| {k} | {v} | {w} |" for k, v, w in rows]
    lines += ["", "Remaining deviations from the authors' task:", ""]
    lines += [f"- {d}" for d in locomotion.deviations(name)]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="*", default=list(locomotion.TASKS), choices=list(locomotion.TASKS))
    parser.add_argument("--backends", nargs="*", default=list(locomotion.BACKENDS), choices=list(locomotion.BACKENDS))
    parser.add_argument("--no-update", action="store_true", help="skip the SAC-CE update column (its compile is slow)")
    parser.add_argument("--tasks", action="store_true", help="the task-definition tables")
    parser.add_argument("--trained", type=int, nargs="?", const=-1, default=None, metavar="TRANSITIONS",
                        help="add the trained-policy episode column: SAC H = 0 trained at quick with one seed "
                             "(TRANSITIONS: fewer than quick's; minutes to an hour per task)")
    args = parser.parse_args(argv)
    if args.tasks:
        print("<!-- benchmarks/locomotion.py --tasks -->")
        print("\n".join(task_table(name) for name in args.envs))
        return
    print(f"<!-- benchmarks/locomotion.py; jax {jax.__version__}, {jax.devices()[0].device_kind}, "
          f"{time.strftime('%Y-%m-%d')} -->")
    print("| task | backend | dt | sim steps/s, batch 128 | SAC-CE H=3 update, batch 256 (CPU s) "
          "| gradient through 30 steps: finite, mean abs | random episode: sane, torso z, max speed (m/s) "
          "| trained policy's episode: sane, torso z, max speed (m/s); its eval return |")
    print("|---|---|---|---|---|---|---|---|")
    for name in args.envs:
        for backend in args.backends:
            on_backend(name, backend)
            raw = envs.make(name, action_repeat=1)
            agent = envs.make(name)
            rate = bench.cell(bench.attempt(bench.steps_per_second, raw, 128, 20), bench.fmt_rate)
            update = "not run" if args.no_update else bench.cell(bench.attempt(update_cpu_seconds, name), ".3f")
            grad = bench.attempt(bench.return_gradient, agent, 8, 30)
            grad = grad if isinstance(grad, str) else f"{'yes' if grad[0] else 'NO'}, {grad[1]:.1e}"
            ep = _sanity(bench.attempt(episode, agent))
            trained = "not run"
            if args.trained is not None:
                t = bench.attempt(trained_episode, name, None if args.trained < 0 else args.trained)
                trained = _sanity(t) + ("" if isinstance(t, str) else
                                        f"; {t['eval_return']:.0f} after {t['transitions']:,} transitions")
            print(f"| {name} | {backend} | {float(agent.brax_env.dt):.3f} | {rate} | {update} | {grad} | {ep} "
                  f"| {trained} |", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
