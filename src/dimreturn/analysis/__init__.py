"""Analysis: learning curves to the paper's statistics (:mod:`.aggregate`), figures
(:mod:`.figures`) and tables (:mod:`.tables`); intervals over seeds that cover, differences that are tests and
the seeds that would settle a comparison (:mod:`.intervals`); beyond the paper's figures -- probability of
improvement, performance profiles, cost, the saturating horizon -- in :mod:`.beyond`;
:mod:`.synthetic` makes tables of the same shape for tests and previews."""

from dimreturn.analysis.aggregate import (
    DIVERGED_RULES, FINAL_WINDOW, NEVER_REACHED, aggregate_curves, baseline_rows, budget_steps, default_baseline,
    end_scores, particle_gaps, reach_percent,
    env_curves, final_performance, final_performance_gap, interval_estimate, ipr, iqm, iqm_over_time,
    learning_speed, nan_iqm, normalization_constants, normalize, present_methods, run_curves, select,
    with_baseline,
)

__all__ = [
    "DIVERGED_RULES", "FINAL_WINDOW", "NEVER_REACHED", "aggregate_curves", "baseline_rows", "budget_steps",
    "end_scores", "particle_gaps", "reach_percent",
    "default_baseline", "env_curves", "final_performance", "final_performance_gap",
    "interval_estimate", "ipr", "iqm", "iqm_over_time", "learning_speed", "nan_iqm",
    "normalization_constants", "normalize", "present_methods", "run_curves", "select",
    "with_baseline",
]
