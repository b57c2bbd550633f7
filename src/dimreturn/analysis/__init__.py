"""What many stored runs say: records to the paper's statistics, figures, tables and verdicts.

Tidy tables from the records (:mod:`.tidy`); learning curves to the paper's statistics
(:mod:`.aggregate`), intervals over seeds that cover, differences that are tests and the seeds
that would settle a comparison (:mod:`.intervals`); the paper's verdicts, holds / does not hold
/ not settled, from the data (:mod:`.findings`) and their sentences (:mod:`.narrative`), in the
one vocabulary of :mod:`.labels` (with its number and interval formats); figures
(:mod:`.figures`) and tables (:mod:`.tables`); beyond the paper's figures -- probability of
improvement, performance profiles, cost, the saturating horizon -- in :mod:`.beyond`; appendix
A's identity (:mod:`.appendix_a`); :mod:`.synthetic` makes tables of the same shape for tests
and previews.

This floor stands on :mod:`dimreturn.campaign` (the stored records) and :mod:`dimreturn.rl`
(appendix A's identity runs its estimators); only :mod:`dimreturn.book` and :mod:`dimreturn.cli`
above it import it."""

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
