"""Replay on the device, inside the scanned carry: a ring buffer laid out ``[time, env]``.

The layout keeps consecutive steps of one env in one column, so a Retrace window of
``H + 1`` transitions is a run of rows in one column. Windows are drawn only among the
``size - H`` oldest starts, so they never reach past the write head (the newest row) and never
mix envs; episode boundaries inside a window are handled by the estimator's masks.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Replay:
    data: Any  # pytree of arrays [capacity, num_envs, ...]
    head: jax.Array  # int32: next row to write
    size: jax.Array  # int32: filled rows

    @property
    def capacity(self) -> int:
        return jax.tree_util.tree_leaves(self.data)[0].shape[0]

    @property
    def num_envs(self) -> int:
        return jax.tree_util.tree_leaves(self.data)[0].shape[1]


def init(example: Any, capacity: int) -> Replay:
    """An empty buffer for rows shaped like ``example`` (a pytree with leading axis num_envs)."""
    data = jax.tree_util.tree_map(lambda x: jnp.zeros((capacity,) + x.shape, x.dtype), example)
    return Replay(data=data, head=jnp.int32(0), size=jnp.int32(0))


def add(replay: Replay, row: Any) -> Replay:
    """Write one vectorised step (leading axis num_envs) at the head."""
    data = jax.tree_util.tree_map(lambda buf, x: buf.at[replay.head].set(x), replay.data, row)
    cap = replay.capacity
    return replay.replace(data=data, head=(replay.head + 1) % cap, size=jnp.minimum(replay.size + 1, cap))


def _rows(replay: Replay, offsets: jax.Array) -> jax.Array:
    """Buffer rows of chronological offsets (0 = oldest filled row)."""
    return (replay.head - replay.size + offsets) % replay.capacity


def window_indices(replay: Replay, key: jax.Array, batch: int, length: int) -> tuple[jax.Array, jax.Array]:
    """Row indices ``[batch, length]`` and env indices ``[batch]`` of uniform windows.

    A window is ``length`` consecutive rows of one env column, all written and in order,
    the last at most the newest row. ``length = 1`` samples single transitions.
    Requires ``size >= length``.
    """
    k_start, k_env = jax.random.split(key)
    starts = jax.random.randint(k_start, (batch,), 0, replay.size - length + 1)
    envs = jax.random.randint(k_env, (batch,), 0, replay.num_envs)
    rows = _rows(replay, starts[:, None] + jnp.arange(length)[None, :])
    return rows, envs


def sample_windows(replay: Replay, key: jax.Array, batch: int, length: int) -> Any:
    """A pytree of ``[batch, length, ...]`` windows (see :func:`window_indices`)."""
    rows, envs = window_indices(replay, key, batch, length)
    return jax.tree_util.tree_map(lambda buf: buf[rows, envs[:, None]], replay.data)


def sample(replay: Replay, key: jax.Array, batch: int) -> Any:
    """A pytree of ``[batch, ...]`` single transitions, uniform over everything stored."""
    return jax.tree_util.tree_map(lambda x: x[:, 0], sample_windows(replay, key, batch, 1))
