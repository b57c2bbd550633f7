"""One compiled program per config: warm-up, collection, replay, updates, evaluation.

:class:`Train` builds everything static (env, model, agent) once per config; its programs are
pure functions of one PRNG key per seed, with all seeds ``vmap``-ped into the same program:
``start`` (init and warm-up) and ``advance`` (one log interval, a ``lax.scan`` over env steps
and updates). The host sees the carry once per interval (progress bar, early stop when every
seed diverged), never per step; at some interval boundaries it saves it, so that a killed run
resumes (:mod:`dimreturn.rl.checkpoint`).

Per interval and seed: ``steps_per_interval`` vectorised env steps, each followed by
``num_envs * updates_per_step`` gradient updates (one per collected transition), then an
evaluation. A seed whose loss or gradient becomes non-finite is recorded as terminated at that
step, and at the end of that log interval its agent is put back to where it stood at the
interval's start, where it stays (:meth:`Train.interval`); the other seeds run on.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from flax import struct

from dimreturn.rl import contracts, replay as rb, target_analysis
from dimreturn import envs
from dimreturn.rl.checkpoint import Checkpoint
from dimreturn.config import Config
from dimreturn.rl.contracts import SNAPSHOT_FIELDS, Agent, AgentFactory, DynamicsModel, ModelFactory, Schedule
from dimreturn.rl.contracts import schedule  # noqa: F401  (the loop's schedule, also imported from here)
from dimreturn.rl.factories import make_agent, make_model
from dimreturn.envs.base import Env, EnvState, tree_where
from dimreturn.rl.models import Oracle
from dimreturn.rl.networks import Normalizer
from dimreturn.rl.probes import CheckpointProbes
from dimreturn.rl.records import CONTINUOUS_METRICS, DIVERGENCE_REASONS, DQN_METRICS, RunResult, SeedFate
from dimreturn.rl.train_utils import all_finite

#: Name of the vmapped seed axis (``jax.lax.axis_index(SEED_AXIS)`` is the seed's position).
SEED_AXIS = "seed"

# Reason codes stored in the carry (0 = alive).
_REASON = dict(enumerate(DIVERGENCE_REASONS, 1))


@struct.dataclass
class RunnerState:
    agent: Any  # the agent's state
    model: Any  # the dynamics model's parameters (None for the oracle and for no model)
    model_opt: Any  # their optimiser state
    norm: Normalizer
    replay: rb.Replay
    env_state: EnvState  # [num_envs]
    ep_return: jax.Array  # [num_envs] return of the running training episodes
    key: jax.Array
    step: jax.Array  # int32 transitions collected
    reason: jax.Array  # int32, 0 while alive
    terminated_at: jax.Array  # int32 step of the first non-finite update, -1 while alive
    probe: Any = None  # the probes' state (dimreturn.rl.probes.ProbeState), None without probes


class Train:
    """The compiled training program of one config (all its seeds).

    Everything static is given to or built by the constructor and stays as built: ``env``
    (default the config's), ``schedule`` (default :func:`~dimreturn.rl.contracts.schedule` of the
    config), the model that ``make_model(config, env, schedule)`` builds and the agent that
    ``make_agent(config, env, model)`` builds (defaults: those the config names,
    :func:`dimreturn.rl.factories.make_model` and :func:`~dimreturn.rl.factories.make_agent`). An
    attribute set after construction raises: the compiled programs, the agent's jitted update
    and the agent's own reference to the model would no longer agree with it.
    """

    def __init__(self, config: Config, env: Env | None = None, schedule: Schedule | None = None,
                 make_model: ModelFactory = make_model, make_agent: AgentFactory = make_agent):
        self.config = config
        self.env = env or envs.make(config.env, action_repeat=config.action_repeat,
                                    episode_length=config.episode_length)
        self.schedule: Schedule = contracts.schedule(config) if schedule is None else schedule
        self.model: DynamicsModel = make_model(config, self.env, self.schedule)
        self.agent: Agent = make_agent(config, self.env, self.model)
        # The agent's update jitted, so that the trace is cached: the metric template and the
        # update loop share one trace of the update (XLA inlines the call).
        self._agent_update = jax.jit(self.agent.update)
        self.capacity = max(1, config.max_replay // config.num_envs)
        # The Q3 analysis restarts the simulator whatever the run's own model is.
        self.oracle = Oracle.for_run(config, self.env, self.schedule) if config.target_analysis else None
        self.probes = None
        if config.probes is not None:
            self.probes = CheckpointProbes(config, self.env, self.schedule)
        self._built = True

    def __setattr__(self, name: str, value: Any) -> None:
        if getattr(self, "_built", False):
            raise AttributeError(f"Train.{name} is fixed at construction: give it to Train(...) instead")
        object.__setattr__(self, name, value)

    # ----- pieces of one seed ---------------------------------------------------------------
    @property
    def replay_fields(self) -> dict[str, bool]:
        """The snapshots a replay row keeps (:data:`~dimreturn.rl.contracts.SNAPSHOT_FIELDS`): those
        that the agent's targets or the model's metrics ask for, and the snapshot of ``s`` that
        the Q3 analysis restarts the simulator from (the probes keep theirs apart:
        :class:`dimreturn.rl.probes.ProbeState`)."""
        q3 = self.config.target_analysis is not None
        return {name: bool(self.agent.replay_fields.get(name, False) or self.model.replay_fields.get(name, False)
                           or (q3 and name == "snapshot")) for name in SNAPSHOT_FIELDS}

    def row(self, state: EnvState, action, extras, nxt: EnvState) -> dict:
        """The replay row of one vectorised env step ``state -> nxt``: the transition, the agent's
        ``extras`` of the action, and the snapshots of :attr:`replay_fields`."""
        row = dict(obs=state.obs, action=action, reward=nxt.reward, next_obs=nxt.obs,
                   terminated=nxt.terminated, truncated=nxt.truncated, **extras)
        fields = self.replay_fields
        if fields["snapshot"]:
            row["snapshot"] = jax.vmap(self.env.snapshot)(state)
        if fields["next_snapshot"]:
            row["next_snapshot"] = jax.vmap(self.env.snapshot)(nxt)
        return row

    def empty_replay(self, env_state: EnvState, key: jax.Array, capacity: int) -> rb.Replay:
        """An empty replay of ``capacity`` rows laid out as :meth:`row`, from shapes alone (no
        second copy of the simulator to compile); ``env_state``: the envs ``[num_envs]``."""
        n = env_state.obs.shape[0]

        def row_of(state, k):
            action, extras = jax.vmap(self.agent.random_act)(jax.random.split(k, n))
            return self.row(state, action, extras, jax.vmap(self.env.step)(state, action))

        shapes = jax.eval_shape(row_of, env_state, key)
        return rb.init(jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes), capacity)

    def env_step(self, rs: RunnerState, action, extras, key) -> tuple[RunnerState, dict, jax.Array, jax.Array]:
        """Step all envs, store the replay row, reset finished episodes (the collection step of
        training and of the appendix-A check); ``key``: the resets'. Returns the new state, the
        row, the summed return of the episodes that ended and how many ended."""
        n = rs.ep_return.shape[0]
        nxt = jax.vmap(self.env.step)(rs.env_state, action)
        row = self.row(rs.env_state, action, extras, nxt)
        done = nxt.terminated | nxt.truncated
        # A fresh start for every env whose episode ended. Most steps end none: then the resets
        # are skipped (a real branch for one seed; under the seed vmap both sides run).
        fresh = jax.lax.cond(done.any(), lambda k: jax.vmap(self.env.reset)(jax.random.split(k, n)),
                             lambda k: nxt, key)
        env_state = jax.vmap(tree_where)(done, fresh, nxt)
        ep_return = rs.ep_return + nxt.reward
        finished = jnp.where(done, ep_return, 0.0)
        rs = rs.replace(env_state=env_state, ep_return=jnp.where(done, 0.0, ep_return),
                        replay=rb.add(rs.replay, row), norm=rs.norm.update(row["obs"]),
                        step=rs.step + n)
        return rs, row, finished.sum(), done.sum()

    def init(self, key: jax.Array) -> RunnerState:
        seed_key = key
        k_agent, k_env, k_row, key = jax.random.split(key, 4)
        n = self.config.num_envs
        env_state = jax.vmap(self.env.reset)(jax.random.split(k_env, n))
        # The probes fold their own stream out of the seed's key: the loop's keys stay as they are.
        probe = None if self.probes is None else self.probes.init(
            seed_key, jax.vmap(self.env.snapshot)(env_state), self.capacity, self.env.obs_shape, self.env.action_size)
        agent = self.agent.init(k_agent, self.env.obs_shape)
        # The model's key is the third of a three-way split of the agent's: where the continuous
        # agents drew it while the model's parameters were part of their state (every record's
        # initial model follows from it).
        model, model_opt = self.model.init(jax.random.split(k_agent, 3)[2], self.env.obs_shape,
                                           self.env.action_size)
        return RunnerState(
            agent=agent, model=model, model_opt=model_opt, norm=Normalizer.create(self.env.obs_shape),
            replay=self.empty_replay(env_state, k_row, self.capacity), env_state=env_state,
            ep_return=jnp.zeros(n), key=key, step=jnp.int32(0),
            reason=jnp.int32(0), terminated_at=jnp.int32(-1), probe=probe)

    def warmup(self, rs: RunnerState) -> RunnerState:
        """``min_replay`` transitions with the uniform policy; the learned model pre-trains on them."""
        n = self.config.num_envs

        def body(rs, _):
            key, k_act, k_reset = jax.random.split(rs.key, 3)
            action, extras = jax.vmap(self.agent.random_act)(jax.random.split(k_act, n))
            probed = self._probed_snapshot(rs)
            rs, _, _, _ = self.env_step(rs.replace(key=key), action, extras, k_reset)
            return rs, probed

        probe, rs = rs.probe, rs.replace(probe=None)
        rs, probed = jax.lax.scan(body, rs, None, length=self.schedule.warmup_steps)
        rs = rs.replace(probe=self._record_probed(probe, probed))
        if self._draws_model_keys:
            key, k = jax.random.split(rs.key)
            model, model_opt = self.model.pretrain(rs.model, rs.model_opt, rs.norm, rs.replay, k)
            rs = rs.replace(model=model, model_opt=model_opt, key=key)
        return rs

    def _probed_snapshot(self, rs: RunnerState) -> Any:
        """The snapshots of the envs ``[num_envs]`` before a collection step, for the probes
        (None without): a scan's output, never its carry (see :mod:`dimreturn.rl.probes`)."""
        return None if self.probes is None else jax.vmap(self.env.snapshot)(rs.env_state)

    def _record_probed(self, probe: Any, snapshots: Any) -> Any:
        """The probes' state with a scan's :meth:`_probed_snapshot` outputs ``[steps, ...]`` kept."""
        return None if self.probes is None else self.probes.record(probe, snapshots)

    @property
    def _draws_model_keys(self) -> bool:
        """Whether the loop draws keys for the model's pretraining and interval metrics
        (:attr:`dimreturn.rl.contracts.Agent.draws_model_keys`; always for a learned model)."""
        return self.model.learned or self.agent.draws_model_keys

    def update(self, rs: RunnerState, key: jax.Array):
        """One gradient update with divergence detection: a non-finite seed is recorded.

        Detection reads the losses and the gradient statistics (mean, mean |g| and std over all
        parameters of each network), scalars the update computes anyway. That covers the
        parameters too: the new parameters are the old ones plus an optimiser step, which is
        finite when the gradient is — and the gradient's std overflows to inf (|g| > ~1e19)
        long before an Adam step could overflow a parameter; the temperature's gradient is its
        loss. Checking every leaf of the new state instead is measurably slower on a CPU
        (``benchmarks/interleaved.py`` times such variants side by side).

        The update is applied whatever it holds: a diverged seed is put back once per interval
        (:meth:`interval`), not frozen here. Choosing between the new and the old agent state at
        every update (``tree_where``) keeps both alive in the loop, so XLA copies the carried
        weights at each update.
        """
        new, metrics = self._agent_update(rs.agent, rs.model, rs.norm, rs.replay, key, rs.step)
        loss_ok = all_finite([v for k, v in metrics.items() if k.endswith("_loss")])
        grad_ok = all_finite([v for k, v in metrics.items() if "_grad_" in k])
        reason = jnp.where(~loss_ok, 1, jnp.where(~grad_ok, 2, 0))
        alive = rs.reason == 0
        fail = alive & (reason > 0)
        keep = alive & (reason == 0)
        rs = rs.replace(agent=new, reason=jnp.where(fail, reason, rs.reason),
                        terminated_at=jnp.where(fail, rs.step, rs.terminated_at))
        return rs, metrics, keep

    def evaluate(self, rs: RunnerState, key: jax.Array) -> jax.Array:
        """Mean undiscounted return of ``eval_envs`` full episodes (stochastic SAC, mean DDPG)."""
        m = self.config.eval_envs
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(self.env.reset)(jax.random.split(k_reset, m))
        step_keys = jax.random.split(k_act, self.env.episode_steps)

        def body(carry):
            i, state, ret, done = carry
            keys = jax.random.split(step_keys[i], m)
            action = jax.vmap(lambda o, kk: self.agent.eval_act(rs.agent, rs.norm, o, kk))(state.obs, keys)
            nxt = jax.vmap(self.env.step)(state, action)
            ret = ret + jnp.where(done, 0.0, nxt.reward)
            nxt = jax.vmap(tree_where)(done, state, nxt)  # finished episodes stay put
            return i + 1, nxt, ret, done | nxt.terminated | nxt.truncated

        # Until every episode has ended (at the latest, the time limit): the steps after that
        # would add nothing.
        def running(carry):
            i, _, _, done = carry
            return (i < self.env.episode_steps) & ~done.all()

        _, _, ret, _ = jax.lax.while_loop(running, body, (jnp.int32(0), state, jnp.zeros(m), jnp.zeros(m, bool)))
        return ret.mean()

    def interval(self, rs: RunnerState) -> tuple[RunnerState, dict]:
        """One log interval of one seed: collect + update, then evaluate; metrics averaged.

        A seed that has diverged (in this interval or before) gets back, at the interval's end,
        the agent and model it had at its start: the agent of a diverged seed is the one from the start of
        the interval it diverged in, at every interval's end and in the final state (finite,
        whatever its updates produced after the divergence). Its metrics count only up to its
        last finite update, and its curves end at the divergence (:meth:`collect`).
        """
        n = self.config.num_envs
        sch = self.schedule
        at_start = (rs.agent, rs.model, rs.model_opt)

        def update_body(carry, k):
            rs, acc, count = carry
            rs, metrics, ok = self.update(rs, k)
            acc = jax.tree_util.tree_map(lambda a, x: a + jnp.where(ok, x, 0.0), acc, metrics)
            return (rs, acc, count + ok), None

        def step_body(carry, _):
            rs, acc, count, ret_sum, ep_count = carry
            key, k_act, k_reset, k_upd = jax.random.split(rs.key, 4)
            action, extras = jax.vmap(lambda o, kk: self.agent.act(rs.agent, rs.norm, o, kk, rs.step))(
                rs.env_state.obs, jax.random.split(k_act, n))
            probed = self._probed_snapshot(rs)
            rs, _, finished, done = self.env_step(rs.replace(key=key), action, extras, k_reset)
            if self.model.learned:
                k_upd, k_model = jax.random.split(k_upd)
                model, model_opt, _ = self.model.fit(rs.model, rs.model_opt, rs.norm, rs.replay, k_model, rs.step)
                rs = rs.replace(model=model, model_opt=model_opt)
            (rs, acc, count), _ = jax.lax.scan(update_body, (rs, acc, count),
                                               jax.random.split(k_upd, sch.updates_per_step))
            return (rs, acc, count, ret_sum + finished, ep_count + done), probed

        zero = jax.tree_util.tree_map(jnp.zeros_like, self._metric_template(rs))
        probe, rs = rs.probe, rs.replace(probe=None)
        init = (rs, zero, jnp.zeros(()), jnp.zeros(()), jnp.zeros(()))
        (rs, acc, count, ret_sum, ep_count), probed = jax.lax.scan(step_body, init, None,
                                                                   length=sch.steps_per_interval)
        rs = rs.replace(probe=self._record_probed(probe, probed))
        agent, model, model_opt = tree_where(rs.reason == 0, (rs.agent, rs.model, rs.model_opt), at_start)
        rs = rs.replace(agent=agent, model=model, model_opt=model_opt)
        metrics = jax.tree_util.tree_map(lambda a: a / jnp.maximum(count, 1.0), acc)
        metrics = {k: jnp.where(count > 0, v, jnp.nan) for k, v in metrics.items()}
        key, k_eval = jax.random.split(rs.key)
        rs = rs.replace(key=key)
        metrics["eval_return"] = self.evaluate(rs, k_eval)
        metrics["train_return"] = jnp.where(ep_count > 0, ret_sum / jnp.maximum(ep_count, 1.0), jnp.nan)
        if self._draws_model_keys:
            key, k = jax.random.split(rs.key)
            rs = rs.replace(key=key)
            metrics.update(self.model.metrics(rs.model, rs.norm, rs.replay, k))
        if self.config.target_analysis is not None:  # Q3: the target distributions at this checkpoint
            key, k = jax.random.split(rs.key)
            rs = rs.replace(key=key)
            metrics.update(target_analysis.measure(self.agent, self.oracle, rs.agent, rs.norm, rs.replay, k,
                                                   self.config.target_analysis, self.config.gamma))
        metrics["step"] = rs.step
        return rs, metrics

    def _metric_template(self, rs: RunnerState) -> dict:
        _, metrics = jax.eval_shape(self._agent_update, rs.agent, rs.model, rs.norm, rs.replay, rs.key, rs.step)
        return {k: jnp.zeros(v.shape, v.dtype) for k, v in metrics.items()}

    # ----- the whole run ---------------------------------------------------------------------
    def start(self, keys: jax.Array) -> RunnerState:
        """All seeds (``keys``: ``[seeds, 2]``) initialised and warmed up."""
        return self.over_seeds(lambda k: self.warmup(self.init(k)))(keys)

    def advance(self, rs: RunnerState) -> tuple[RunnerState, dict]:
        """One log interval of all seeds; metrics ``{name: [seeds]}``. With probes, the interval
        ends with them where :func:`dimreturn.rl.probes.probed` says so (NaN columns elsewhere)."""
        rs, metrics = self.over_seeds(self.interval)(rs)
        if self.probes is not None:
            rs, found = self._checkpoint_probes(rs)
            metrics = {**metrics, **found}
        return rs, metrics

    def measure_probes(self, rs: RunnerState) -> tuple[RunnerState, dict]:
        """Q4 and Q5: the expansion's targets and gradients at this checkpoint, of all seeds, one
        seed after the other (``lax.map``: the probes' rollouts of every H through the simulator
        would hold every seed's memory at once under ``vmap``)."""
        probe, found = jax.lax.map(
            lambda s: self.probes.measure(self.agent, s.probe, s.agent, s.norm, s.replay), rs)
        return rs.replace(probe=probe), found

    def _checkpoint_probes(self, rs: RunnerState) -> tuple[RunnerState, dict]:
        """:meth:`measure_probes` where :func:`dimreturn.rl.probes.probed` says they are due. The
        seeds step in lockstep, so the interval just ended is seed 0's; the test is outside the
        seeds' loop, so ``lax.cond`` skips the probes' computation where they are not due."""
        from dimreturn.rl.probes import probed

        measure = self.measure_probes

        def skip(rs):
            shapes = jax.eval_shape(measure, rs)[1]
            return rs, {k: jnp.full(v.shape, jnp.nan, v.dtype) for k, v in shapes.items()}

        sch, n = self.schedule, self.config.num_envs
        interval = (rs.step[0] - sch.warmup_steps * n) // (sch.steps_per_interval * n)
        return jax.lax.cond(probed(self.config.probes.every, interval, sch.num_intervals), measure, skip, rs)

    def over_seeds(self, f):
        """``f`` of one seed, over the leading seed axis of its argument and results: ``vmap``;
        for a single seed, ``f`` itself with the axis taken off and put back, since a ``vmap`` of
        size one batches every operand's layout for nothing (``benchmarks/sac_loop.py`` times both)."""
        if self.config.seeds > 1:
            return jax.vmap(f, axis_name=SEED_AXIS)

        def one(x):
            out = f(jax.tree_util.tree_map(lambda a: a[0], x))
            return jax.tree_util.tree_map(lambda a: a[None], out)

        return one

    def compile(self, keys: jax.Array, compiler_options: dict | None = None):
        """The run's two executables, ``start`` and ``advance``, compiled once each.

        The run is a Python loop over log intervals of the compiled ``advance`` (a ``lax.scan``
        over env steps and updates): the host sees the carry once per interval, which is where
        the progress bar updates, and the executables hold no host callback, so JAX's
        persistent compilation cache can keep them for the next run of the same config.
        ``compiler_options``: XLA's, default the config's (:attr:`Config.compiler_options`).
        """
        if compiler_options is None:
            compiler_options = self.config.compiler_options
        traced = jax.jit(self.start).trace(keys)
        start = traced.lower().compile(compiler_options)
        advance = jax.jit(self.advance, donate_argnums=0).trace(traced.out_info).lower().compile(compiler_options)
        return start, advance

    def run(self, seed_offset: int = 0, progress: bool = True, checkpoints: bool | str | os.PathLike = False,
            checkpoint_every_s: float | None = None) -> RunResult:
        """Compile, run and collect a :class:`RunResult` (compile and run time measured apart).

        ``checkpoints``: True or a directory resumes from and saves to the run's checkpoint
        (:meth:`dimreturn.rl.checkpoint.Checkpoint.of`). Off by default here, unlike :func:`run`:
        a ``Train`` may hold an env or model that its config does not name (tests, benchmarks),
        which a checkpoint's fingerprint cannot tell apart, and benchmarks time this.
        """
        keys = self.keys(seed_offset)
        t0 = time.perf_counter()
        executables = self.compile(keys)
        compile_s = time.perf_counter() - t0
        checkpoint = Checkpoint.of(self.config, seed_offset, checkpoints, checkpoint_every_s)
        return self.execute(executables, keys, seed_offset, compile_s, progress, checkpoint)[1]

    def keys(self, seed_offset: int = 0) -> jax.Array:
        """One PRNG key per seed: seeds ``seed_offset .. seed_offset + seeds - 1``."""
        return jax.vmap(jax.random.PRNGKey)(jnp.arange(seed_offset, seed_offset + self.config.seeds))

    def execute(self, executables, keys: jax.Array, seed_offset: int = 0, compile_s: float = 0.0,
                progress: bool = False, checkpoint: Checkpoint | None = None) -> tuple[RunnerState, RunResult]:
        """Run the compiled ``(start, advance)`` of :meth:`compile` from ``keys``: the loop over
        log intervals (progress bar, early stop once every seed diverged), timed; the final
        state and the record.

        With a ``checkpoint``, a saved state of this run is resumed instead of calling ``start``
        (its intervals' metrics come first), and the state is saved whenever
        :meth:`~dimreturn.rl.checkpoint.Checkpoint.due` after an interval: the host sees the state
        only then. The record's ``run_s`` is summed over the attempts (a killed attempt's time
        after its last checkpoint is lost with its work), ``compile_s`` is the first attempt's
        (a resumed attempt mostly reads the compilation cache), ``attempts`` counts them.
        """
        start, advance = executables
        cfg = self.config
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=cfg.total_steps, desc=f"{cfg.env} {cfg.method} H={cfg.horizon}",
                       unit="step", leave=False, dynamic_ncols=True)
        t0 = time.perf_counter()
        saved = checkpoint.load(start.out_info) if checkpoint is not None else None
        if saved is None:
            rs, history, earlier_s, attempts, attempts_on = start(keys), [], 0.0, 1, None
        else:
            shardings = jax.tree_util.tree_map(lambda s: s.sharding, start.out_info)
            rs, history = jax.device_put(saved.state, shardings), saved.history
            compile_s, earlier_s, attempts = saved.compile_s, saved.run_s, saved.attempts + 1
            attempts_on = saved.attempts_on
            if bar is not None:
                bar.n = int(history[-1]["step"].max())
                bar.refresh()
        for _ in range(len(history), self.schedule.num_intervals):
            if np.all(np.asarray(rs.reason) > 0):  # every seed diverged: nothing left to learn
                break
            rs, metrics = advance(rs)
            metrics = jax.tree_util.tree_map(np.asarray, metrics)
            history.append(metrics)
            if bar is not None:
                bar.n = int(metrics["step"].max())
                bar.set_postfix(eval_return=f"{np.nanmean(metrics['eval_return']):.1f}", refresh=True)
            if checkpoint is not None and checkpoint.due():
                checkpoint.save(rs, history, compile_s, earlier_s + time.perf_counter() - t0, attempts)
        run_s = earlier_s + time.perf_counter() - t0
        if bar is not None:
            bar.close()
        stacked = {k: np.stack([m[k] for m in history]) for k in history[0]}
        result = self.collect(rs, stacked, compile_s, run_s, seed_offset, attempts)
        return rs, dataclasses.replace(result, attempts_on=attempts_on)

    def collect(self, final: RunnerState, metrics: dict, compile_s: float, run_s: float,
                seed_offset: int = 0, attempts: int = 1) -> RunResult:
        reason = np.asarray(final.reason)
        term = np.asarray(final.terminated_at)
        seeds, frames = [], []
        for s in range(self.config.seeds):
            seed = seed_offset + s
            df = pd.DataFrame({k: v[:, s] for k, v in metrics.items()})
            df.insert(0, "seed", seed)
            if reason[s]:
                seeds.append(SeedFate(seed, "diverged", int(term[s]), _REASON[int(reason[s])]))
                df = df[df["step"] <= term[s]]
            else:
                seeds.append(SeedFate(seed))
            frames.append(df)
        table = pd.concat(frames, ignore_index=True)
        table["step"] = table["step"].astype(np.int64)
        family = DQN_METRICS if self.config.discrete else CONTINUOUS_METRICS
        for col in family:  # metrics that do not apply (e.g. alpha for DDPG) are NaN columns
            if col not in table:
                table[col] = np.nan
        return RunResult(self.config, table, seeds, compile_s, run_s, attempts=attempts)


def run(config: Config, progress: bool = True, seed_offset: int = 0, checkpoints: bool | str | os.PathLike = True,
        checkpoint_every_s: float | None = None) -> RunResult:
    """Train ``config`` (all its seeds in one program) and return its record.

    Checkpointed by default (:mod:`dimreturn.rl.checkpoint`): a run of this config and code that
    was killed resumes from its last checkpoint. The checkpoint stays until it is removed
    (:func:`dimreturn.rl.checkpoint.remove`; :func:`dimreturn.campaign.sweep.run_and_store` does once the
    record is stored), so calling this again resumes from it too. ``checkpoints``: True for the
    default directory, a directory, or False for none; ``checkpoint_every_s``: seconds of
    compute between checkpoints (default :data:`dimreturn.rl.checkpoint.EVERY_S`; 0: every interval).
    """
    return Train(config).run(seed_offset=seed_offset, progress=progress, checkpoints=checkpoints,
                             checkpoint_every_s=checkpoint_every_s)
