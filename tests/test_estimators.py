"""The paper's estimators against hand-computed cases and the appendix-A identity."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from dimreturn.rl.estimators import alive_mask, expansion_target, n_step_return, retrace_target

F, T = False, True


def nstep(r, e, d, boot, gamma):
    return float(n_step_return(jnp.array(r, jnp.float32), jnp.array(e, jnp.float32), jnp.array(d),
                               jnp.float32(boot), gamma))


def retrace(r, q, v, c, d, tr, gamma, lam=1.0):
    f = lambda x: jnp.array(x, jnp.float32)  # noqa: E731
    return float(retrace_target(f(r), f(q), f(v), f(c), jnp.array(d), jnp.array(tr), gamma, lam))


def test_alive_mask():
    np.testing.assert_array_equal(alive_mask(jnp.array([F, T, F])), [T, T, F, F])
    np.testing.assert_array_equal(alive_mask(jnp.array([F, F, F])), [T, T, T, T])
    np.testing.assert_array_equal(alive_mask(jnp.array([T, F, T])), [T, F, F, F])


def test_n_step_three_steps_by_hand():
    # 1 + 0.9 (2 + 0.5) + 0.81 (3 + 0.25) + 0.729 * 10
    assert nstep([1, 2, 3], [0, 0.5, 0.25], [F, F, F], 10.0, 0.9) == pytest.approx(13.1725, rel=1e-6)


def test_n_step_termination_counts_terminal_reward_and_nothing_after():
    # s_2 terminal: r_1 counts (with its entropy), r_2, e_2 and the bootstrap do not.
    assert nstep([1, 2, 3], [0, 0.5, 0.25], [F, T, F], 10.0, 0.9) == pytest.approx(1 + 0.9 * 2.5, rel=1e-6)
    # s_1 terminal: only the replayed reward.
    assert nstep([1, 2, 3], [0, 0.5, 0.25], [T, F, F], 10.0, 0.9) == pytest.approx(1.0)


def test_n_step_nan_past_termination_never_leaks():
    out = nstep([1, 2, np.nan], [0, 0.5, np.nan], [F, T, F], np.nan, 0.9)
    assert out == pytest.approx(3.25)


def test_n_step_h0_is_the_sac_target():
    # H = 0: r + gamma * V(s'), V(s') = Q(s', a') - alpha log pi(a'|s')
    assert nstep([1.5], [0.0], [F], 4.0, 0.99) == pytest.approx(1.5 + 0.99 * 4.0)
    assert nstep([1.5], [0.0], [T], 4.0, 0.99) == pytest.approx(1.5)


# Retrace, H = 2: rewards r_0..r_2, Q(s_1,a_1), Q(s_2,a_2), V(s_1..s_3), traces of a_1, a_2.
R, Q, V, C = [1, 2, 3], [5, 6], [4, 5, 7], [0.5, 0.8]


def test_retrace_two_steps_by_hand():
    # c = (1, 0.5, 0.4): 1 + .9 (.5*2 + 4 - .5*5) + .81 (.4*3 + .5*5 - .4*6) + .729 * .4 * 7
    expected = 1 + 0.9 * 2.5 + 0.81 * 1.3 + 0.729 * 0.4 * 7
    assert retrace(R, Q, V, C, [F, F, F], [F, F, F], 0.9) == pytest.approx(expected, rel=1e-6)


def test_retrace_truncation_cuts_trace_but_bootstraps_real_next_obs():
    # Time limit at step 1: c_2 = 0, but V(s_2) (the real final observation) is kept.
    expected = 1 + 0.9 * 2.5 + 0.81 * 0.5 * 5
    assert retrace(R, Q, V, C, [F, F, F], [F, T, F], 0.9) == pytest.approx(expected, rel=1e-6)
    # Time limit at step 0: the one-step target with the real next observation.
    assert retrace(R, Q, V, C, [F, F, F], [T, F, F], 0.9) == pytest.approx(1 + 0.9 * 4)


def test_retrace_termination_drops_bootstrap():
    assert retrace(R, Q, V, C, [F, T, F], [F, F, F], 0.9) == pytest.approx(1 + 0.9 * 2.5, rel=1e-6)
    assert retrace(R, Q, V, C, [T, F, F], [F, F, F], 0.9) == pytest.approx(1.0)
    # NaNs in the next episode's data never leak.
    assert retrace([1, 2, np.nan], [5, np.nan], [4, np.nan, np.nan], [0.5, np.nan],
                   [F, T, F], [F, F, F], 0.9) == pytest.approx(1 + 0.9 * 2.5, rel=1e-6)


def test_retrace_lambda_scales_traces():
    a = retrace(R, Q, V, C, [F] * 3, [F] * 3, 0.9, lam=0.5)
    b = retrace(R, Q, V, [0.25, 0.4], [F] * 3, [F] * 3, 0.9, lam=1.0)
    assert a == pytest.approx(b, rel=1e-6)


def test_retrace_zero_horizon_is_one_step_target():
    assert retrace([2.0], [], [3.0], [], [F], [F], 0.5) == pytest.approx(2 + 0.5 * 3)


@settings(max_examples=60, deadline=None)
@given(H=st.integers(1, 12), seed=st.integers(0, 2**31 - 1), gamma=st.floats(0.0, 0.999),
       alpha=st.floats(0.0, 2.0), p_term=st.sampled_from([0.0, 0.1, 0.3]))
def test_on_policy_retrace_equals_n_step_target(H, seed, gamma, alpha, p_term):
    """Appendix A: with mu = pi and lambda = 1 (all traces 1), Retrace is the H-step target.

    On-policy single-sample values V(s_t) = Q(s_t, a_t) - alpha log pi(a_t|s_t), with a_t the
    replayed (= policy-sampled) action; the bootstrap V(s_{H+1}) is arbitrary.
    """
    rng = np.random.default_rng(seed)
    r = rng.normal(size=H + 1).astype(np.float32)
    q = rng.normal(size=H).astype(np.float32)
    logp = rng.normal(size=H).astype(np.float32)
    v_last = np.float32(rng.normal())
    term = rng.random(H + 1) < p_term
    v = np.concatenate([q - alpha * logp, [v_last]]).astype(np.float32)
    rt = retrace_target(jnp.array(r), jnp.array(q), jnp.array(v), jnp.ones(H), jnp.array(term),
                        jnp.zeros(H + 1, bool), gamma, 1.0)
    ent = np.concatenate([[0.0], -alpha * logp]).astype(np.float32)
    ns = n_step_return(jnp.array(r), jnp.array(ent), jnp.array(term), jnp.float32(v_last), gamma)
    np.testing.assert_allclose(float(rt), float(ns), rtol=2e-5, atol=2e-5)


def _f32(*x):
    return jnp.asarray(x, jnp.float32)


def _b(*x):
    return jnp.asarray(x, bool)


_G = 0.9


def test_expansion_target_by_hand():
    v_last = _f32(0.5, 3.0, -1.0).max()  # DQN's bootstrap max_a Q'(s_{H+1}, a) = 3
    empty, none = jnp.zeros((0,)), jnp.zeros((0,), bool)
    # H = 0 is the DQN target r + gamma max_a Q'(s', a); a terminal s' bootstraps nothing.
    assert float(expansion_target(_f32(1.0)[0], _b(False)[0], empty, none, v_last, _G)) == pytest.approx(1 + _G * 3)
    assert float(expansion_target(_f32(1.0)[0], _b(True)[0], empty, none, v_last, _G)) == pytest.approx(1.0)
    # H = 3, no termination.
    y = expansion_target(_f32(1.0)[0], _b(False)[0], _f32(0.0, 2.0, 1.0), _b(False, False, False), v_last, _G)
    assert float(y) == pytest.approx(1 + _G**2 * 2 + _G**3 * 1 + _G**4 * 3)
    # With entropy bonuses of the model steps (SAC): they count from step 1 on, never for a_0.
    y = expansion_target(_f32(1.0)[0], _b(False)[0], _f32(0.0, 2.0, 1.0), _b(False, False, False), v_last, _G,
                         _f32(0.5, 0.25, 0.125))
    assert float(y) == pytest.approx(1 + _G * 0.5 + _G**2 * 2.25 + _G**3 * 1.125 + _G**4 * 3)
    # Termination at the second model step: its reward counts, nothing after it (junk and a NaN
    # bootstrap, as a simulator run on past its end could give, never reach the target).
    y = expansion_target(_f32(1.0)[0], _b(False)[0], _f32(0.0, 2.0, 100.0), _b(False, True, True),
                         _f32(float('nan'), 0.0, 0.0).max(), _G)
    assert float(y) == pytest.approx(1 + _G**2 * 2)
