"""What a run produces, in memory: the config, per-seed metric curves, seed fates, timings.

On disk a record is a directory with ``config.json``, ``metrics.parquet`` and
``provenance.json`` (see :mod:`dimreturn.campaign.store`). The metric table is tidy: one row per
(seed, step), ``step`` counting collected transitions (warm-up included), one column per
metric (see :data:`METRIC_COLUMNS`). A seed that diverged has no rows past the log interval in
which it terminated; its fate is in ``seeds``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import pandas as pd

from dimreturn.config import Config

#: Columns every continuous run logs (NaN where a metric does not apply, e.g. alpha for DDPG).
CONTINUOUS_METRICS = (
    "eval_return", "train_return", "critic_loss", "actor_loss", "alpha_loss", "alpha",
    "target_mean", "target_var",
    "critic_grad_mean", "critic_grad_abs_mean", "critic_grad_std",
    "actor_grad_mean", "actor_grad_abs_mean", "actor_grad_std",
)
#: Extra columns of runs with the learned ensemble.
ENSEMBLE_METRICS = ("model_loss", "model_nll", "model_mse")  # + compounding_error_h{H}
#: Columns every DQN run logs.
DQN_METRICS = (
    "eval_return", "train_return", "critic_loss", "q_mean", "target_mean", "target_var", "epsilon",
    "critic_grad_mean", "critic_grad_abs_mean", "critic_grad_std",
)
METRIC_COLUMNS = tuple(dict.fromkeys(CONTINUOUS_METRICS + ENSEMBLE_METRICS + DQN_METRICS))

#: Divergence reasons recorded per seed (a parameter cannot turn non-finite without a non-finite
#: loss or gradient statistic at the same update: ``Train.update``).
DIVERGENCE_REASONS = ("non-finite loss", "non-finite gradient")


@dataclass
class SeedFate:
    seed: int
    status: str = "ok"  # "ok" | "diverged"
    terminated_at: int | None = None  # step (collected transitions) of the first non-finite value
    reason: str | None = None  # one of DIVERGENCE_REASONS

    def to_dict(self) -> dict[str, Any]:
        return dict(seed=self.seed, status=self.status, terminated_at=self.terminated_at, reason=self.reason)


@dataclass
class RunResult:
    config: Config
    metrics: pd.DataFrame  # columns: seed, step, <metrics>
    seeds: list[SeedFate]
    compile_s: float
    run_s: float
    extras: dict[str, Any] = field(default_factory=dict)  # e.g. checkpoints for the target analysis
    attempts: int = 1  # processes the run took: more than one when it resumed from a checkpoint
    #: The machine of each attempt (:func:`dimreturn.machine.summary`), when there were several;
    #: None for a run in one process (the record's provenance names its machine).
    attempts_on: list[dict[str, Any]] | None = None

    @property
    def diverged(self) -> list[SeedFate]:
        return [s for s in self.seeds if s.status != "ok"]
