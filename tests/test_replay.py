"""The replay ring buffer: order, wrap-around, and Retrace windows that never cross the head."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings, strategies as st

from dimreturn import replay as rb


def filled(capacity, num_envs, writes):
    """A buffer after ``writes`` vectorised steps; each row stores (time written, env index)."""
    buf = rb.init({"t": jnp.zeros(num_envs, jnp.int32), "env": jnp.zeros(num_envs, jnp.int32)}, capacity)
    for t in range(writes):
        buf = rb.add(buf, {"t": jnp.full(num_envs, t, jnp.int32), "env": jnp.arange(num_envs, dtype=jnp.int32)})
    return buf


def test_add_wraps_and_keeps_newest():
    buf = filled(capacity=4, num_envs=2, writes=6)
    assert int(buf.size) == 4 and int(buf.head) == 2
    np.testing.assert_array_equal(np.sort(np.asarray(buf.data["t"][:, 0])), [2, 3, 4, 5])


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
