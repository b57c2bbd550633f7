"""``dimreturn`` command line: ``run`` one config, ``sweep`` a named grid, ``book`` the whole book;
``costs`` and ``flops``, the measured tables the plan reads; ``checkpoints``, the unfinished runs.

The one entry point: ``python -m dimreturn.book ARGS`` (``make book``) is ``dimreturn book ARGS``. ``sweep`` and
``book`` share their options for the results store, the executor and the plan
(:func:`add_pool_options`).

Every argument is validated (argparse choices, then :class:`~dimreturn.config.Config` and the
grid) before anything is compiled, and the results store is checked writable before anything
trains; a bad one exits with status 2 and one line naming the option.

Before anything trains, ``sweep`` and ``book`` print the device JAX will use and, at the paper
budget, the missing runs' device-hours (:mod:`dimreturn.campaign.device`); they refuse the paper budget on
a CPU without ``--yes`` (status 2, one line with the estimate, nothing compiled or written).
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable, NoReturn, Sequence

from dimreturn.config import AGENTS, BUDGET_NAMES, ENVS, EXPANSIONS, MODELS, describe



def parse_hours(text: str) -> float:
    """The value of an ``--hours`` option: a finite number of hours > 0 (argparse type)."""
    import argparse

    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a number of hours > 0, got {text!r}")
    return value


def parse_jobs(text: str) -> int:
    """The value of a ``--jobs`` option: an integer >= 1 (argparse type)."""
    import argparse

    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value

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


def _writable(command: str, option: str, where: str | Path, dry_run: bool = False) -> bool:
    """Whether the results store at ``where`` can hold records; if not, one line on stderr says
    why, naming ``option`` (the command then exits 2, before any training). ``dry_run``: the
    same answer, found without creating anything."""
    from dimreturn.campaign.store import Store, StoreNotWritable

    try:
        Store(where, read_only=dry_run).check_writable()
    except StoreNotWritable as error:
        print(f"dimreturn {command}: error: argument {option}: {error}", file=sys.stderr)
        return False
    return True


def import_function(spec: str, option: str) -> Callable:
    """The function ``MODULE:FUNCTION`` names (the hidden ``--run-fn``/``--estimate-fn`` options:
    tests, other trainers and cost tables)."""
    module, _, name = spec.partition(":")
    if not module or not name:
        raise ValueError(f"{option} {spec!r}: expected MODULE:FUNCTION")
    return getattr(importlib.import_module(module), name)


def add_budget_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--budget", choices=BUDGET_NAMES, default="quick", help="default: quick")


def add_pool_options(p: argparse.ArgumentParser, jobs_default: int, jobs_help: str) -> None:
    """What ``sweep`` and ``book`` share: ``--budget``, ``--results``, ``--executor`` (the one
    list, :data:`dimreturn.campaign.sweep.EXECUTORS`), ``--jobs``, ``--hours``, ``--dry-run`` and the
    hidden ``--run-fn``/``--estimate-fn``."""
    from dimreturn.campaign.sweep import EXECUTORS

    add_budget_option(p)
    p.add_argument("--results", default="results", help="results store directory (default: results)")
    p.add_argument("--executor", choices=EXECUTORS, default="local", help="how missing runs are trained "
                   "(default: local)")
    p.add_argument("--jobs", type=parse_jobs, default=jobs_default, help=jobs_help)
    p.add_argument("--hours", type=parse_hours, metavar="H",
                   help="a deadline H hours from now: start only runs whose estimate ends by it, longest first; "
                        "runs without an estimate are not started")
    p.add_argument("--dry-run", action="store_true",
                   help="list what is stored, what is missing and its estimated hours at --jobs; run nothing")
    p.add_argument("--yes", action="store_true",
                   help="start the paper budget even where its runs would train on a CPU (refused without it)")
    p.add_argument("--run-fn", metavar="MODULE:FUNCTION", help=argparse.SUPPRESS)  # tests, other trainers
    p.add_argument("--estimate-fn", metavar="MODULE:FUNCTION", help=argparse.SUPPRESS)  # tests, other cost tables


def planning(args: argparse.Namespace, parser: argparse.ArgumentParser, now: float) -> dict[str, Any]:
    """``run_fn``, ``estimate`` and ``deadline`` (``--hours`` after ``now``, a ``time.time()``)
    from the options of :func:`add_pool_options`; a bad ``MODULE:FUNCTION`` exits 2."""
    try:
        return dict(run_fn=import_function(args.run_fn, "--run-fn") if args.run_fn else None,
                    estimate=import_function(args.estimate_fn, "--estimate-fn") if args.estimate_fn else None,
                    deadline=None if args.hours is None else now + args.hours * 3600)
    except ValueError as error:
        parser.error(str(error))


def device_and_cost(command: str, args: argparse.Namespace, plan: dict[str, Any],
                    missing: Callable[[], Sequence], cluster=None) -> Any:
    """Print the device the runs will use and, at the paper budget, the device-hours of the runs
    ``missing()`` lists; set ``plan["estimate"]`` to the device's estimator unless ``--estimate-fn``
    gave one. Returns the lines printed, or 2 (after one line on stderr) where JAX cannot start,
    or where the paper budget would train on a CPU without ``--yes`` (not for ``--dry-run``)."""
    from dimreturn.campaign import device as dev

    if cluster is not None and args.executor == "slurm":
        env = f"environment {cluster.task_python() or sys.executable}"
        gpus = cluster.gres or f"{cluster.gpus_per_task} GPU(s)"
        device = (dev.Device("gpu", f"GPU per task ({gpus})", where=f"SLURM tasks, {env}")
                  if cluster.device == "cuda" else dev.Device("cpu", "cpu", where=f"SLURM tasks, {env}"))
    else:
        try:
            device = dev.local_device()
        except RuntimeError as error:
            print(f"dimreturn {command}: error: {error}", file=sys.stderr)
            return 2
    plan["estimate"] = plan["estimate"] or dev.estimator(device)
    lines = [f"device: {device} (JAX {_jax_version()})"]
    if args.budget == "paper":
        todo = list(missing())
        cost = dev.cost_line(device, todo, plan["estimate"])
        if todo and not device.accelerator and not args.yes and not args.dry_run:
            print(dev.refusal(command, device, cost), file=sys.stderr)
            return 2
        lines.append(f"cost at budget paper: {cost}")
    return lines


def _jax_version() -> str:
    from importlib.metadata import version

    return version("jax")


#: The expansions that roll out a dynamics model (``--model`` applies to these only).
MODEL_BASED = ("critic", "actor")


def baseline_run(*configs) -> str:
    """What an expansion asked for at H = 0 trains, in words: the baseline, which every method
    shares (:class:`~dimreturn.config.Config` stores H = 0 as the plain agent, so one record)."""
    agents = sorted({c.agent.upper() for c in configs})
    runs = "; ".join(describe(c) for c in configs)
    return f"the baseline, plain {' and '.join(agents)} without expansion or model: {runs}"


# ----- dimreturn run -----------------------------------------------------------------------------
def add_run_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("run", help="train one config (all its seeds in one program) and store its record")
    p.add_argument("--env", required=True, choices=ENVS)
    p.add_argument("--agent", default="sac", choices=AGENTS)
    p.add_argument("--expansion", default="none", choices=EXPANSIONS)
    p.add_argument("--model", default=None, choices=MODELS,
                   help="dynamics model of critic/actor expansion (default oracle; not allowed with others)")
    p.add_argument("--horizon", type=_nonneg_int("horizon"), default=0,
                   help="rollout horizon H (default 0: the baseline, whatever --expansion says)")
    p.add_argument("--particles", type=_nonneg_int("particles"), default=1)
    p.add_argument("--gamma", type=float, default=None, help="discount (default: the env's paper preset)")
    p.add_argument("--seeds", type=_nonneg_int("seeds"), default=None, help="default: the budget's")
    add_budget_option(p)
    p.add_argument("--out", default="results", help="results store: the record lands in OUT/<config key>/")
    p.add_argument("--no-progress", action="store_true")
    return p


def run_main(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """Run ``dimreturn run``: 0 if the record is stored (now or before), 1 if the run failed,
    2 for bad arguments."""
    from dimreturn.config import Config
    from dimreturn.campaign.sweep import run_and_store

    if args.model is not None and args.expansion not in MODEL_BASED:
        print(f"dimreturn run: error: argument --model: allowed only with --expansion {' or '.join(MODEL_BASED)} "
              f"(--expansion {args.expansion} uses no model)", file=sys.stderr)
        return 2
    try:
        model = args.model or ("oracle" if args.expansion in MODEL_BASED else None)
        config = Config(env=args.env, agent=args.agent, expansion=args.expansion, model=model,
                        horizon=args.horizon, particles=args.particles, gamma=args.gamma,
                        seeds=args.seeds, budget=args.budget)
    except ValueError as e:
        print(f"dimreturn run: error: {e}", file=sys.stderr)
        return 2
    if not _writable("run", "--out", args.out):
        return 2
    if args.expansion != "none" and args.horizon == 0:
        print(f"dimreturn run: --expansion {args.expansion} at --horizon 0 is {baseline_run(config)}", flush=True)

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


# ----- dimreturn sweep ---------------------------------------------------------------------------
def add_sweep_parser(subparsers) -> argparse.ArgumentParser:
    from dimreturn.campaign.grids import GRIDS
    from dimreturn.campaign.sweep import DEVICES, ClusterOptions

    p = subparsers.add_parser(
        "sweep", help="run a named grid of the paper into the results store",
        description="Run every config of a named grid at a budget that the results store lacks, longest "
                    "estimate first. A killed sweep resumes when started again.")
    p.add_argument("grid", choices=[*GRIDS, "campaign"],
                   help="the figure's grid, or campaign: the cells the quick grids take in once their records are "
                        "committed (dimreturn.campaign.grids.CAMPAIGN; --envs, --methods and --horizons narrow it)")
    add_pool_options(p, 1, "runs at a time (local: >1 runs each in a subprocess; submitit-local: processes)")
    p.add_argument("--envs", nargs="+", help="only these envs of the grid")
    p.add_argument("--horizons", nargs="+", type=int, help="only these horizons of the grid")
    p.add_argument("--methods", nargs="+", help="only these methods of the grid (e.g. ce-oracle retrace)")
    p.add_argument("--gammas", nargs="+", type=float, help="only these discount factors of the grid")
    p.add_argument("--seeds", type=int, help="seeds per run instead of the budget's")
    cache = p.add_mutually_exclusive_group()
    cache.add_argument("--jax-cache", metavar="DIR",
                       help="persistent compilation cache (default: $DIMRETURN_JAX_CACHE or ~/.cache/dimreturn/jax)")
    cache.add_argument("--no-jax-cache", action="store_true", help="compile everything afresh")
    c = p.add_argument_group("cluster (slurm, submitit-local)")
    c.add_argument("--partition")
    c.add_argument("--gpus-per-task", type=int, default=ClusterOptions.gpus_per_task,
                   help=f"GPUs each task asks for (sbatch --gpus-per-node; default {ClusterOptions.gpus_per_task})")
    c.add_argument("--gres", help="a generic resource request instead of --gpus-per-task, e.g. gpu:a100:1")
    c.add_argument("--device", choices=DEVICES, default="cpu",
                   help="slurm: the environment each task runs in: cuda, the CUDA lock's (make venv DEVICE=cuda); "
                        "default cpu, the one running this command")
    c.add_argument("--cpus-per-task", type=int, default=ClusterOptions.cpus_per_task)
    c.add_argument("--mem-gb", type=float, default=ClusterOptions.mem_gb)
    c.add_argument("--timeout-min", type=int, default=ClusterOptions.timeout_min)
    c.add_argument("--array-parallelism", type=int, default=ClusterOptions.array_parallelism)
    c.add_argument("--no-wait", action="store_true", help="return once the job array is submitted")
    return p


def sweep_main(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """Run ``dimreturn sweep``; 0 if no run failed, 1 if some failed, 2 for bad arguments, 130
    when interrupted (143 for SIGTERM)."""
    from dimreturn.campaign.grids import get_grid
    from dimreturn.campaign.sweep import ClusterOptions, dry_run, sweep

    overrides = dict(envs=args.envs, horizons=args.horizons, methods=args.methods, gammas=args.gammas,
                     seeds=args.seeds)
    from dimreturn.campaign.store import Store

    now = time.time()
    plan = planning(args, parser, now)
    if args.device == "cuda" and args.executor != "slurm":
        parser.error("argument --device: allowed only with --executor slurm (elsewhere the runs use the environment "
                     "running this command: make venv DEVICE=cuda makes the CUDA one)")
    cluster = ClusterOptions(partition=args.partition, gpus_per_task=args.gpus_per_task, gres=args.gres,
                             device=args.device, cpus_per_task=args.cpus_per_task, mem_gb=args.mem_gb,
                             timeout_min=args.timeout_min, array_parallelism=args.array_parallelism)
    if args.device == "cuda" and not cluster.gpus:
        parser.error("argument --device cuda: the tasks ask for no GPU (--gpus-per-task 0 and no --gres)")
    if args.device == "cuda" and not Path(cluster.task_python()).is_file():
        parser.error(f"argument --device cuda: no CUDA environment at {cluster.task_python()}; make it with "
                     f"`make venv DEVICE=cuda` (on a filesystem the nodes share)")
    if not _writable("sweep", "--results", args.results, dry_run=True):
        return 2
    if args.grid == "campaign":
        return _campaign(args, parser, plan, now, overrides)
    try:
        resolved = get_grid(args.grid).resolve(args.budget, **overrides)
        if args.methods:  # an expansion method asked for at H = 0 gets the shared baseline: say so
            baseline = [c for c in resolved.configs if c.horizon == 0]
            if baseline:
                print(f"dimreturn sweep: --methods {' '.join(args.methods)} at H = 0 is "
                      f"{baseline_run(*baseline)}", flush=True)
        store = Store(args.results, read_only=True)
        said = device_and_cost("sweep", args, plan, lambda: [c for c in resolved.configs if not store.has(c)],
                               cluster)
        if said == 2:
            return 2
        print("\n".join(said), flush=True)
        if args.dry_run:
            print(dry_run(args.grid, args.budget, args.results, jobs=args.jobs, deadline=plan["deadline"],
                          estimate=plan["estimate"], now=now, **overrides))
            return 0
        if not _writable("sweep", "--results", args.results):
            return 2
        summary = sweep(args.grid, args.budget, executor=args.executor, results=args.results, jobs=args.jobs,
                        compilation_cache=False if args.no_jax_cache else args.jax_cache,
                        cluster=cluster, wait=not args.no_wait, **plan, **overrides)
    except ValueError as error:
        print(f"dimreturn sweep: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as interrupt:  # SIGINT, or SIGTERM (processes.Interrupted): the workers are stopped
        print("dimreturn sweep: interrupted; what finished is stored, the same sweep resumes", file=sys.stderr)
        return getattr(interrupt, "status", 130)
    return 0 if summary.ok else 1


def _campaign(args: argparse.Namespace, parser: argparse.ArgumentParser, plan: dict[str, Any], now: float,
              overrides: dict[str, Any]) -> int:
    """``sweep campaign``: the runs of :func:`dimreturn.campaign.grids.campaign_configs`, on the local executor."""
    from dimreturn.campaign.grids import campaign_configs
    from dimreturn.campaign.plan import hours, plan_deadline
    from dimreturn.campaign.store import Store
    from dimreturn.campaign.sweep import run_configs

    given = [f"--{axis}" for axis in ("gammas", "seeds") if overrides[axis] is not None]
    if given:
        parser.error(f"sweep campaign takes no {', '.join(given)}: its cells are dimreturn.campaign.grids.CAMPAIGN")
    if args.budget != "quick":
        parser.error(f"sweep campaign: --budget {args.budget} is not allowed; allowed: quick (the campaign is "
                     "quick's; the other budgets' grids hold these cells already)")
    if args.executor != "local":
        parser.error(f"sweep campaign: --executor {args.executor} is not allowed; allowed: local")
    try:
        configs = campaign_configs(args.budget, envs=args.envs, methods=args.methods, horizons=args.horizons)
    except ValueError as error:
        parser.error(str(error))
    said = device_and_cost("sweep", args, plan, lambda: configs)
    if said == 2:
        return 2
    print("\n".join(said), flush=True)
    if args.dry_run:
        store = Store(args.results, read_only=True)
        missing = [c for c in configs if not store.has(c)]
        pool = plan_deadline(missing, plan["estimate"], args.jobs, plan["deadline"], now)
        for c in configs:
            seconds = pool.seconds.get(c.key)
            print(f"stored   {describe(c)}" if c.key not in pool.seconds else
                  f"missing  {describe(c)}  ({'no estimate' if seconds is None else 'estimated ' + hours(seconds)})")
        print(f"campaign at {args.budget}: {pool.summary(len(configs), len(configs) - len(missing))}")
        return 0
    if not _writable("sweep", "--results", args.results):
        return 2
    try:
        summary = run_configs("campaign", args.budget, configs, results=args.results, jobs=args.jobs,
                              compilation_cache=False if args.no_jax_cache else args.jax_cache,
                              run_fn=plan["run_fn"], deadline=plan["deadline"], estimate=plan["estimate"])
    except KeyboardInterrupt as interrupt:
        print("dimreturn sweep: interrupted; what finished is stored, the same sweep resumes", file=sys.stderr)
        return getattr(interrupt, "status", 130)
    return 0 if summary.ok else 1


# ----- dimreturn book ----------------------------------------------------------------------------
def add_book_parser(subparsers) -> argparse.ArgumentParser:
    from dimreturn.book.chapters import CHAPTERS

    p = subparsers.add_parser(
        "book", help="execute every notebook at a budget and render the book (python -m dimreturn.book)",
        description="Execute every notebook of the book with papermill at a budget, training what the results "
                    "store lacks, then render it with Jupyter Book into _build/html.")
    add_pool_options(p, 2, "runs at a time for missing records, each in its own process (default 2: "
                           "stepping a simulator uses about one core)")
    p.add_argument("--train-only", action="store_true",
                   help="train every missing run of the book (of --only's notebooks) in one pool of --jobs "
                        "slots, longest first, and stop: no notebook is executed")
    p.add_argument("--only", nargs="+", metavar="NOTEBOOK", choices=[c.name for c in CHAPTERS],
                   help="execute only these notebooks (the others must have executed copies already)")
    p.add_argument("--no-build", action="store_true", help="execute the notebooks, do not render")
    p.add_argument("--log-output", action="store_true", help="stream the notebooks' outputs here")
    return p


def book_main(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """Run ``dimreturn book`` (:func:`dimreturn.book.driver.make_book`): 0 on success, 1 if a
    run, a notebook or the build failed, 2 for bad arguments, 130 when interrupted (143 for SIGTERM),
    its kernel and the kernel's workers stopped first."""
    from dimreturn.book.chapters import CHAPTERS, resolve
    from dimreturn.book.driver import grid_configs, make_book

    if args.hours is not None and not (args.train_only or args.dry_run):
        parser.error("argument --hours: allowed only with --train-only or --dry-run (the notebooks train "
                     "without a deadline)")
    if args.run_fn and not args.train_only:
        parser.error("argument --run-fn: allowed only with --train-only (the notebooks train with dimreturn.rl.train.run)")
    from dimreturn.campaign.store import Store

    now = time.time()
    plan = planning(args, parser, now)
    results = resolve(args.results)
    if not _writable("book", "--results", results, dry_run=True):  # before any notebook trains
        return 2
    mode = ("dry-run" if args.dry_run else "train-only" if args.train_only else
            "no-build" if args.no_build else "build")
    chapters = [c for c in CHAPTERS if not args.only or c.name in args.only]

    def missing():
        store = Store(results, read_only=True)
        distinct = {c.key: c for configs in grid_configs(args.budget, chapters).values() for c in configs}
        return [c for c in distinct.values() if not store.has(c)]

    said = device_and_cost("book", args, plan, missing)
    if said == 2 or (not args.dry_run and not _writable("book", "--results", results)):
        return 2
    return make_book(args.budget, results, chapters, mode=mode, executor=args.executor, jobs=args.jobs,
                     log_output=args.log_output, now=now, preamble=said, **plan)


def add_costs_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("costs", help="the cost model (dimreturn.campaign.costs): time what the table "
                              "lacks, or write the Budgets page's tables")
    p.add_argument("mode", choices=("measure", "report"))
    p.add_argument("--budget", choices=BUDGET_NAMES, default="quick")
    p.add_argument("--table", default=None, help="cost table (default: the package's measured/costs.json)")
    p.add_argument("--out", default="book/measured/costs.md", help="report: the page written (default: "
                   "book/measured/costs.md)")
    p.add_argument("--jobs", type=int, default=1, help="probes at a time (measure)")
    p.add_argument("--limit", type=int, default=None, help="at most this many probes (measure)")
    p.add_argument("--steps", type=int, default=None,
                   help="env steps of a timed segment at most (measure; default: SEGMENT_STEPS of the env's "
                        "family): fewer for programs whose step takes seconds")
    p.add_argument("--results", default=None, help="results store whose whole runs check the estimates (report)")
    return p


def costs_main(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from dimreturn.campaign.costs import CostTable, default_table_path, measure_missing, report

    if args.jobs < 1:
        parser.error(f"--jobs {args.jobs}: allowed: an integer >= 1")
    if args.steps is not None and args.steps < 1:
        parser.error(f"--steps {args.steps}: allowed: an integer >= 1")
    path = Path(args.table) if args.table else default_table_path()
    if args.mode == "measure":
        try:
            measure_missing(args.budget, path, args.jobs, args.limit, steps=args.steps)
        except KeyboardInterrupt as interrupt:  # SIGINT, or SIGTERM (processes.Interrupted): the probes are stopped
            print("dimreturn costs: interrupted; the probes that finished are in the table", file=sys.stderr)
            return getattr(interrupt, "status", 130)
        return 0
    text = report(args.budget, CostTable.load(path), args.results)
    out = Path(args.out)
    out.write_text(text)
    print(text)
    print(f"written: {out}")
    return 0


def add_flops_parser(subparsers) -> argparse.ArgumentParser:
    from dimreturn.campaign.grids import GRIDS

    p = subparsers.add_parser("flops", help="FLOPs of one update (dimreturn.campaign.flops): a budget's table, "
                              "or --write the committed one")
    p.add_argument("--budget", choices=BUDGET_NAMES, action="append", help="budgets (default: smoke; "
                   "with --write, all)")
    p.add_argument("--grid", action="append", choices=sorted(GRIDS), help="grids (default: all; with "
                   "--write, those of dimreturn.campaign.flops.TABLE_GRIDS)")
    p.add_argument("--write", action="store_true", help="trace into the committed table")
    p.add_argument("--table", default=None, help="the table's path (default: the package's measured/flops.json)")
    return p


def flops_main(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """The table of :func:`~dimreturn.campaign.flops.flops_table` for a budget's configs, traced
    now, printed as Markdown; ``--write``: the configs of ``TABLE_GRIDS`` at every budget traced
    into the package's ``measured/flops.json``."""
    del parser
    from dimreturn.campaign.flops import TABLE_GRIDS, flops_table, write_table
    from dimreturn.campaign.grids import GRIDS

    t0 = time.perf_counter()
    if args.write:
        path = write_table(args.budget or BUDGET_NAMES, args.grid or TABLE_GRIDS, args.table)
        print(f"written: {path} ({time.perf_counter() - t0:.0f} s)")
        return 0
    grids = args.grid or list(GRIDS)
    configs = [c for b in args.budget or ["smoke"] for g in grids for c in GRIDS[g].configs(b)]
    table = flops_table(configs, table=False)
    print(table.drop(columns="key").to_markdown(index=False, floatfmt=".4g"))
    print(f"\n{len(table)} configs counted in {time.perf_counter() - t0:.0f} s")
    return 0


def add_checkpoints_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("checkpoints", help="list the checkpoints of unfinished runs (dimreturn.rl.checkpoint): "
                              "how far each got, where it ran, whether this code resumes it")
    p.add_argument("--root", default=None, help="the checkpoint root (default: $DIMRETURN_CHECKPOINTS, else "
                   "~/.cache/dimreturn/checkpoints)")
    return p


def checkpoints_main(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """One line per checkpoint of :func:`~dimreturn.rl.checkpoint.listing`, with the run's label
    where a grid (or the campaign) at some budget has its key."""
    del parser
    from dimreturn.campaign.grids import GRIDS, campaign_configs
    from dimreturn.rl import checkpoint

    known = {c.key: c for b in BUDGET_NAMES for c in [*campaign_configs(b), *(c for g in GRIDS.values()
                                                                              for c in g.configs(b))]}
    root = checkpoint.default_root() if args.root is None else Path(args.root)
    if root is None:
        print(f"checkpointing is off (${checkpoint.ROOT_ENV}=off)")
        return 0
    rows = checkpoint.listing(root)
    print(f"{len(rows)} checkpoint{'s' * (len(rows) != 1)} under {root}")
    for r in rows:
        if "error" in r:
            print(f"  {r['name']}: does not read back ({r['error']}); a run would discard it")
            continue
        config = known.get(r["key"])
        label = f"{describe(config)} @ {config.budget}" if config else f"{r['name']} (a config no grid has)"
        share = f"{r['interval']}/{config.num_evals} intervals" if config else f"{r['interval']} intervals"
        last = (r["attempts_on"] or [{}])[-1]
        resumes = "resumed by this code" if not r["differs"] else f"not resumed by this code (differs in {', '.join(r['differs'])})"
        print(f"  {label}: {share}, step {r['step']:,}, {r['run_s'] / 3600:.2f} h over "
              f"{r['attempts']} attempt(s), saved {r['saved']} on {last.get('cpu', '?')} at commit "
              f"{(last.get('commit') or '?')[:10]}; {r['bytes'] / 1e6:.0f} MB; {resumes}")
    return 0


#: Each command: (mount its parser on the subparsers, run it with the parsed arguments and its parser).
COMMANDS = {"run": (add_run_parser, run_main), "sweep": (add_sweep_parser, sweep_main),
            "book": (add_book_parser, book_main), "costs": (add_costs_parser, costs_main),
            "flops": (add_flops_parser, flops_main), "checkpoints": (add_checkpoints_parser, checkpoints_main)}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="dimreturn", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    parsers = {name: mount(sub) for name, (mount, _) in COMMANDS.items()}
    args = parser.parse_args(argv)
    from dimreturn.campaign.processes import ends_when_stuck, signals_raise

    with signals_raise(signal.SIGINT, signal.SIGTERM), ends_when_stuck(lambda signum: _stuck(args.command, signum)):
        try:
            return COMMANDS[args.command][1](args, parsers[args.command])
        except KeyboardInterrupt as interrupt:  # SIGINT or SIGTERM, for a command that says nothing of its own (run)
            print(f"dimreturn {args.command}: interrupted", file=sys.stderr)
            return getattr(interrupt, "status", 130)


def _stuck(command: str, signum: int) -> str:
    """What a command says when ended by :func:`~dimreturn.campaign.processes.ends_when_stuck`."""
    return (f"dimreturn {command}: interrupted ({signal.Signals(signum).name}), but still running: inside a "
            f"compile or an interval of training, which cannot stop early; ended without waiting for it: "
            f"what finished is stored, and the same command resumes from its runs' last checkpoints")


def entry(argv: Sequence[str] | None = None) -> NoReturn:
    """The command line (``dimreturn``, ``python -m dimreturn.cli``): :func:`main`, then exit with
    its status. An interrupted command (130, 143) exits without the interpreter's teardown, which
    would first wait for a compile XLA runs on a thread of its own (minutes, for a locomotion
    task's program) and then crash tearing down the runtime under it (exit status 139)."""
    status = main(argv)
    if status in (128 + signal.SIGINT, 128 + signal.SIGTERM):
        sys.stdout.flush(), sys.stderr.flush()
        os._exit(status)
    sys.exit(status)


if __name__ == "__main__":
    entry()
