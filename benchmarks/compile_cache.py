"""What the persistent compilation cache saves: the same program compiled in two fresh processes.

    .venv/bin/python benchmarks/compile_cache.py                 # a stand-in jitted program
    .venv/bin/python benchmarks/compile_cache.py --train sac_main --budget smoke --index 1

Each measurement runs in a new process against one fresh cache directory: the first process
compiles and writes the cache (cold), the second reads it (warm). A third process with the
cache off is the reference. With ``--train`` the program is a real training run
(``dimreturn.rl.train.run``) and the time is its own ``compile_s``; without it, a stand-in with
the shape of a training program (MLP updates inside ``lax.scan``, seeds ``vmap``ped), timed
from ``lower`` to ``compile``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time


def stand_in_compile_s(width: int, steps: int) -> float:
    """Compile a scanned, vmapped MLP training loop; return the seconds ``.compile()`` took."""
    import jax
    import jax.numpy as jnp

    def train(key):
        k1, k2, k3 = jax.random.split(key, 3)
        params = [jax.random.normal(k1, (8, width)) * 0.1, jax.random.normal(k2, (width, width)) * 0.1,
                  jax.random.normal(k3, (width, 1)) * 0.1]
        x = jax.random.normal(key, (256, 8))
        y = jnp.sin(x).sum(-1, keepdims=True)

        def loss(p):
            h = jax.nn.relu(x @ p[0])
            h = jax.nn.relu(h @ p[1])
            return jnp.mean((h @ p[2] - y) ** 2)

        def step(p, _):
            value, grads = jax.value_and_grad(loss)(p)
            return [w - 1e-3 * g for w, g in zip(p, grads)], value

        return jax.lax.scan(step, params, None, length=steps)[1]

    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    lowered = jax.jit(jax.vmap(train)).lower(keys)
    start = time.perf_counter()
    lowered.compile()
    return time.perf_counter() - start


def train_compile_s(grid: str, budget: str, index: int) -> float:
    from dimreturn.campaign.grids import get_grid
    from dimreturn.rl.train import run

    # No checkpoint: a second process would resume the first one's run and report its compile_s.
    return float(run(get_grid(grid).configs(budget)[index], progress=False, checkpoints=False).compile_s)


def child(args) -> None:
    if args.cache:
        from dimreturn.compile_cache import enable_compilation_cache

        enable_compilation_cache(args.cache)
    seconds = (train_compile_s(args.train, args.budget, args.index) if args.train
               else stand_in_compile_s(args.width, args.steps))
    print(json.dumps({"compile_s": seconds}))


def measure(args, cache: str | None) -> float:
    command = [sys.executable, __file__, "--child", "--width", str(args.width), "--steps", str(args.steps)]
    if args.train:
        command += ["--train", args.train, "--budget", args.budget, "--index", str(args.index)]
    if cache:
        command += ["--cache", cache]
    done = subprocess.run(command, capture_output=True, text=True, check=True,
                          env={**os.environ, "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu")})
    # Libraries print to stdout (brax: "Failed to import warp"): the answer is the last JSON line.
    line = next(l for l in reversed(done.stdout.splitlines()) if l.startswith("{"))
    return json.loads(line)["compile_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--train", metavar="GRID", help="time a real training run of this grid")
    parser.add_argument("--budget", default="smoke")
    parser.add_argument("--index", type=int, default=0, help="which config of the grid")
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3, help="cold/warm pairs, each on a fresh cache")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--cache", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args)

    rows = []
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory(prefix="jax-cache-") as cache:
            rows.append((measure(args, None), measure(args, cache), measure(args, cache)))
    what = f"dimreturn.rl.train.run({args.train} @ {args.budget} #{args.index})" if args.train else \
        f"stand-in: vmap(2) x scan({args.steps}) of a 8-{args.width}-{args.width}-1 MLP update"
    print(f"compile_s, each in a fresh process ({what}):")
    print(f"{'no cache':>10} {'cold':>10} {'warm':>10} {'warm/cold':>10}")
    for off, cold, warm in rows:
        print(f"{off:10.3f} {cold:10.3f} {warm:10.3f} {warm / cold:10.2f}")
    median = lambda xs: sorted(xs)[len(xs) // 2]  # noqa: E731
    off, cold, warm = (median([r[i] for r in rows]) for i in range(3))
    print(f"median: no cache {off:.3f} s, cold {cold:.3f} s, warm {warm:.3f} s; the cache saves "
          f"{cold - warm:.3f} s ({100 * (1 - warm / cold):.0f}%) of this compile")


if __name__ == "__main__":
    main()
