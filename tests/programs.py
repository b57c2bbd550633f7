"""A config's training program compiled once and run twice from the same keys, for the
determinism checks. At the smoke budget it compiles as a run does (unoptimised,
``Config.compiler_options``), so the book's smoke notebooks find these programs in the
session's compilation cache."""

from __future__ import annotations

from dimreturn.config import Config
from dimreturn.train import Train


def compiled_program(config: Config):
    """The run's ``start`` and ``advance`` executables (``Train.compile``) and a
    ``run()`` that executes the whole schedule from the seeds' fixed keys into a RunResult."""
    tr = Train(config)
    keys = tr.keys()
    executables = tr.compile(keys)
    return tr, lambda: tr.execute(executables, keys)[1]
