"""The replay ring buffer: order, wrap-around, and Retrace windows that never cross the head."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from dimreturn.rl import replay as rb


def filled(capacity, num_envs, writes):
    """A buffer after ``writes`` vectorised steps; each row stores (time written, env index)."""
    buf = rb.init({"t": jnp.zeros(num_envs, jnp.int32), "env": jnp.zeros(num_envs, jnp.int32)}, capacity)
    for t in range(writes):
        buf = rb.add(buf, {"t": jnp.full(num_envs, t, jnp.int32), "env": jnp.arange(num_envs, dtype=jnp.int32)})
    return buf


def test_add_wraps_and_keeps_newest():
    buf = filled(capacity=4, num_envs=2, writes=6)
    assert int(buf.size) == 4 and int(buf.head) == 2
    np.testing.assert_array_equal(np.sort(np.asarray(rb.fields(buf)["t"][:, 0])), [2, 3, 4, 5])


@settings(max_examples=40, deadline=None)
@given(capacity=st.integers(2, 16), num_envs=st.integers(1, 4), extra=st.integers(0, 40),
       length=st.integers(1, 6), seed=st.integers(0, 10**6))
def test_windows_are_consecutive_same_env_and_never_past_head(capacity, num_envs, extra, length, seed):
    length = min(length, capacity)
    writes = length + extra
    buf = filled(capacity, num_envs, writes)
    w = rb.sample_windows(buf, jax.random.PRNGKey(seed), 64, length)
    t, env = np.asarray(w["t"]), np.asarray(w["env"])
    newest = writes - 1
    oldest = max(0, writes - capacity)
    # Consecutive in time, one env per window, inside the stored range, last <= newest written.
    assert (np.diff(t, axis=1) == 1).all()
    assert (env == env[:, :1]).all()
    assert (t >= oldest).all() and (t <= newest).all()


def test_sampling_covers_all_starts_uniformly():
    buf = filled(capacity=8, num_envs=1, writes=8)
    w = rb.sample_windows(buf, jax.random.PRNGKey(0), 20000, 3)
    counts = np.bincount(np.asarray(w["t"][:, 0]), minlength=8)
    assert counts[6:].sum() == 0  # a 3-window cannot start at the two newest rows
    freq = counts[:6] / counts.sum()
    np.testing.assert_allclose(freq, 1 / 6, atol=0.02)


def test_packed_rows_round_trip_every_field_exactly():
    """Rows are stored bit-cast into one uint32 array: every dtype comes back bit for bit."""
    rng = np.random.default_rng(0)
    n = 3

    def row(t):
        return {"obs": jnp.asarray(rng.normal(size=(n, 2, 3)), jnp.float32).at[0, 0, 0].set(jnp.nan),
                "action": jnp.asarray(rng.integers(-5, 5, size=n), jnp.int32),
                "key": jnp.asarray(rng.integers(0, 2**32, size=(n, 2), dtype=np.uint64), jnp.uint32),
                "snapshot": ({"t": jnp.full(n, -t, jnp.int32)}, jnp.asarray(rng.random(n) < 0.5))}

    rows = [row(t) for t in range(5)]
    buf = rb.init(rows[0], capacity=4)
    for r in rows:
        buf = rb.add(buf, r)
    stored = rb.fields(buf)
    expected = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *rows[4:], *rows[1:4])  # row 4 overwrote slot 0
    for got, want in zip(jax.tree_util.tree_leaves(stored), jax.tree_util.tree_leaves(expected)):
        assert got.dtype == want.dtype and got.shape == want.shape
        np.testing.assert_array_equal(np.asarray(got).view(np.uint8), np.asarray(want).view(np.uint8))
    one = rb.take(buf, jnp.int32(2), jnp.int32(1))
    assert int(one["action"]) == int(rows[2]["action"][1])
    assert bool(one["snapshot"][1]) == bool(rows[2]["snapshot"][1][1])


def test_unsupported_field_dtype_is_refused():
    with pytest.raises(TypeError, match="float16"):
        rb.init({"obs": jnp.zeros((1, 2), jnp.float16)}, 4)


def test_eight_byte_fields_round_trip_under_x64():
    with jax.enable_x64(True):
        row = {"obs": jnp.asarray([[1.0 + 2.0**-40, -3.5]], jnp.float64), "t": jnp.asarray([2**40], jnp.int64),
               "flag": jnp.asarray([True])}
        buf = rb.add(rb.init(row, 2), row)
        got = rb.take(buf, 0)
        for k in row:
            assert got[k].dtype == row[k].dtype
            np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(row[k]))
