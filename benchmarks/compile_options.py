"""What the smoke budget's XLA options cost and save: each program compiled under each option set.

    .venv/bin/python benchmarks/compile_options.py                         # every smoke config of sac_main
    .venv/bin/python benchmarks/compile_options.py --grid dqn_main --repeats 3

For each config of a grid at a budget, and for each option set, a fresh process (no compilation
cache) traces and lowers the run's two programs (``Train.start`` and ``Train.advance``) once,
compiles both under the option set and runs the whole schedule. It reports the compile's wall
and CPU seconds (XLA compiles on several threads: the CPU time is what two test workers on two
cores compete for) and the run's seconds. Option sets:

- ``fusion``: the budget's backend level with XLA:CPU's fusion emitters (its default emitters);
- ``config``: ``Config.compiler_options``, what the runs use.

The last column is the ratio of the compile's CPU time, ``config`` over ``fusion``: below 1, the
config's options compile cheaper. Medians over ``--repeats`` processes per cell.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys


def child(grid: str, budget: str, index: int, which: str) -> dict:
    import resource
    import time

    os.environ["DIMRETURN_JAX_CACHE"] = "off"
    import jax

    from dimreturn.compile_cache import WITHOUT_FUSION_EMITTERS
    from dimreturn.campaign.grids import get_grid
    from dimreturn.rl.train import Train

    config = get_grid(grid).configs(budget)[index]
    options = dict(config.compiler_options)
    if which == "fusion":
        options = {k: v for k, v in options.items() if k not in WITHOUT_FUSION_EMITTERS}
    cpu = lambda: sum(resource.getrusage(resource.RUSAGE_SELF)[:2])  # noqa: E731
    tr = Train(config)
    keys = tr.keys()
    traced = jax.jit(tr.start).trace(keys)
    start_lowered = traced.lower()
    advance_lowered = jax.jit(tr.advance, donate_argnums=0).trace(traced.out_info).lower()
    c0, t0 = cpu(), time.perf_counter()
    executables = start_lowered.compile(options), advance_lowered.compile(options)
    compile_wall, compile_cpu = time.perf_counter() - t0, cpu() - c0
    t0 = time.perf_counter()
    tr.execute(executables, keys)
    return dict(config=f"{config.method} H={config.horizon} P={config.particles}", compile_wall=compile_wall,
                compile_cpu=compile_cpu, run=time.perf_counter() - t0)


def measure(grid: str, budget: str, index: int, which: str) -> dict:
    command = [sys.executable, __file__, "--child", which, "--grid", grid, "--budget", budget, "--index", str(index)]
    done = subprocess.run(command, capture_output=True, text=True, check=True,
                          env={**os.environ, "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu")})
    # Libraries print to stdout: the answer is the last JSON line.
    return json.loads(next(line for line in reversed(done.stdout.splitlines()) if line.startswith("{")))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--grid", default="sac_main")
    parser.add_argument("--budget", default="smoke")
    parser.add_argument("--index", type=int, nargs="*", help="configs of the grid (default: all)")
    parser.add_argument("--repeats", type=int, default=1, help="processes per config and option set")
    parser.add_argument("--child", choices=("fusion", "config"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.grid, args.budget, args.index[0], args.child)))
        return
    from dimreturn.campaign.grids import get_grid

    indices = args.index if args.index else range(len(get_grid(args.grid).configs(args.budget)))
    print(f"{args.grid} at {args.budget}: compile (wall s, CPU s) and run (s), medians of {args.repeats} "
          f"fresh processes each, no compilation cache")
    print(f"{'config':<32} {'fusion':>20} {'config':>20} {'CPU ratio':>10}")
    ratios = []
    for i in indices:
        cells = {}
        for which in ("fusion", "config"):
            rows = [measure(args.grid, args.budget, i, which) for _ in range(args.repeats)]
            cells[which] = {k: statistics.median(r[k] for r in rows) for k in ("compile_wall", "compile_cpu", "run")}
            name = rows[0]["config"]
        ratio = cells["config"]["compile_cpu"] / cells["fusion"]["compile_cpu"]
        ratios.append(ratio)
        show = lambda c: f"{c['compile_wall']:5.1f} {c['compile_cpu']:6.1f} {c['run']:6.1f}"  # noqa: E731
        print(f"{name:<32} {show(cells['fusion']):>20} {show(cells['config']):>20} {ratio:10.2f}", flush=True)
    print(f"median CPU ratio over {len(ratios)} configs: {statistics.median(ratios):.2f}")


if __name__ == "__main__":
    main()
