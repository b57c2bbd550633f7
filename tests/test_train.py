"""The training loop's env handling against the env stepped by hand: evaluation returns whole
episodes, finished training episodes restart from a fresh reset, and a one-seed program (which
runs without the seed vmap) matches the vmapped one."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dimreturn.config import Config
from dimreturn.rl.train import Train
from toy import LinearEnv


def _train(limit: float, num_envs: int = 1, **overrides) -> Train:
    # DDPG evaluates with its deterministic policy, so the episodes below depend on the start
    # states alone. The toy env terminates when |s_0| > limit and truncates after 12 steps.
    cfg = Config("inverted_pendulum", agent="ddpg", budget="smoke", num_envs=num_envs, **overrides)
    return Train(cfg, env=LinearEnv(limit=limit, episode_steps=12))


def _episode_return(tr: Train, rs, state) -> tuple[float, int]:
    """Step one env by hand with the evaluation policy until its episode ends."""
    total, steps = 0.0, 0
    while True:
        action = tr.agent.eval_act(rs.agent, rs.norm, state.obs, jax.random.PRNGKey(0))
        state = tr.env.step(state, action)
        total, steps = total + float(state.reward), steps + 1
        if bool(state.terminated) or bool(state.truncated):
            return total, steps


def test_evaluation_is_the_mean_return_of_whole_episodes():
    tr = _train(limit=0.45, eval_envs=6)
    rs = tr.init(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(7)
    got = float(jax.jit(tr.evaluate)(rs, key))
    k_reset, _ = jax.random.split(key)
    starts = [tr.env.reset(k) for k in jax.random.split(k_reset, 6)]
    episodes = [_episode_return(tr, rs, s) for s in starts]
    lengths = {n for _, n in episodes}
    # Some episodes terminate early, some reach the time limit: the loop must keep the finished
    # ones put while the others go on, and stop once all have ended.
    assert min(lengths) < 12 and max(lengths) == 12, lengths
    assert got == pytest.approx(np.mean([r for r, _ in episodes]), rel=1e-5)


@pytest.mark.parametrize("seed_vmap", [False, True])
def test_finished_training_episodes_restart_from_a_fresh_reset(seed_vmap):
    tr = _train(limit=np.inf, num_envs=2)
    n, env = 2, tr.env
    rs = tr.init(jax.random.PRNGKey(0))
    action = jnp.full((n, env.action_size), 0.3)
    extras = jax.vmap(tr.agent.random_act)(jax.random.split(jax.random.PRNGKey(1), n))[1]
    key = jax.random.PRNGKey(2)
    step = lambda r: tr.env_step(r, action, extras, key)[0].env_state  # noqa: E731
    if seed_vmap:  # the cond on "any episode ended" becomes a select under vmap
        step = lambda r, f=step: jax.tree_util.tree_map(lambda x: x[0], jax.vmap(f)(  # noqa: E731
            jax.tree_util.tree_map(lambda x: x[None], r)))
    step = jax.jit(step)

    def by_hand(state, ends):
        nxt = jax.vmap(env.step)(state, action)
        fresh = jax.vmap(env.reset)(jax.random.split(key, n))
        return [jax.tree_util.tree_map(lambda f, x: (f if end else x)[i], fresh, nxt) for i, end in enumerate(ends)]

    # No episode ends: both envs simply step. Env 0 one step before its time limit: it restarts.
    for t0, ends in (((0, 3), (False, False)), ((11, 3), (True, False))):
        state = rs.env_state.replace(t=jnp.asarray(t0, jnp.int32))
        got = step(rs.replace(env_state=state))
        for i, want in enumerate(by_hand(state, ends)):
            for a, b in zip(jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x: x[i], got)),
                            jax.tree_util.tree_leaves(want)):
                np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)  # jit vs eager rounding
        assert int(got.t[0]) == (0 if ends[0] else t0[0] + 1) and int(got.t[1]) == t0[1] + 1


def test_one_seed_program_matches_the_vmapped_one():
    tr = Train(Config("inverted_pendulum", agent="sac", budget="smoke", seeds=1), env=LinearEnv(episode_steps=12))
    assert tr.config.seeds == 1
    keys = tr.keys()
    options = tr.config.compiler_options
    direct = jax.jit(tr.start).lower(keys).compile(options)(keys)
    vmapped = jax.jit(jax.vmap(lambda k: tr.warmup(tr.init(k)))).lower(keys).compile(options)(keys)
    for a, b in zip(jax.tree_util.tree_leaves(direct), jax.tree_util.tree_leaves(vmapped)):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    rs1, m1 = jax.jit(tr.advance).lower(direct).compile(options)(direct)
    rs2, m2 = jax.jit(jax.vmap(tr.interval)).lower(vmapped).compile(options)(vmapped)
    assert set(m1) == set(m2)
    for k in m1:
        assert m1[k].shape == m2[k].shape == (1,), k
        np.testing.assert_allclose(m1[k], m2[k], rtol=1e-4, atol=1e-5, err_msg=k)


def test_xla_flags_are_options_xla_accepts_for_a_whole_process():
    # The command-line form the test session gives every program (tests/conftest.py): XLA aborts
    # a process whose XLA_FLAGS names an option it does not know or a value it cannot parse.
    import os
    import subprocess
    import sys

    from dimreturn.compile_cache import LIGHTLY_OPTIMIZED, UNOPTIMIZED, WITHOUT_FUSION_EMITTERS, xla_flags

    assert xla_flags(UNOPTIMIZED, WITHOUT_FUSION_EMITTERS) == [
        "--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false"]

    def run(flags):
        env = {**os.environ, "XLA_FLAGS": " ".join(flags), "JAX_PLATFORMS": "cpu"}
        code = "import jax, jax.numpy as jnp; print(float(jax.jit(lambda x: jnp.sin(x).sum())(jnp.ones(4))))"
        return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)

    ok = run(xla_flags(LIGHTLY_OPTIMIZED, WITHOUT_FUSION_EMITTERS))  # the other options a run gives its own
    assert ok.returncode == 0, ok.stderr
    assert abs(float(ok.stdout.split()[-1]) - 4 * np.sin(1.0)) < 1e-5
    assert run(xla_flags({"xla_cpu_use_fusion_emiters": False})).returncode != 0  # misspelt: refused


@pytest.mark.parametrize("budget", ["smoke", "quick", "paper"])
def test_only_smoke_compiles_unoptimised_and_not_backprop_through_the_simulator(budget):
    from dimreturn.compile_cache import LIGHTLY_OPTIMIZED, UNOPTIMIZED, WITHOUT_FUSION_EMITTERS

    def options(**kw):
        return Config("inverted_pendulum", agent="sac", horizon=3, budget=budget, **kw).compiler_options

    smoke = budget == "smoke"
    for kw in (dict(expansion="critic", model="oracle"), dict(expansion="critic", model="ensemble"),
               dict(expansion="actor", model="ensemble"), dict(expansion="retrace")):
        assert options(**kw) == ({**UNOPTIMIZED, **WITHOUT_FUSION_EMITTERS} if smoke else {}), kw
    # Actor expansion through the oracle differentiates the simulator: optimised at every budget
    # (at smoke, the first level).
    assert options(expansion="actor", model="oracle") == ({**LIGHTLY_OPTIMIZED, **WITHOUT_FUSION_EMITTERS} if smoke else {})
