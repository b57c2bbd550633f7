"""Stored records reshaped into the long tables that figures and tables take.

- :func:`target_table`: the Q3 columns of a target-analysis run (``wasserstein_h{H}``,
  ``target_mean_h{H}``, ``target_var_h{H}``, one row per checkpoint) as one row per
  (checkpoint, H), the input of :func:`dimreturn.analysis.figures.target_distribution`.
- :func:`timing_records`: one row per stored run with its measured compile and run time and the
  device it ran on, the input of :func:`dimreturn.analysis.tables.computation_time_table`, and
  optionally the FLOPs of one update counted from its config (:mod:`dimreturn.flops`).
- :func:`device_label`: a record's machine in a few words.
"""

from __future__ import annotations

import re
from typing import Any, Iterable, Mapping

import pandas as pd

from dimreturn.config import Config

_TARGET_COLUMN = re.compile(r"^(wasserstein|target_mean|target_var)_h(\d+)$")


def target_horizons(curves: pd.DataFrame) -> list[int]:
    """The horizons H for which ``curves`` has Q3 columns, ascending."""
    return sorted({int(m.group(2)) for c in curves.columns if (m := _TARGET_COLUMN.match(c))})


def target_table(curves: pd.DataFrame, seed: int | None = None) -> pd.DataFrame:
    """fig:sac_h_target_wasserstein's long table from a target-analysis run's curves.

    ``curves``: :meth:`~dimreturn.store.Store.load_grid` rows of runs with a target analysis
    (one run per env). The paper analyses *one* training run, so one seed is kept: ``seed``, or
    the lowest seed id logged in each env. Rows whose Q3 columns are all NaN (an interval
    without the analysis) are dropped.

    Columns: env, seed, checkpoint (0, 1, ... along the run), step, horizon, wasserstein,
    target_mean, target_var, return (the evaluation return at the checkpoint), mc_return_mean,
    mc_return_var.
    """
    horizons = target_horizons(curves)
    if not horizons:
        raise ValueError("the curves have no wasserstein_h<H> / target_mean_h<H> / target_var_h<H> columns "
                         "(they come from runs of the 'target_analysis' grid)")
    frames = []
    for env, rows in curves.groupby("env", sort=False):
        chosen = int(rows["seed"].min()) if seed is None else seed
        run = rows[rows["seed"] == chosen].sort_values("step")
        if run.empty:
            raise ValueError(f"no rows of seed {chosen} in env {env}")
        q3 = [f"{stat}_h{h}" for h in horizons for stat in ("wasserstein", "target_mean", "target_var")
              if f"{stat}_h{h}" in run]
        run = run[run[q3].notna().any(axis=1)].reset_index(drop=True)
        for h in horizons:
            frames.append(pd.DataFrame(dict(
                env=env, seed=chosen, checkpoint=run.index.to_numpy(), step=run["step"].to_numpy(), horizon=h,
                wasserstein=run.get(f"wasserstein_h{h}"), target_mean=run.get(f"target_mean_h{h}"),
                target_var=run.get(f"target_var_h{h}"), **{"return": run["eval_return"].to_numpy()},
                mc_return_mean=run.get("mc_return_mean"), mc_return_var=run.get("mc_return_var"))))
    return pd.concat(frames, ignore_index=True)


def device_label(provenance: Mapping[str, Any]) -> str:
    """'CPU: AMD EPYC 7B13 (2 cores)' or 'gpu: NVIDIA H100' from a record's provenance."""
    platform = provenance.get("platform") or "unknown"
    if platform == "cpu":
        return f"CPU: {provenance.get('cpu') or 'unknown model'} ({provenance.get('cpu_count') or '?'} cores)"
    devices = provenance.get("devices") or []
    kinds = sorted({d.split(":", 1)[-1] or d for d in devices})
    return f"{platform}: {', '.join(kinds) or 'unknown'}" + (f" x{len(devices)}" if len(devices) > 1 else "")


def timing_records(store, configs: Iterable[Config], flops: bool = False) -> pd.DataFrame:
    """One row per config stored in ``store`` (a :class:`~dimreturn.store.Store`): env, method,
    horizon, particles, gamma, seeds, total_steps (collected transitions per seed), compile_s,
    run_s, device (:func:`device_label`), host, key. Configs without a valid record are left
    out. ``flops``: also ``flops_per_update`` and ``model_flops_per_update``, the FLOPs of one
    update of each row's config and the dynamics model's part of them, counted from the config
    (:func:`dimreturn.flops.with_flops`; the records do not store them)."""
    configs = list(configs)
    rows = []
    for config in configs:
        if not store.has(config):
            continue
        prov = store.provenance(config)
        rows.append(dict(env=config.env, method=config.method, horizon=config.horizon, particles=config.particles,
                         gamma=config.gamma, seeds=config.seeds, total_steps=config.total_steps,
                         compile_s=float(prov["compile_s"]), run_s=float(prov["run_s"]), device=device_label(prov),
                         host=prov.get("host"), key=config.key))
    out = pd.DataFrame(rows, columns=["env", "method", "horizon", "particles", "gamma", "seeds", "total_steps",
                                      "compile_s", "run_s", "device", "host", "key"])
    if flops:
        from dimreturn import flops as flop_count

        out = flop_count.with_flops(out, configs)
    return out
