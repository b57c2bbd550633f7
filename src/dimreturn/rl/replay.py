"""Replay on the device, inside the scanned carry: a ring buffer laid out ``[time, env]``.

The layout keeps consecutive steps of one env in one column, so a Retrace window of
``H + 1`` transitions is a run of rows in one column. Windows are drawn only among the
``size - H`` oldest starts, so they never reach past the write head (the newest row) and never
mix envs; episode boundaries inside a window are handled by the estimator's masks.

A row (a pytree: observations, actions, rewards, flags, simulator snapshots) is stored packed:
every field bit-cast to ``uint32`` and laid side by side in one array ``[capacity, num_envs,
width]``, as brax's replay stores its transitions. One array means one in-place write per env
step and one gather per minibatch; with a field per array, XLA's CPU backend copied whole
replay columns on every step for a single seed (``benchmarks/sac_loop.py``). Bit-casting is
exact (an 8-byte dtype, under ``jax_enable_x64``, takes two words); booleans are stored as 0/1.
:func:`take` and :func:`fields` give the fields back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@dataclass(frozen=True)
class Layout:
    """Where each field of a row lives in the packed width: static, part of the program."""

    treedef: Any
    shapes: tuple[tuple[int, ...], ...]  # per leaf, without the leading env axis
    dtypes: tuple[Any, ...]

    @property
    def words(self) -> tuple[int, ...]:
        """uint32 words per element of each leaf (2 for 8-byte dtypes)."""
        return tuple(1 if d == np.bool_ else d.itemsize // 4 for d in self.dtypes)

    @property
    def sizes(self) -> tuple[int, ...]:
        return tuple(math.prod(s) * w for s, w in zip(self.shapes, self.words))

    @property
    def width(self) -> int:
        return sum(self.sizes)


def _layout(example: Any) -> Layout:
    leaves, treedef = jax.tree_util.tree_flatten(example)
    for leaf in leaves:
        if leaf.dtype != jnp.bool_ and np.dtype(leaf.dtype).itemsize not in (4, 8):
            raise TypeError(f"replay fields must be bool or of a 4- or 8-byte dtype, got {leaf.dtype} "
                            f"of shape {leaf.shape}")
    return Layout(treedef, tuple(tuple(x.shape[1:]) for x in leaves), tuple(np.dtype(x.dtype) for x in leaves))


def pack(layout: Layout, row: Any) -> jax.Array:
    """A row pytree (leading axis num_envs) as ``uint32 [num_envs, width]``."""
    leaves = layout.treedef.flatten_up_to(row)
    n = jnp.shape(leaves[0])[0]
    def word(x, d):
        return jnp.asarray(x, jnp.uint32) if d == np.bool_ else jax.lax.bitcast_convert_type(jnp.asarray(x, d), jnp.uint32)

    words = [word(x, d).reshape(n, -1) for x, d in zip(leaves, layout.dtypes)]
    return jnp.concatenate(words, axis=-1)


def _unpack(layout: Layout, words: jax.Array) -> Any:
    """Packed rows ``[..., width]`` back to the row pytree (leaves ``[..., *shape]``)."""
    leaves, start = [], 0
    for shape, dtype, size, w in zip(layout.shapes, layout.dtypes, layout.sizes, layout.words):
        part = words[..., start:start + size].reshape(words.shape[:-1] + shape + ((w,) if w > 1 else ()))
        start += size
        leaves.append(part.astype(jnp.bool_) if dtype == np.bool_ else jax.lax.bitcast_convert_type(part, dtype))
    return jax.tree_util.tree_unflatten(layout.treedef, leaves)


@struct.dataclass
class Replay:
    data: jax.Array  # uint32 [capacity, num_envs, width]: packed rows (see the module docstring)
    head: jax.Array  # int32: next row to write
    size: jax.Array  # int32: filled rows
    layout: Layout = struct.field(pytree_node=False)

    @property
    def capacity(self) -> int:
        return self.data.shape[0]

    @property
    def num_envs(self) -> int:
        return self.data.shape[1]


def init(example: Any, capacity: int) -> Replay:
    """An empty buffer for rows shaped like ``example`` (a pytree with leading axis num_envs)."""
    layout = _layout(example)
    n = jax.tree_util.tree_leaves(example)[0].shape[0]
    return Replay(data=jnp.zeros((capacity, n, layout.width), jnp.uint32), head=jnp.int32(0), size=jnp.int32(0),
                  layout=layout)


def add(replay: Replay, row: Any) -> Replay:
    """Write one vectorised step (leading axis num_envs) at the head."""
    data = replay.data.at[replay.head].set(pack(replay.layout, row))
    cap = replay.capacity
    return replay.replace(data=data, head=(replay.head + 1) % cap, size=jnp.minimum(replay.size + 1, cap))


def take(replay: Replay, rows: Any, envs: Any = slice(None)) -> Any:
    """The fields of ``data[rows, envs]`` (NumPy indexing of the ``[time, env]`` axes)."""
    return _unpack(replay.layout, replay.data[rows, envs])


def fields(replay: Replay) -> Any:
    """Every stored row as the row pytree, leaves ``[capacity, num_envs, ...]``."""
    return _unpack(replay.layout, replay.data)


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
    return take(replay, rows, envs[:, None])


def sample(replay: Replay, key: jax.Array, batch: int) -> Any:
    """A pytree of ``[batch, ...]`` single transitions, uniform over everything stored."""
    return jax.tree_util.tree_map(lambda x: x[:, 0], sample_windows(replay, key, batch, 1))
