"""Small pure helpers of the training step: target updates, gradient statistics, finiteness."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp


def soft_update(target: Any, online: Any, tau: float) -> Any:
    """Polyak averaging ``target <- (1 - tau) target + tau online``."""
    return jax.tree_util.tree_map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def grad_stats(grads: Any) -> dict[str, jax.Array]:
    """Mean, mean absolute value and standard deviation over all parameters of one gradient,
    the statistics of the paper's gradient figures (``fig:expansion_selected_grads``).

    Summed leaf by leaf (two passes, as ``jnp.std``) rather than over one concatenated vector:
    the same numbers without a copy of the whole gradient per update."""
    leaves = jax.tree_util.tree_leaves(grads)
    n = sum(x.size for x in leaves)
    mean = sum(jnp.sum(x) for x in leaves) / n
    abs_mean = sum(jnp.sum(jnp.abs(x)) for x in leaves) / n
    var = sum(jnp.sum(jnp.square(x - mean)) for x in leaves) / n
    return {"mean": mean, "abs_mean": abs_mean, "std": jnp.sqrt(var)}


def all_finite(tree: Any) -> jax.Array:
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        return jnp.ones((), bool)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
