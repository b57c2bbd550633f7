"""Appendix A of the paper, checked on live data: on-policy Retrace is the H-step target.

``appendix:retrace_to_maxent`` shows that with ``mu = pi`` and ``lambda = 1`` every trace
``c_t`` is 1 and the Retrace target (``eq:n_step_retrace``) reduces to the H-step value
expansion (``eq:n_step_q``). The unit tests check the identity on random numbers; this module
checks it on the real thing: windows of ``H + 1`` consecutive transitions sampled from a replay
buffer (:mod:`dimreturn.rl.replay`) that a SAC agent filled by acting in the simulator, with the
agent's own critic, policy and temperature, through the library's own estimators
(:func:`~dimreturn.rl.estimators.retrace_target`, :func:`~dimreturn.rl.estimators.expansion_target`).

Single-sample form: the identity is exact sample by sample when ``V(s_t)`` for ``t = 1..H`` is
evaluated at the replayed (policy-sampled) action, ``V(s_t) = Q(s_t, a_t) - alpha log pi(a_t|s_t)``
(the last step of the appendix's derivation, before taking expectations). The bootstrap
``V(s_{H+1})`` is one fresh policy sample, shared by both targets.

As a contrast, the same is done on data of the warm-up's uniform behaviour policy
(``mu != pi``): the truncated traces fall below 1 and Retrace departs from the uncorrected
H-step return, which is what the correction is for.

Windows with a time-limit truncation before their last step are left out: there Retrace cuts
the trace and bootstraps early (a shorter target), which the H-step return of one episode does
not describe. Terminations inside a window are kept: both estimators mask them alike.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from dimreturn.rl import replay as rb
from dimreturn.config import Config
from dimreturn.rl.estimators import expansion_target, retrace_target
from dimreturn.rl.networks import Normalizer, tanh_log_prob

#: Behaviour policies of the two data sets.
ON_POLICY, UNIFORM = "on-policy (mu = pi)", "off-policy (uniform warm-up mu)"


def _collect(train, agent_state, norm, key, num_envs: int, steps: int, on_policy: bool) -> rb.Replay:
    """``steps`` vectorised env steps of ``num_envs`` envs into a fresh replay, acting with the
    agent's policy (``on_policy``) or the uniform warm-up policy: the training loop's own
    collection step (:meth:`~dimreturn.rl.train.Train.env_step`), which resets finished episodes."""
    from dimreturn.rl.train import RunnerState

    env, agent = train.env, train.agent

    def behaviour(obs, k):
        policy_action, policy_extras = agent.act(agent_state, norm, obs, k, jnp.int32(0))
        uniform_action, uniform_extras = agent.random_act(k)
        pick = lambda a, b: jnp.where(on_policy, a, b)  # noqa: E731  (one program for both)
        return pick(policy_action, uniform_action), jax.tree_util.tree_map(pick, policy_extras, uniform_extras)

    def body(rs, k):
        k_act, k_reset = jax.random.split(k)
        action, extras = jax.vmap(behaviour)(rs.env_state.obs, jax.random.split(k_act, num_envs))
        rs, _, _, _ = train.env_step(rs, action, extras, k_reset)
        return rs, None

    k_reset, k_example, k_steps = jax.random.split(key, 3)
    state = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))
    # The agent acts with ``norm`` held fixed; the loop's normaliser (rs.norm) is not read.
    rs = RunnerState(agent=agent_state, model=None, model_opt=None, norm=norm,
                     replay=train.empty_replay(state, k_example, steps), env_state=state,
                     ep_return=jnp.zeros(num_envs), key=k_steps, step=jnp.int32(0), reason=jnp.int32(0),
                     terminated_at=jnp.int32(-1))
    rs, _ = jax.lax.scan(body, rs, jax.random.split(k_steps, steps))
    return rs.replay


def _targets(agent, agent_state, norm, windows, key, gamma: float, lam: float):
    """Per window: (Retrace, H-step return, product of the truncated traces c_H, any termination,
    truncated before the last step). ``windows`` are ``[B, H+1, ...]``."""
    params = agent_state.params
    H = windows["reward"].shape[1] - 1
    nobs = norm(windows["obs"][:, 1:])  # s_1..s_H
    q = agent.target_q(agent_state, norm, windows["obs"][:, 1:], windows["action"][:, 1:])
    mean, std = agent.dist(params.policy, nobs)
    log_pi = tanh_log_prob(mean, std, windows["raw_action"][:, 1:])
    traces = jnp.exp(jnp.minimum(0.0, log_pi - windows["log_prob"][:, 1:]))
    alpha = agent.alpha(params)
    v_replayed = q - alpha * log_pi  # V(s_t) at the replayed action, t = 1..H
    v_last = agent.target_value(agent_state, norm, windows["next_obs"][:, H], key)  # V(s_{H+1})
    values = jnp.concatenate([v_replayed, v_last[:, None]], axis=1)
    term, trunc = windows["terminated"], windows["truncated"]
    retrace = jax.vmap(retrace_target, (0, 0, 0, 0, 0, 0, None, None))(
        windows["reward"], q, values, traces, term, trunc, gamma, lam)
    # eq:n_step_q over the window: the replayed first transition, then its H replayed steps.
    n_step = jax.vmap(expansion_target, (0, 0, 0, 0, 0, None, 0))(
        windows["reward"][:, 0], term[:, 0], windows["reward"][:, 1:], term[:, 1:], v_last, gamma, -alpha * log_pi)
    return retrace, n_step, jnp.prod(traces, axis=1), term.any(axis=1), trunc[:, :H].any(axis=1)


def on_policy_identity(config: Config, horizons: Sequence[int] = (1, 3, 10, 30), *, windows: int = 512,
                       num_envs: int = 8, steps: int = 256, seed: int = 0) -> pd.DataFrame:
    """Retrace and the H-step target on replayed windows of live data, per window.

    ``config`` names the env and agent (SAC or DDPG; its discount and Retrace lambda are used);
    the agent is freshly initialised, its observation normaliser held fixed, so ``pi`` is the
    same policy at collection and at evaluation. For each data set (:data:`ON_POLICY`,
    :data:`UNIFORM`) ``steps`` env steps of ``num_envs`` envs are collected once and
    ``windows`` windows of ``H + 1`` transitions sampled per H.

    Columns: data, horizon, retrace, n_step, abs_diff, trace_product (``c_H``), terminated
    (the window holds a termination). Windows truncated before their last step are dropped.
    """
    import contextlib
    import io

    from dimreturn.rl.train import Train

    if config.discrete:
        raise ValueError("the appendix-A check uses a continuous agent (SAC or DDPG)")
    if max(horizons) + 1 > steps:
        raise ValueError(f"steps = {steps} is too short for windows of H + 1 = {max(horizons) + 1}")
    with contextlib.redirect_stdout(io.StringIO()):  # importing brax prints 'Failed to import warp'
        train = Train(config)
    key = jax.random.PRNGKey(seed)
    k_init, k_data, k_windows = jax.random.split(key, 3)
    agent_state = train.agent.init(k_init, train.env.obs_shape)
    norm = Normalizer.create(train.env.obs_shape)
    collect = jax.jit(lambda k, on: _collect(train, agent_state, norm, k, num_envs, steps, on))
    lam = config.continuous.retrace_lambda
    targets = jax.jit(lambda w, k: _targets(train.agent, agent_state, norm, w, k, config.gamma, lam))
    frames = []
    for i, (name, on) in enumerate(((ON_POLICY, True), (UNIFORM, False))):
        replay = collect(jax.random.fold_in(k_data, i), jnp.asarray(on))
        for h in horizons:
            k_sample, k_value = jax.random.split(jax.random.fold_in(k_windows, 100 * i + h))
            w = rb.sample_windows(replay, k_sample, windows, h + 1)
            out = targets(w, k_value)
            retrace, n_step, trace, term, cut = (np.asarray(x) for x in out)
            keep = ~cut
            if not keep.any():
                raise ValueError(f"every window of H + 1 = {h + 1} steps crosses a time limit: episodes of "
                                 f"{train.env.episode_steps} agent steps are too short (use a longer episode_length)")
            frames.append(pd.DataFrame(dict(data=name, horizon=h, retrace=retrace[keep], n_step=n_step[keep],
                                            abs_diff=np.abs(retrace - n_step)[keep], trace_product=trace[keep],
                                            terminated=term[keep])))
    return pd.concat(frames, ignore_index=True)


def summary(table: pd.DataFrame) -> pd.DataFrame:
    """Per data set and H: windows, windows with a termination, mean trace product c_H, mean of
    both targets, the largest |Retrace - H-step| and that difference relative to the targets' scale."""
    def one(d: pd.DataFrame) -> pd.Series:
        scale = max(float(np.abs(d["n_step"]).max()), 1e-12)
        return pd.Series(dict(windows=len(d), with_termination=int(d["terminated"].sum()),
                              mean_trace_product=d["trace_product"].mean(), mean_retrace=d["retrace"].mean(),
                              mean_n_step=d["n_step"].mean(), max_abs_diff=d["abs_diff"].max(),
                              max_rel_diff=d["abs_diff"].max() / scale))

    rows = [dict(data=k[0], horizon=k[1], **one(d)) for k, d in table.groupby(["data", "horizon"], sort=False)]
    out = pd.DataFrame(rows)
    out["windows"] = out["windows"].astype(int)
    out["with_termination"] = out["with_termination"].astype(int)
    return out
