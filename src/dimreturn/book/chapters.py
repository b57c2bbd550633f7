"""The book's chapters and where its files live.

:data:`CHAPTERS` lists every notebook in the order of ``_toc.yml``, with the grids it runs and
the figures it promises; the paths are all relative to the repository root (:func:`root`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Chapter:
    """One notebook of the book: the grids it runs and the figures it promises (file stems in
    the figure folder; the book's test checks that each is rendered)."""

    name: str
    title: str
    grids: tuple[str, ...] = ()
    figures: tuple[str, ...] = ()

    @property
    def source(self) -> Path:
        return root() / "notebooks" / f"{self.name}.ipynb"


#: Every notebook, in the order of the table of contents.
CHAPTERS: tuple[Chapter, ...] = (
    Chapter("budgets", "Budgets"),
    Chapter("preliminaries", "Preliminaries: the value-expansion estimators", figures=("appendix_a_identity",)),
    Chapter("diminishing_returns", "Diminishing returns on continuous control", ("sac_main",),
            ("sac_learning_curves", "sac_final_performance", "sac_learning_speed", "sac_improvement",
             "sac_performance_profiles", "sac_cost")),
    Chapter("discrete", "Diminishing returns on discrete control", ("dqn_main",),
            ("dqn_aggregated", "dqn_learning_curves", "dqn_final_performance", "dqn_improvement",
             "dqn_performance_profiles", "dqn_cost")),
    Chapter("target_distributions", "Q3: H-step target distributions", ("target_analysis",),
            ("sac_target_distributions",)),
    Chapter("target_variance", "Q4: is target variance the cause?",
            ("ddpg_main", "sac_particles", "sac_main", "probes"),
            ("ddpg_aggregated", "ddpg_final_performance", "sac_particles", "probe_targets")),
    Chapter("gradients", "Q5: gradients", ("gradients", "probes"),
            ("selected_gradients", "sac_critic_gradients", "sac_actor_gradients", "ddpg_critic_gradients",
             "ddpg_actor_gradients", "probe_actor_gradients")),
    Chapter("discount", "Q6: the discount factor", ("discount",), ("discount_ablation_ce", "discount_ablation_retrace")),
    Chapter("model_error", "Model error and its cost", ("sac_main", "ddpg_main"),
            ("sac_compounding_error", "ddpg_compounding_error")),
    Chapter("appendix", "Appendix: hyperparameters, computation times, DDPG per env",
            ("sac_main", "ddpg_main", "dqn_main"), ("ddpg_learning_curves",)),
)
CHAPTER_BY_NAME = {c.name: c for c in CHAPTERS}


def root() -> Path:
    """The repository root: the directory holding ``_toc.yml``, searched upwards from the working
    directory (a notebook opened in ``notebooks/``), else from this file (an editable install)."""
    for start in (Path.cwd(), Path(__file__).resolve().parent):
        for d in (start, *start.parents):
            if (d / "_toc.yml").is_file() and (d / "notebooks").is_dir():
                return d
    raise FileNotFoundError("no _toc.yml above the working directory or the dimreturn package: "
                            "run from the repository")


def resolve(path: str | os.PathLike) -> Path:
    """A path given to the book: absolute as is, relative to the repository root otherwise."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else root() / p


def figures_dir(budget: str) -> Path:
    return root() / "_build" / "figures" / budget


def log_dir(budget: str) -> Path:
    """Where a page's kernel and native libraries log (XLA's compile alarms, the kernel's own log)."""
    return root() / "_build" / "logs" / budget


def stage_dir(budget: str) -> Path:
    return root() / "_build" / "book" / budget


def failed_notebooks_dir(budget: str) -> Path:
    """Where the build keeps the executed copy of a notebook that failed, to look at."""
    return root() / "_build" / "failed" / budget
