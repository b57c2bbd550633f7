"""Where a SAC transition's time goes, outside the update: the numbers behind the 'ours / brax'
discussion in book/benchmarks.md.

    JAX_PLATFORMS=cpu .venv/bin/python benchmarks/sac_loop.py --max-replay 8192 1048576

writes the table to ``book/measured/sac_loop.md`` (``--md``), which book/benchmarks.md includes.

For InvertedPendulum at the paper's settings (1 seed, batch 256, one update per transition),
prints milliseconds per transition of (a) the bare update in a ``lax.scan`` (no env, no replay
write) and (b) one whole log interval (``Train.interval``: act, env step, replay write, update,
divergence check, evaluation), unvmapped and vmapped over one seed, for each replay capacity;
medians of 3 after a warm-up run. A one-seed run's ``Train.advance`` is the unvmapped one. The
optimised HLO of both is searched for copies of whole replay columns, which is what would make
(b) grow with the capacity.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import time

import jax
import jax.numpy as jnp

from dimreturn.config import Config
from dimreturn.rl.train import Train


def ms_per_transition(f, arg, n: int) -> float:
    jax.block_until_ready(f(arg))
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(f(arg))
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times) / n


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--max-replay", type=int, nargs="+", default=[8192, 2**20])
    p.add_argument("--md", default="book/measured/sac_loop.md")
    args = p.parse_args(argv)
    lines = [f"<!-- JAX_PLATFORMS=cpu .venv/bin/python benchmarks/sac_loop.py --max-replay "
             f"{' '.join(map(str, args.max_replay))}; jax {jax.__version__}, {jax.devices()[0].platform}, "
             f"{os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
             f"load before {os.getloadavg()[0]:.1f} -->",
             "| replay rows | bare update | interval, no vmap | interval, vmap over 1 seed "
             "| whole replay-column copies in the compiled interval |",
             "|---|---|---|---|---|"]
    print("\n".join(lines[1:]), flush=True)
    for cap in args.max_replay:
        c = Config("inverted_pendulum", agent="sac", budget="paper", seeds=1, total_steps=4000, num_evals=5,
                   eval_envs=1, max_replay=cap)
        tr = Train(c)
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(1))
        rs = jax.jit(tr.start)(keys)
        n = tr.schedule.steps_per_interval
        one = lambda r: jax.tree_util.tree_map(lambda x: x[0], r)  # noqa: E731

        def bare(r):
            r0 = one(r)

            def body(a, k):
                new, m = tr.agent.update(a, r0.model, r0.norm, r0.replay, k, r0.step)
                return new, m["critic_loss"]

            return jax.lax.scan(body, r0.agent, jax.random.split(r0.key, n))[1]

        unvmapped = jax.jit(lambda r: tr.interval(one(r)))
        vmapped = jax.jit(jax.vmap(tr.interval))
        shapes = jax.eval_shape(tr.start, keys)
        copies = 0
        for program in (tr.advance, jax.vmap(tr.interval)):
            hlo = jax.jit(program, donate_argnums=0).lower(shapes).compile().as_text()
            copies += sum(1 for line in hlo.splitlines() if re.search(rf"\[(1,)?{cap},.*\]\S* copy\(", line))
        lines.append(f"| {cap:,} | {ms_per_transition(jax.jit(bare), rs, n):.2f} ms "
                     f"| {ms_per_transition(unvmapped, rs, n):.2f} ms | {ms_per_transition(vmapped, rs, n):.2f} ms "
                     f"| {copies} |")
        print(lines[-1], flush=True)
    with open(args.md, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
