"""Small pure helpers of the training step: target updates, gradient statistics, finiteness."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp


def soft_update(target: Any, online: Any, tau: float) -> Any:
    """Polyak averaging ``target <- (1 - tau) target + tau online``."""
    return jax.tree_util.tree_map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def flat(tree: Any) -> jax.Array:
    return jnp.concatenate([jnp.ravel(x) for x in jax.tree_util.tree_leaves(tree)])


def grad_stats(grads: Any) -> dict[str, jax.Array]:
    """Mean, mean absolute value and standard deviation over all parameters of one gradient,
    the statistics of the paper's gradient figures (``fig:expansion_selected_grads``)."""
    g = flat(grads)
    return {"mean": g.mean(), "abs_mean": jnp.abs(g).mean(), "std": g.std()}


def all_finite(tree: Any) -> jax.Array:
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        return jnp.ones((), bool)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
