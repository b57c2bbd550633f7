"""A config's training program compiled once and run twice from the same keys, for the
determinism checks. At the smoke budget it compiles as a run does (unoptimised,
``Config.compiler_options``), so the book's smoke notebooks find these programs in the
session's compilation cache."""

from __future__ import annotations

import jax

from dimreturn.config import Config
from dimreturn.rl.train import Train


def compiled_program(config: Config):
    """The run's ``start`` and ``advance`` executables (``Train.compile``) and a
    ``run()`` that executes the whole schedule from the seeds' fixed keys into a RunResult.

    Traced from empty in-memory caches, as a fresh process (a notebook's kernel) traces it: the
    lowering shares a nested ``jit`` between its call sites by the identity of its traced jaxpr,
    so a worker whose earlier tests left other entries in JAX's trace caches can lower a
    different module for the same config, and miss the program the book's kernels stored in the
    persistent compilation cache."""
    jax.clear_caches()
    tr = Train(config)
    keys = tr.keys()
    executables = tr.compile(keys)
    return tr, lambda: tr.execute(executables, keys)[1]
