"""Stored records reshaped into the long tables that figures and tables take.

- :func:`target_table`: the Q3 columns of a target-analysis run (``wasserstein_h{H}``,
  ``target_mean_h{H}``, ``target_var_h{H}``, one row per checkpoint) as one row per
  (checkpoint, H), the input of :func:`dimreturn.analysis.figures.target_distribution`.
- :func:`timing_records`: one row per stored run with its measured compile and run time and the
  device it ran on, the input of :func:`dimreturn.analysis.tables.computation_time_table`, and
  optionally the FLOPs of one update counted from its config (:mod:`dimreturn.campaign.flops`).
- :func:`probe_runs`: the Q4/Q5 probe columns of the runs that measured them
  (``probe_actor_grad_std_{model}_h{H}``, ``probe_target_var_...``, ``probe_target_bias_...``)
  in the form of the runs' own table, one pseudo-run per (model, H), so that the figures and
  narratives of the in-training measures read them as they are.
- :func:`device_label`: a record's machine in a few words.
"""

from __future__ import annotations

import re
from typing import Any, Iterable, Mapping

import pandas as pd

from dimreturn.config import Config

_TARGET_COLUMN = re.compile(r"^(wasserstein|target_mean|target_var)_h(\d+)$")
_PROBE_COLUMN = re.compile(r"^probe_(actor_grad_std|target_var|target_bias)_(\w+?)_h(\d+)$")
#: What each probe stands for: (the column it fills in the pseudo-run, the expansion it probes).
PROBES = {"actor_grad_std": ("actor_grad_std", "ae"), "target_var": ("target_var", "ce"),
          "target_bias": ("target_bias", "ce")}


def probe_runs(curves: pd.DataFrame, probe: str = "actor_grad_std") -> pd.DataFrame:
    """The ``probe`` columns of the runs in ``curves`` that measured them (:mod:`dimreturn.rl.probes`),
    as a runs table of pseudo-runs: for each (model, H > 0) of the probes, the rows of the probed
    run at its probed checkpoints with ``method`` the expansion agent the probe reproduces
    (``sac-ae-oracle`` for the actor gradient through the oracle, ``sac-ce-ensemble`` for the
    CE target through the learned model), ``horizon`` H and the probe's value in the column the
    agent's own runs log (``actor_grad_std``; ``target_var``, ``target_bias``); H = 0 is the plain
    agent's row (``method`` the agent). ``source`` is ``"probe"`` on every row, to tell them from
    the measures the expansion runs log while they train. Empty (with the table's columns) when
    no run has the probe.

    ``probe``: ``actor_grad_std`` (Q5), ``target_var`` or ``target_bias`` (Q4).
    """
    if probe not in PROBES:
        raise ValueError(f"probe = {probe!r} is not allowed; allowed: {', '.join(PROBES)}")
    column, short = PROBES[probe]
    found = [(m.group(2), int(m.group(3)), c) for c in curves.columns
             if (m := _PROBE_COLUMN.match(c)) and m.group(1) == probe]
    keep = [c for c in curves.columns if not c.startswith("probe_") and c not in ("actor_grad_std", "target_var",
                                                                              "target_bias")]
    frames = []
    if found:
        probed = curves[curves[[c for *_, c in found]].notna().any(axis=1)]
        for model, h, c in found:
            if h == 0 and model != found[0][0]:
                continue  # H = 0 uses no model: one pseudo-run, whichever model's column
            rows = probed[keep].copy()
            rows["horizon"] = h
            rows["method"] = rows["agent"] if h == 0 else rows["agent"] + f"-{short}-{model}"
            rows["expansion"] = "none" if h == 0 else {"ae": "actor", "ce": "critic"}[short]
            rows["model"] = None if h == 0 else model
            rows[column] = probed[c].to_numpy()
            frames.append(rows)
    out = pd.concat(frames, ignore_index=True) if frames else curves[keep].iloc[:0].assign(**{column: []})
    return out.assign(source="probe")


def target_horizons(curves: pd.DataFrame) -> list[int]:
    """The horizons H for which ``curves`` has Q3 columns, ascending."""
    return sorted({int(m.group(2)) for c in curves.columns if (m := _TARGET_COLUMN.match(c))})


def target_table(curves: pd.DataFrame, seed: int | None = None) -> pd.DataFrame:
    """fig:sac_h_target_wasserstein's long table from a target-analysis run's curves.

    ``curves``: :meth:`~dimreturn.campaign.store.Store.load_grid` rows of runs with a target analysis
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


def target_summary(targets: pd.DataFrame) -> pd.DataFrame:
    """:func:`target_table` averaged over its checkpoints: per env and H, the mean Wasserstein-1
    distance to the Monte Carlo returns and the targets' mean and variance."""
    return targets.groupby(["env", "horizon"])[["wasserstein", "target_mean", "target_var"]].mean()


def device_label(provenance: Mapping[str, Any]) -> str:
    """'CPU: AMD EPYC 7B13 (2 cores)' or 'gpu: NVIDIA H100' from a record's provenance."""
    platform = provenance.get("platform") or "unknown"
    if platform == "cpu":
        return f"CPU: {provenance.get('cpu') or 'unknown model'} ({provenance.get('cpu_count') or '?'} cores)"
    devices = provenance.get("devices") or []
    kinds = sorted({d.split(":", 1)[-1] or d for d in devices})
    return f"{platform}: {', '.join(kinds) or 'unknown'}" + (f" x{len(devices)}" if len(devices) > 1 else "")


def timing_records(store, configs: Iterable[Config], flops: bool = False) -> pd.DataFrame:
    """One row per config stored in ``store`` (a :class:`~dimreturn.campaign.store.Store`): env, method,
    horizon, particles, gamma, seeds, total_steps (collected transitions per seed), compile_s,
    run_s, device (:func:`device_label`), host, key. Configs without a valid record are left
    out. ``flops``: also ``flops_per_update`` and ``model_flops_per_update``, the FLOPs of one
    update of each row's config and the dynamics model's part of them, counted from the config
    (:func:`dimreturn.campaign.flops.with_flops`; the records do not store them)."""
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
        from dimreturn.campaign import flops as flop_count

        out = flop_count.with_flops(out, configs)
    return out
