"""One log interval of two versions of the code, side by side: is a change faster or slower?

    JAX_PLATFORMS=cpu .venv/bin/python benchmarks/interleaved.py BASE [NEW] --rounds 21 \
        [--config '{"env": "inverted_pendulum", "expansion": "critic", "horizon": 5}']

``BASE`` and ``NEW`` are git revisions (``NEW`` defaults to the working tree). Each is checked out
into a temporary worktree and served by its own persistent process, which compiles a SAC
``Train.advance`` at the paper's settings (one seed, 4000 transitions, 5 evaluations, 1 eval env,
plus the ``--config`` overrides, e.g. ``"seeds": 9``) once, runs one warm-up interval, and then
runs one interval per request.
The two processes take turns (the order alternating every round), so a slow spell of this shared
machine hits both; the result is the median over rounds of the per-round ratio NEW / BASE of
milliseconds per transition (of one seed). Nothing is written; the rounds are printed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def worker(config_json: str) -> None:
    """Compile once, then time one interval per line read from stdin (ms per transition)."""
    import jax

    from dimreturn.config import Config
    from dimreturn.rl.train import Train

    kw = {"env": "inverted_pendulum", **json.loads(config_json)}
    env = kw.pop("env")
    config = Config(env, **{"agent": "sac", "budget": "paper", "seeds": 1, "total_steps": 4000, "num_evals": 5,
                            "eval_envs": 1, **kw})
    train = Train(config)
    keys = train.keys()  # one per seed of the config
    start, advance = train.compile(keys)
    rs = jax.block_until_ready(advance(start(keys))[0])
    n = train.schedule.steps_per_interval * config.num_envs * config.seeds
    print("READY", flush=True)
    for _ in sys.stdin:
        t0 = time.perf_counter()
        rs = jax.block_until_ready(advance(rs)[0])
        print(1e3 * (time.perf_counter() - t0) / n, flush=True)


class Side:
    def __init__(self, src: Path, config_json: str):
        env = {**os.environ, "PYTHONPATH": str(src), "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu")}
        self.proc = subprocess.Popen([sys.executable, __file__, "--worker", config_json], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, env=env)
        for line in self.proc.stdout:
            if line.startswith("READY"):
                return
        raise SystemExit(f"the worker for {src} died before it was ready")

    def __call__(self) -> float:
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()
        return float(self.proc.stdout.readline())


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--worker"]:  # one side, started by Side
        worker(argv[1])
        return 0
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("base")
    p.add_argument("new", nargs="?", default=None, help="a git revision; default: the working tree")
    p.add_argument("--rounds", type=int, default=21)
    p.add_argument("--config", default="{}", help="JSON overrides of the Config (and 'env')")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        worktrees: list[Path] = []

        def tree(rev: str | None) -> Path:
            if rev is None:
                return ROOT / "src"
            where = Path(tmp) / rev.replace("/", "_")
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-f", str(where), rev],
                           check=True, capture_output=True)
            worktrees.append(where)
            return where / "src"

        sides = []
        try:
            sides.append(Side(tree(args.base), args.config))
            sides.append(Side(tree(args.new), args.config))
            base, new = sides
            ratios = []
            for r in range(args.rounds):
                if r % 2 == 0:
                    a, b = base(), new()
                else:
                    b, a = new(), base()
                ratios.append(b / a)
                print(f"round {r}: base {a:.3f} new {b:.3f} ms per transition, new/base {b / a:.3f}", flush=True)
            print(f"median new/base over {args.rounds} rounds: {statistics.median(ratios):.3f}")
        finally:
            for side in sides:  # end of input ends the worker
                side.proc.stdin.close()
                side.proc.wait()
            for where in worktrees:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(where)],
                               capture_output=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
