"""A config's training program compiled once (unoptimised: the smoke tests check behaviour, not
speed) and run twice from the same keys, for the determinism checks."""

from __future__ import annotations

from dimreturn.config import Config
from dimreturn.train import Train

#: XLA without its optimisation passes: compiling a smoke program dominates a smoke test.
FAST = {"xla_backend_optimization_level": 0}


def compiled_program(config: Config):
    """The run's ``start`` and ``advance`` executables (``Train.compile``, unoptimised) and a
    ``run()`` that executes the whole schedule from the seeds' fixed keys into a RunResult."""
    tr = Train(config)
    keys = tr.keys()
    executables = tr.compile(keys, FAST)
    return tr, lambda: tr.execute(executables, keys)[1]
