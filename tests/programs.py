"""A config's training program compiled once (unoptimised: the smoke tests check behaviour, not
speed) and run twice from the same keys, for the determinism checks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dimreturn.config import Config
from dimreturn.train import Train

#: XLA without its optimisation passes: compiling a smoke program dominates a smoke test.
FAST = {"xla_backend_optimization_level": 0}


def compiled_program(config: Config):
    """The run's ``start`` and ``advance`` executables (as ``Train.compile``, unoptimised) and a
    ``run()`` that executes the whole schedule from the seeds' fixed keys into a RunResult."""
    tr = Train(config)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(config.seeds))
    start = jax.jit(tr.start).lower(keys).compile(FAST)
    advance = jax.jit(tr.advance, donate_argnums=0).lower(jax.eval_shape(tr.start, keys)).compile(FAST)

    def run():
        rs, history = start(keys), []
        for _ in range(tr.schedule.num_intervals):
            rs, metrics = advance(rs)
            history.append(jax.tree_util.tree_map(np.asarray, metrics))
        stacked = {k: np.stack([m[k] for m in history]) for k in history[0]}
        return tr.collect(rs, stacked, 0.0, 0.0)

    return tr, run
