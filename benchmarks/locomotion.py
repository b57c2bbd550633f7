"""The simulator for the authors' locomotion tasks, chosen by measurement (book/envs.md).

    JAX_PLATFORMS=cpu .venv/bin/python benchmarks/locomotion.py [--envs hopper ...] [--backends positional ...]

Per task (``dimreturn.envs.locomotion``) and Brax pipeline (positional, spring, generalized):
- simulator steps/s at batch 128 inside ``lax.scan`` (``benchmarks/envs.py``);
- the CPU seconds of one SAC-CE (oracle) update at H = 3 and batch 256 with one env step
  (``dimreturn.costs.measure`` on a one-env, one-seed config: the median timed segment less its
  evaluation, per vectorised step);
- whether the reverse-mode gradient of a 30-step return with respect to the actions stays finite
  from states reached by random play (actor expansion back-propagates through H <= 30 steps),
  and its mean magnitude;
- whether a whole random-policy episode stays physically sane: every number finite, the torso
  between the floor and 3 m, no body faster than 50 m/s (range of torso heights and the largest
  speed shown).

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
    """Train and envs.make build ``name`` on ``backend`` from now on in this process."""
    brax_envs.BACKENDS[name] = backend
    envs._make.cache_clear()


def update_cpu_seconds(name: str, horizon: int = 3) -> float:
    from dimreturn.config import Config
    from dimreturn.costs import measure

    config = Config(name, agent="sac", expansion="critic", model="oracle", horizon=horizon, budget="quick",
                    seeds=1, num_envs=1, batch_size=256, min_replay=256, total_steps=256 + 50 * 64,
                    episode_length=1000)
    return measure(config, segments=3).step_cpu_s


def random_episode(env: envs.Env, batch: int = 8) -> dict:
    """Torso height range, largest body speed and finiteness along whole random episodes (no reset)."""

    @jax.jit
    def run(key):
        state = jax.vmap(env.reset)(jax.random.split(key, batch))

        def body(state, key):
            action = jax.vmap(env.random_action)(jax.random.split(key, batch))
            state = jax.vmap(env.step)(state, action)
            xd = state.sim.xd.vel
            return state, (state.sim.x.pos[:, 0, 2], jnp.max(jnp.linalg.norm(xd, axis=-1), axis=-1),
                           jnp.all(jnp.isfinite(state.obs), axis=-1))

        return jax.lax.scan(body, state, jax.random.split(key, env.episode_steps))[1]

    z, speed, finite = map(np.asarray, run(jax.random.PRNGKey(11)))
    return dict(z_min=float(np.nanmin(z)), z_max=float(np.nanmax(z)), speed=float(np.nanmax(speed)),
                finite=bool(finite.all()), sane=bool(finite.all() and np.nanmin(z) > 0 and np.nanmax(z) < 3
                                                     and np.nanmax(speed) < 50))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="*", default=list(locomotion.TASKS), choices=list(locomotion.TASKS))
    parser.add_argument("--backends", nargs="*", default=list(locomotion.BACKENDS), choices=list(locomotion.BACKENDS))
    parser.add_argument("--no-update", action="store_true", help="skip the SAC-CE update column (its compile is slow)")
    args = parser.parse_args(argv)
    print(f"<!-- benchmarks/locomotion.py; jax {jax.__version__}, {jax.devices()[0].device_kind}, "
          f"{time.strftime('%Y-%m-%d')} -->")
    print("| task | backend | dt | sim steps/s, batch 128 | SAC-CE H=3 update, batch 256 (CPU s) "
          "| gradient through 30 steps: finite, mean abs | random episode: sane, torso z, max speed (m/s) |")
    print("|---|---|---|---|---|---|---|")
    for name in args.envs:
        for backend in args.backends:
            on_backend(name, backend)
            raw = envs.make(name, action_repeat=1)
            agent = envs.make(name)
            rate = bench._fmt(bench._try(bench.steps_per_second, raw, 128, 20), bench.fmt_rate)
            update = "not run" if args.no_update else bench._fmt(bench._try(update_cpu_seconds, name), ".3f")
            grad = bench._try(bench.return_gradient, agent, 8, 30)
            grad = grad if isinstance(grad, str) else f"{'yes' if grad[0] else 'NO'}, {grad[1]:.1e}"
            ep = bench._try(random_episode, agent)
            ep = ep if isinstance(ep, str) else (f"{'yes' if ep['sane'] else 'NO'}, {ep['z_min']:.2f} to "
                                                 f"{ep['z_max']:.2f}, {ep['speed']:.1f}")
            print(f"| {name} | {backend} | {float(agent.brax_env.dt):.3f} | {rate} | {update} | {grad} | {ep} |",
                  flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
