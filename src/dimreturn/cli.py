"""``dimreturn`` command line: ``run`` one config, ``sweep`` a named grid.

Every argument is validated (argparse choices, then :class:`~dimreturn.config.Config`) before
anything is compiled; a bad one exits with status 2 and a message naming it.
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from dimreturn.config import AGENTS, BUDGET_NAMES, ENVS, EXPANSIONS, MODELS


def _nonneg_int(name: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"--{name} must be an integer, got {text!r}") from None
        if value < 0:
            raise argparse.ArgumentTypeError(f"--{name} must be at least 0, got {value}")
        return value

    return parse


def add_run_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("run", help="train one config (all its seeds in one program) and store its record")
    p.add_argument("--env", required=True, choices=ENVS)
    p.add_argument("--agent", default="sac", choices=AGENTS)
    p.add_argument("--expansion", default="none", choices=EXPANSIONS)
    p.add_argument("--model", default=None, choices=MODELS,
                   help="dynamics model of critic/actor expansion (default oracle; not allowed with others)")
    p.add_argument("--horizon", type=_nonneg_int("horizon"), default=0)
    p.add_argument("--particles", type=_nonneg_int("particles"), default=1)
    p.add_argument("--gamma", type=float, default=None, help="discount (default: the env's paper preset)")
    p.add_argument("--seeds", type=_nonneg_int("seeds"), default=None, help="default: the budget's")
    p.add_argument("--budget", default="quick", choices=BUDGET_NAMES)
    p.add_argument("--out", default="results", help="results store: the record lands in OUT/<config key>/")
    p.add_argument("--no-progress", action="store_true")
    return p


def run_main(args: argparse.Namespace) -> int:
    from dimreturn.config import Config

    try:
        model = args.model or ("oracle" if args.expansion in ("critic", "actor") else None)
        config = Config(env=args.env, agent=args.agent, expansion=args.expansion, model=model,
                        horizon=args.horizon, particles=args.particles, gamma=args.gamma,
                        seeds=args.seeds, budget=args.budget)
    except ValueError as e:
        print(f"dimreturn run: error: {e}", file=sys.stderr)
        return 2
    from pathlib import Path

    from dimreturn.store import Store, StoreNotWritable
    from dimreturn.sweep import run_and_store

    try:
        Store(args.out).check_writable()  # before any training
    except StoreNotWritable as e:
        print(f"dimreturn run: error: argument --out: {e}", file=sys.stderr)
        return 2

    outcome = run_and_store(config, args.out, progress=not args.no_progress)
    where = Path(args.out) / config.key
    if outcome.status == "stored":
        print(f"{outcome.name}: already stored at {where}, nothing to do")
    elif outcome.status == "done":
        print(f"{outcome.name}: stored at {where} (compile {outcome.compile_s:.1f} s, run {outcome.run_s:.1f} s)")
        for fate in outcome.diverged:
            print(f"  seed {fate['seed']} diverged at step {fate['terminated_at']}: {fate['reason']}")
    else:
        print(f"{outcome.name}: failed: {outcome.error} (log: {outcome.log})", file=sys.stderr)
    return 0 if outcome.status in ("done", "stored") else 1


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="dimreturn", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    add_run_parser(sub)
    from dimreturn.sweep import add_sweep_parser, sweep_main

    add_sweep_parser(sub)
    args = parser.parse_args(argv)
    if args.command == "run":
        return run_main(args)
    return sweep_main(args)


if __name__ == "__main__":
    raise SystemExit(main())
