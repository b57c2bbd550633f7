"""A design we measured and rejected: one replay write head shared by all vmapped seeds.

    JAX_PLATFORMS=cpu .venv/bin/python benchmarks/replay_head.py --seeds 1 3 --max-replay 1048576

writes the table to ``book/measured/replay_head.md`` (``--md``), which book/benchmarks.md includes.

``Train`` vmaps the whole carry over seeds, the replay's ``head`` and ``size`` included, so each
env step's write is a scatter with one index per seed. Since the seeds collect in lockstep, the
head could be shared (not vmapped) and the write a ``dynamic_update_slice``, which one would
expect XLA to do in place. This script compiles one log interval of SAC H=0 on InvertedPendulum
(paper settings, 1 env, one update per transition) three ways and times them interleaved
(medians of 4 repeats after a warm-up), and counts copies of a whole replay column in the
optimised HLO:

``per-seed head``   what ``Train`` does (``replay.add``: ``buf.at[head].set(row)`` per seed);
``shared, slice``   head and size out of the seed vmap, write by ``dynamic_update_index_in_dim``;
``shared, scatter`` head and size out of the seed vmap, write by ``.at[head].set``.

Result (book/benchmarks.md), measured at commit 42f7b4e, when the replay kept one array per
field: with 2 or more seeds the shared head was slower, because XLA fused the slice write into
the next update's batch gather and then copied the observation column twice per env step to
keep old and new buffer alive; the per-seed scatter had no such copy. With 1 seed XLA turned the
scatter into the same slice write, so all three copied. Since then the replay packs each row
into one array (``dimreturn.rl.replay``), which removed the copies for every seed count; run again,
this script compares the two heads on the packed replay.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import statistics
import time

import jax
import jax.numpy as jnp

from dimreturn.rl import replay as rb
from dimreturn.config import Config
from dimreturn.rl.train import SEED_AXIS, Train, schedule


def slice_add(replay: rb.Replay, row) -> rb.Replay:
    data = jax.lax.dynamic_update_index_in_dim(replay.data, rb.pack(replay.layout, row), replay.head, 0)
    return replay.replace(data=data, head=(replay.head + 1) % replay.capacity,
                          size=jnp.minimum(replay.size + 1, replay.capacity))


class SharedHead(Train):
    """``Train`` with the replay's head and size shared by all seeds (not vmapped)."""

    def axes(self):
        one = jax.eval_shape(self.init, jax.random.PRNGKey(0))
        axes = jax.tree_util.tree_map(lambda _: 0, one)
        return axes.replace(replay=axes.replay.replace(head=None, size=None))

    def start(self, keys):
        a = self.axes()
        rs = jax.vmap(self.init, axis_name=SEED_AXIS, out_axes=a)(keys)
        return jax.vmap(self.warmup, axis_name=SEED_AXIS, in_axes=(a,), out_axes=a)(rs)

    def advance(self, rs):
        a = self.axes()
        return jax.vmap(self.interval, axis_name=SEED_AXIS, in_axes=(a,), out_axes=(a, 0))(rs)


VARIANTS = {"per-seed head": (Train, rb.add), "shared, slice": (SharedHead, slice_add),
            "shared, scatter": (SharedHead, rb.add)}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 3])
    p.add_argument("--max-replay", type=int, default=2**20)
    p.add_argument("--md", default="book/measured/replay_head.md")
    args = p.parse_args(argv)
    cap = args.max_replay
    lines = [f"<!-- JAX_PLATFORMS=cpu .venv/bin/python benchmarks/replay_head.py --seeds {' '.join(map(str, args.seeds))} "
             f"--max-replay {cap}; jax {jax.__version__}, {platform.processor() or platform.machine()}, "
             f"{os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
             f"load before {os.getloadavg()[0]:.1f} -->"]

    def out(line: str) -> None:
        print(line, flush=True)
        lines.append(line)

    out(f"InvertedPendulum SAC H=0, paper settings, {cap:,} replay rows; ms per transition per seed "
          "(one log interval: act, env step, replay write, update, evaluation of 1 episode); "
          "in brackets: whole-replay-column copies in the compiled interval")
    out("")
    out("| seeds | " + " | ".join(VARIANTS) + " |")
    out("|---" * (len(VARIANTS) + 1) + "|")
    original = rb.add
    for seeds in args.seeds:
        cfg = Config("inverted_pendulum", agent="sac", budget="paper", seeds=seeds, total_steps=1200, num_evals=4,
                     eval_envs=1, max_replay=cap)
        progs = {}
        try:
            for name, (cls, add) in VARIANTS.items():
                rb.add = add  # Train's env step calls rb.add at trace time
                tr = cls(cfg)
                keys = tr.keys()
                rs = jax.jit(tr.start)(keys)
                adv = jax.jit(tr.advance, donate_argnums=0).lower(jax.eval_shape(tr.start, keys)).compile()
                copies = sum(1 for line in adv.as_text().splitlines()
                             if re.search(rf"\[{seeds},{cap},.*\]\S* copy\(", line))
                progs[name] = [adv, rs, copies, []]
        finally:
            rb.add = original
        n = schedule(cfg).steps_per_interval * seeds
        for _ in range(5):  # the first round warms up and is not timed
            for prog in progs.values():
                t0 = time.perf_counter()
                prog[1], m = prog[0](prog[1])
                jax.block_until_ready(m)
                prog[3].append(time.perf_counter() - t0)
        cells = [f"{1e3 * statistics.median(t[1:]) / n:.2f} ms ({c})" for _, _, c, t in progs.values()]
        out(f"| {seeds} | " + " | ".join(cells) + " |")
    out("")
    out(f"Load average after: {os.getloadavg()[0]:.1f}.")
    with open(args.md, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
