"""The learned ensemble: what its training schedule costs, and what it buys against the oracle.

Two parts, one script (numbers and the machine that gave them: ``book/ensemble.md``):

``schedule``  SAC-CE H=3 with the ensemble on InvertedPendulum, a short run, under our schedule
              (``updates_per_step`` model updates per collected transition) and under the
              authors' (one pass over the whole training set after every vectorised env step,
              ``epochs_per_step = 1``): held-out NLL / MSE / compounding error along the run, and
              wall time. Same config, same seeds; only the model's update count differs.
``compare``   SAC-CE H=3, oracle vs ensemble, on InvertedPendulum (paper budget) and Cartpole
              swing-up (quick budget): final IQM return over seeds and the run-time cost of the
              ensemble over the oracle run. Records go to the results store (``--results``).

Examples::

    python benchmarks/ensemble.py schedule --steps 2000 --seeds 1
    python benchmarks/ensemble.py compare --envs inverted_pendulum --seeds 3 --eval-envs 16
    python benchmarks/ensemble.py all          # both, at the defaults below (hours on a CPU)
    python benchmarks/ensemble.py report --out SUMMARY.json   # compare's table for the book
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import pandas as pd  # noqa: E402

from dimreturn.analysis.aggregate import iqm  # noqa: E402
from dimreturn.config import Config  # noqa: E402
from dimreturn.rl.ensemble import COMPOUNDING_HORIZONS, Ensemble  # noqa: E402
from dimreturn.rl.train import Train  # noqa: E402

COMPARE_BUDGETS = {"inverted_pendulum": "paper", "cartpole_swingup": "quick"}
MODEL_COLUMNS = ["model_loss", "model_nll", "model_mse"] + [f"compounding_error_h{h}" for h in COMPOUNDING_HORIZONS]


def _run(train: Train) -> tuple[pd.DataFrame, float, float]:
    res = train.run(progress=False)
    if res.diverged:
        print(f"  diverged seeds: {[s.to_dict() for s in res.diverged]}", file=sys.stderr)
    return res.metrics, res.compile_s, res.run_s


def schedule(args) -> dict:
    """Ours vs the authors' model-training schedule on one env, everything else equal."""
    cfg = Config(args.env, agent="sac", expansion="critic", horizon=3, model="ensemble", budget="paper",
                 seeds=args.seeds, total_steps=args.steps, num_evals=args.evals, eval_envs=args.eval_envs)
    out = {"config": cfg.to_dict(), "variants": {}}
    for name, overrides in (("ours", {}), ("authors", {"epochs_per_step": 1.0})):
        tr = Train(cfg, make_model=functools.partial(Ensemble, **overrides))  # the ensemble with these settings
        t0 = time.perf_counter()
        table, compile_s, run_s = _run(tr)
        n_updates = _model_updates(tr, cfg)
        last = table.groupby("step").mean(numeric_only=True)
        print(f"[schedule] {name}: compile {compile_s:.0f} s, run {run_s:.0f} s, "
              f"{n_updates} model updates per seed")
        print(last[["eval_return"] + MODEL_COLUMNS].round(4).to_string())
        out["variants"][name] = dict(overrides=overrides, compile_s=compile_s, run_s=run_s,
                                     wall_s=time.perf_counter() - t0, model_updates=n_updates,
                                     curves=json.loads(last.reset_index().to_json(orient="records")))
    return out


def _model_updates(tr: Train, cfg: Config) -> int:
    """Model gradient steps per seed over the run (pre-training included)."""
    m, sch = tr.model, tr.schedule
    steps = sch.steps_per_interval * sch.num_intervals
    if m.epochs_per_step <= 0:
        return m.hp.pretrain_steps + steps * m.updates_per_env_step
    total = m.hp.pretrain_steps
    for i in range(1, steps + 1):
        rows = sch.warmup_steps + i
        n_train, _ = (int(x) for x in m.holdout.counts(jnp.int32(min(rows, tr.capacity))))
        total += max(1, int(m.epochs_per_step * n_train * cfg.num_envs / m.hp.batch_size))
    return total


def compare(args) -> dict:
    """Oracle vs ensemble, SAC-CE H=3: final IQM return and run-time cost, per env."""
    from dimreturn.campaign.sweep import run_and_store
    from dimreturn.campaign.store import Store

    out = {}
    for env in args.envs:
        budget = COMPARE_BUDGETS[env]
        row = {"budget": budget}
        for model in ("oracle", "ensemble"):
            cfg = Config(env, agent="sac", expansion="critic", horizon=3, model=model, budget=budget,
                         seeds=args.seeds, eval_envs=args.eval_envs)
            load_before = os.getloadavg()[0]
            outcome = run_and_store(cfg, args.results, progress=True)
            if outcome.status not in ("done", "stored"):
                raise RuntimeError(f"{env} {model}: {outcome.error} (log {outcome.log})")
            record = Store(args.results).load(cfg)
            table = record.metrics
            final = table.sort_values("step").groupby("seed").eval_return.last().to_numpy()
            timing = _timings(record)
            row[model] = dict(key=cfg.key, seeds=int(cfg.seeds), final_returns=final.tolist(),
                              final_iqm=float(iqm(final)), load_before=load_before,
                              load_after=os.getloadavg()[0], **timing)
            print(f"[compare] {env} {model}: final IQM return {row[model]['final_iqm']:.1f} "
                  f"over {cfg.seeds} seeds, run {timing['run_s']:.0f} s")
        row["run_time_ratio"] = row["ensemble"]["run_s"] / row["oracle"]["run_s"]
        out[env] = row
    return out


def report(summary: dict, note: str = "") -> str:
    """The compare part of a summary as the markdown table the book includes."""
    lines = [f"<!-- python benchmarks/ensemble.py report (from compare: SAC-CE H=3, oracle vs ensemble); "
             f"jax {jax.__version__}, {summary.get('device', '?')}, {summary.get('cpus', '?')} cores; "
             f"table written {time.strftime('%Y-%m-%d', time.gmtime())} (the runs' dates: the note below) -->",
             "| env (budget) | seeds | final IQM, oracle | final IQM, ensemble | run s, oracle | run s, ensemble "
             "| ensemble / oracle run time | compile s, oracle / ensemble |",
             "|---|---|---|---|---|---|---|---|"]
    for env, row in summary["compare"].items():
        o, e = row["oracle"], row["ensemble"]
        lines.append(f"| {env} ({row['budget']}) | {o['seeds']} | {o['final_iqm']:.1f} | {e['final_iqm']:.1f} "
                     f"| {o['run_s']:.0f} | {e['run_s']:.0f} | {row['run_time_ratio']:.2f}x "
                     f"| {o['compile_s']:.0f} / {e['compile_s']:.0f} |")
    lines.append("")
    for env, row in summary["compare"].items():
        for model in ("oracle", "ensemble"):
            finals = ", ".join(f"{x:.0f}" for x in row[model]["final_returns"])
            load = (f"; load average {row[model]['load_before']:.1f} before, {row[model]['load_after']:.1f} after"
                    if "load_before" in row[model] else "")
            lines.append(f"- {env}, {model}: final eval return per seed {finals}{load}.")
    if note:
        lines += ["", note]
    return "\n".join(lines) + "\n"


def _timings(record) -> dict:
    return {"compile_s": float(record.compile_s), "run_s": float(record.run_s)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("part", choices=("schedule", "compare", "all", "report"),
                   help="report: write --md from the compare part of --out")
    p.add_argument("--env", default="inverted_pendulum", help="schedule part: the env")
    p.add_argument("--steps", type=int, default=3000, help="schedule part: collected transitions (warm-up included)")
    p.add_argument("--evals", type=int, default=10, help="schedule part: evaluations along the run")
    p.add_argument("--envs", nargs="+", default=list(COMPARE_BUDGETS), choices=list(COMPARE_BUDGETS),
                   help="compare part: envs")
    p.add_argument("--seeds", type=int, default=None, help="default: the budget's (schedule: 1)")
    p.add_argument("--eval-envs", type=int, default=None, help="default: the budget's")
    p.add_argument("--results", default="results", help="compare part: results store")
    p.add_argument("--out", default="results/benchmarks/ensemble.json", help="summary JSON")
    p.add_argument("--md", default="book/measured/ensemble_compare.md", help="report part: markdown table")
    p.add_argument("--note", default="", help="report part: a closing line (the command, when it ran)")
    args = p.parse_args(argv)
    if args.part == "report":
        Path(args.md).write_text(report(json.loads(Path(args.out).read_text()), args.note))
        print(f"report: {args.md}")
        return 0
    summary = {"device": jax.devices()[0].device_kind, "cpus": os.cpu_count()}
    if args.part in ("schedule", "all"):
        s_args = argparse.Namespace(**{**vars(args), "seeds": args.seeds or 1, "eval_envs": args.eval_envs or 16})
        summary["schedule"] = schedule(s_args)
    if args.part in ("compare", "all"):
        summary["compare"] = compare(args)
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    previous = json.loads(path.read_text()) if path.exists() else {}
    path.write_text(json.dumps({**previous, **summary}, indent=1, default=float))
    print(f"summary: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
