"""Synthetic result tables with the shape of the real ones, for tests and figure previews.

The numbers mean nothing; the structure is what the sweep writes: one row per (run, seed,
step), H = 0 stored once per agent as the baseline (``expansion='none'``), diverged seeds
without rows past their termination step, NaN where a metric does not apply. The curves are
built to show the paper's qualitative story (small gains that shrink with H, AE collapsing for
long H), so a figure drawn from them looks like the real one.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pandas as pd

from dimreturn import config
from dimreturn.config import CONTINUOUS_METHODS, ENV_PRESETS, parse_method

#: Return scale of each env in the synthetic curves (roughly the paper's SAC returns).
_SCALE = {"inverted_pendulum": 1000.0, "cartpole_swingup": 800.0, "hopper": 3000.0,
          "walker2d": 4000.0, "halfcheetah": 9000.0, "breakout": 10.0, "freeway": 50.0,
          "asterix": 17.0, "space_invaders": 43.0}

SAC_METHODS = tuple(f"sac-{m}" for m in CONTINUOUS_METHODS)
DQN_METHODS = tuple(f"dqn-{m}" for m in config.DQN_METHODS)


def _key(*parts) -> str:
    return hashlib.sha256(repr(parts).encode()).hexdigest()[:16]


def _gain(expansion: str, model: str | None, horizon: int) -> tuple[float, float]:
    """(asymptote factor, speed factor) of a method at horizon H: diminishing in H."""
    if horizon == 0:
        return 1.0, 1.0
    sat = 1.0 - np.exp(-horizon / 2.0)
    if expansion == "critic":
        g = 0.2 if model == "oracle" else 0.08
        return 1.0 + g * sat, 1.0 + 0.8 * g * sat / 0.2
    if expansion == "retrace":
        return 1.0 + 0.07 * sat, 1.0 + 0.3 * sat
    # actor expansion: good for short H, collapses for long H
    return 1.05 - 0.02 * horizon, 1.1 - 0.02 * horizon


def learning_curves(
    envs=("inverted_pendulum", "hopper"),
    methods=SAC_METHODS,
    horizons=(0, 1, 3, 5),
    seeds: int = 3,
    num_evals: int = 20,
    total_steps: dict | None = None,
    diverge: bool = True,
    gammas=None,
    particles: int = 1,
    budget: str = "synthetic",
    rng_seed: int = 0,
) -> pd.DataFrame:
    """A tidy learning-curve table: one row per (run, seed, step), with every metric column.

    ``methods`` may mix agents ('sac-...', 'ddpg-...', 'dqn-...'); each agent gets its own
    H = 0 baseline run. ``gammas`` (a sequence) repeats every run per discount factor.
    With ``diverge``, actor-expansion seeds at H >= 10 terminate early with probability 1/2
    (no rows after the termination step), as the paper's long-horizon AE runs do.
    """
    rng = np.random.default_rng(rng_seed)
    rows = []
    agents = list(dict.fromkeys(parse_method(m)[0] for m in methods))
    runs = [(a, a) for a in agents] + [(m, parse_method(m)[0]) for m in methods]
    for env in envs:
        preset = ENV_PRESETS.get(env)
        total = (total_steps or {}).get(env, preset.total_steps if preset else 10_000)
        steps = (np.arange(1, num_evals + 1) * total // num_evals).astype(int)
        scale = _SCALE.get(env, 100.0)
        for gamma in (gammas if gammas is not None else [preset.gamma if preset else 0.99]):
            for method, agent in runs:
                _, expansion, model = parse_method(method)
                for horizon in ((0,) if expansion == "none" else [h for h in horizons if h > 0]):
                    amp, speed = _gain(expansion, model, horizon)
                    amp *= 1.0 - 2.0 * (0.99 - gamma) if gamma < 0.99 else 1.0
                    key = _key(env, method, horizon, gamma, particles, budget)
                    p = particles if expansion in ("critic", "actor") and agent == "sac" else 1
                    for seed in range(seeds):
                        a = scale * amp * rng.lognormal(0.0, 0.08)
                        x = steps / total
                        curve = a / (1.0 + np.exp(-(x * speed - 0.35) * 10.0))
                        ret = curve + rng.normal(0.0, 0.04 * scale, size=steps.size)
                        n = steps.size
                        if diverge and expansion == "actor" and horizon >= 10 and rng.random() < 0.5:
                            n = int(rng.integers(n // 4, 3 * n // 4))
                        grad_scale = 1e-2 * (1.0 + horizon / 10.0)
                        actor_scale = 1e-2 * (np.exp(horizon / 6.0) if expansion == "actor" else 1.0)
                        for i in range(n):
                            row = dict(
                                env=env, agent=agent, expansion=expansion, model=model,
                                horizon=horizon, particles=p, gamma=gamma, budget=budget,
                                method=method if expansion != "none" else agent, key=key,
                                seed=seed, step=int(steps[i]), eval_return=ret[i],
                                train_return=ret[i] * 0.9,
                                critic_loss=rng.lognormal(0, 0.3), actor_loss=-ret[i] / 10,
                                alpha_loss=np.nan, alpha=0.1 if agent == "sac" else np.nan,
                                target_mean=curve[i] / 10,
                                target_var=rng.lognormal(np.log(1 + horizon), 0.2),
                                critic_grad_mean=rng.normal(0, 1e-5),
                                critic_grad_abs_mean=grad_scale * 0.5,
                                critic_grad_std=grad_scale * rng.lognormal(0, 0.3),
                                actor_grad_mean=rng.normal(0, 1e-5) if agent != "dqn" else np.nan,
                                actor_grad_abs_mean=actor_scale * 0.5 if agent != "dqn" else np.nan,
                                actor_grad_std=(actor_scale * rng.lognormal(0, 0.5)
                                                if agent != "dqn" else np.nan),
                            )
                            if model == "ensemble":
                                row.update(model_loss=rng.lognormal(-3, 0.2), model_nll=-2.0,
                                           model_mse=1e-3 * (1 + x[i]))
                                for k in horizons:
                                    if 0 < k <= horizon:
                                        row[f"compounding_error_h{k}"] = (
                                            1e-3 * k**1.5 * scale / 1000 * rng.lognormal(0, 0.2))
                            rows.append(row)
    return pd.DataFrame(rows)


def target_checkpoints(horizons=(0, 1, 3, 5, 10, 20, 30), checkpoints: int = 25,
                       envs=None, total_steps: int = 100_000, rng_seed: int = 0) -> pd.DataFrame:
    """A table for the Q3 target analysis: columns [env,] checkpoint, step, horizon,
    wasserstein, target_mean, target_var, return (one row per checkpoint and H)."""
    rng = np.random.default_rng(rng_seed)
    rows = []
    for env in (envs or [None]):
        steps = np.linspace(total_steps / checkpoints, total_steps, checkpoints).astype(int)
        ret = 1000 / (1 + np.exp(-(steps / total_steps - 0.3) * 10)) + rng.normal(0, 20, checkpoints)
        for c, step in enumerate(steps):
            for h in horizons:
                row = dict(checkpoint=c, step=int(step), horizon=h,
                           wasserstein=5.0 / (1 + h) ** 0.5 * rng.lognormal(0, 0.1),
                           target_mean=ret[c] / 20 + rng.normal(0, 0.5),
                           target_var=1e-2 * (1 + h) ** 2 * rng.lognormal(0, 0.2),
                           **{"return": ret[c]})
                if env is not None:
                    row["env"] = env
                rows.append(row)
    return pd.DataFrame(rows)


def computation_records(envs=("inverted_pendulum", "hopper", "walker2d", "halfcheetah"),
                        methods=("sac-ce-oracle", "sac-ae-oracle", "sac-retrace"),
                        horizons=(0, 1, 3, 5, 10, 20, 30), seeds: int = 9,
                        device: str = "NVIDIA H100") -> pd.DataFrame:
    """A records table for the computation-time table: env, method, horizon, run_s,
    compile_s, seeds, device (H = 0 stored once per agent, as the sweep does)."""
    base = {"inverted_pendulum": 360.0, "cartpole_swingup": 600.0, "hopper": 1200.0,
            "walker2d": 1300.0, "halfcheetah": 2400.0}
    per_h = {"critic": 0.4, "actor": 2.0, "retrace": 0.02}
    rows = []
    for env in envs:
        b = base.get(env, 600.0)
        rows.append(dict(env=env, method=parse_method(methods[0])[0], horizon=0, run_s=b,
                         compile_s=10.0, seeds=seeds, device=device))
        for m in methods:
            _, expansion, _ = parse_method(m)
            for h in horizons:
                if h > 0:
                    rows.append(dict(env=env, method=m, horizon=h, run_s=b * (1 + per_h[expansion] * h),
                                     compile_s=10.0 + h, seeds=seeds, device=device))
    return pd.DataFrame(rows)


#: Run time per seed-transition at H = 0 in :func:`timings`, and its growth per step of H.
SECONDS_PER_TRANSITION = 1e-4
_COST_PER_H = {"none": 0.0, "critic": 0.4, "actor": 2.0, "retrace": 0.02}


def seconds_per_transition(expansion: str, horizon: int) -> float:
    """The run time per seed-transition :func:`timings` gives a run (the known answer)."""
    return SECONDS_PER_TRANSITION * (1.0 + _COST_PER_H[expansion] * horizon)


def timings(curves: pd.DataFrame, *, device: str = "NVIDIA H100", flops: bool = False) -> pd.DataFrame:
    """A timing table for the runs of a :func:`learning_curves` table, in the shape of
    :func:`dimreturn.analysis.tidy.timing_records` (one row per run key): ``run_s`` is
    :func:`seconds_per_transition` x seeds x total_steps (the env's last logged step). With
    ``flops``, a ``flops_per_update`` column of 1e6 x the same growth in H."""
    rows = []
    for key, r in curves.groupby("key", sort=False):
        first = r.iloc[0]
        seeds, total = int(r["seed"].nunique()), int(curves.loc[curves["env"] == first["env"], "step"].max())
        spt = seconds_per_transition(first["expansion"], int(first["horizon"]))
        row = dict(env=first["env"], method=first["method"], horizon=int(first["horizon"]),
                   particles=int(first["particles"]), gamma=float(first["gamma"]), seeds=seeds, total_steps=total,
                   compile_s=10.0, run_s=spt * seeds * total, device=device, host="synthetic", key=key)
        if flops:
            row["flops_per_update"] = 1e6 * spt / SECONDS_PER_TRANSITION
        rows.append(row)
    return pd.DataFrame(rows)
