"""Probes of the paper's causes at the checkpoints of a run: Q4's targets, Q5's actor gradients.

Q4 (``sec:target_analysis``) and Q5 (``sec:gradient_analysis``) of arXiv 2412.20537 are claims
about the targets and gradients that value expansion produces. Both can be measured at the
checkpoints of a run that expands nothing through a model itself (H = 0 or Retrace), for every
horizon at once, without training the expensive agents. At the end of every log interval, for
every ``H`` of ``Probes.horizons`` and every model of ``Probes.models`` (``oracle``: the
simulator restarted from replayed snapshots; ``ensemble``: the learned model, below):

``probe_actor_grad_std_{model}_h{H}``
    The standard deviation over all policy parameters of the gradient of actor expansion's
    loss (``eq:h_step_actor_loss``, divided by ``H + 1`` as the agents' is), on ``batch_size``
    replayed states: the agent's own actor loss, so exactly what an AE run of this horizon and
    model logs as ``actor_grad_std`` at every update (``fig:expansion_selected_grads``), here
    of the checkpoint's policy and critic; averaged over ``gradient_batches`` minibatches. At
    ``H = 0`` it is the plain agent's actor gradient, the same number for every model (and the
    run's own ``actor_grad_std``, which averages it over the interval's updates instead).
``probe_target_var_{model}_h{H}``, ``probe_target_bias_{model}_h{H}``
    Critic expansion's target of ``Q(s, a)`` (``eq:h_step_critic_loss``: the transition from
    ``s`` with the replayed ``a``, then ``H`` model steps of the policy that the targets
    evaluate, then ``V(s_{H+1})`` of the target critic; ``H = 0`` is the plain
    ``r + gamma V(s')``), ``particles`` particles per replayed pair: their variance, and their
    mean less the mean of ``particles`` Monte Carlo returns (the simulator, ``mc_horizon``
    steps, no bootstrap), each averaged over ``samples`` pairs. The CE target at ``H`` spans
    ``H + 1`` steps: it is Q3's ``Q^{H+1}`` (:mod:`dimreturn.rl.target_analysis`).
``probe_mc_return_mean``, ``probe_mc_return_var``
    The Monte Carlo reference: its mean, and its variance over particles (averaged over pairs).
``probe_model_loss``, ``probe_model_nll``, ``probe_model_mse``
    The fitted ensemble's one-step quality (:meth:`dimreturn.rl.ensemble.Ensemble.one_step_metrics`:
    its training objective, and held-out NLL and MSE).

The first transition of every target and Monte Carlo return is the simulator's from the
restored ``s`` (the replayed transition itself on a deterministic simulator), so targets and
reference start alike; the ensemble takes over at ``s_1``, as in a CE (NN) run.

The ensemble is the MBPO ensemble that a CE (NN) run of the config would train
(:class:`dimreturn.rl.ensemble.Ensemble`), fitted at every checkpoint: its target statistics
recomputed on the checkpoint's replay, then ``fit_steps`` gradient steps (held-out rows left
out, as always), from the weights it had at the previous checkpoint. Fitting only at the
checkpoints leaves the loop's scanned step untouched and costs ``num_evals * fit_steps``
ensemble updates per run, where a CE (NN) run takes one per collected transition.

A run with probes trains as one without, on the same random numbers: every key of the probes
comes from :class:`ProbeState`'s own key, folded out of the seed's key at initialisation and
never drawn from the loop's. Its training metrics agree with those of the run without probes
to float32 rounding, not bit for bit: XLA compiles the loop's updates of the larger program
with other rounding (so does a wider replay row, e.g. the Q3 analysis's snapshot field). To
keep that program as close as possible, the snapshots of ``s`` that the probes restart the
simulator from are kept in a buffer of their own (:attr:`ProbeState.snapshots`), written after
each scan from its outputs, in step with the replay (a row index means the same transition in
both), never carried through the loop. A run without probes compiles the program it always did.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dimreturn.rl import replay as rb
from dimreturn.config import Config
from dimreturn.rl.contracts import Schedule
from dimreturn.envs.base import Env
from dimreturn.rl.estimators import expansion_target
from dimreturn.rl.factories import make_agent, make_model
from dimreturn.rl.models import Oracle, rollout
from dimreturn.rl.networks import RunningMoments
from dimreturn.rl.target_analysis import first_step, mean_over_samples, monte_carlo
from dimreturn.rl.train_utils import grad_stats

#: ``jax.random.fold_in`` tag of the probes' key stream (the issue that asked for them).
PROBE_STREAM = 32


@struct.dataclass
class ProbeState:
    """What the probes carry from checkpoint to checkpoint, per seed."""

    key: jax.Array
    snapshots: rb.Replay  # rows {"snapshot": snapshot of s}, in step with the run's replay
    ensemble: Any  # EnsembleParams; None without the ensemble
    ensemble_opt: Any


def probed(every: int, interval: Any, num_intervals: int) -> Any:
    """Whether the probes measure at the end of log interval ``interval`` (1-based) of
    ``num_intervals``: every ``every``-th, and the last. Python ints or traced arrays alike."""
    return (interval % every == 0) | (interval == num_intervals)


def _variant(config: Config, expansion: str, horizon: int, model: str) -> Config:
    """``config`` as the expansion run whose gradient or model a probe reproduces."""
    return dataclasses.replace(config, expansion=expansion, horizon=horizon, model=model, particles=1,
                               ensemble=None, target_analysis=None, probes=None)


class CheckpointProbes:
    """The probes of ``config.probes`` (:class:`dimreturn.config.Probes`) for a run of ``config`` on ``env``."""

    def __init__(self, config: Config, env: Env, schedule: Schedule):
        self.spec = spec = config.probes
        self.gamma = config.gamma
        self.batch_size = config.batch_size
        self.oracle = Oracle.for_run(config, env, schedule)
        self.models = {}
        for name in spec.models:
            if name == "oracle":
                self.models[name] = self.oracle
                continue
            # A CE (NN) run's ensemble, whose pretraining is the fit at each checkpoint.
            variant = _variant(config, "critic", 1, "ensemble")
            variant = dataclasses.replace(variant, ensemble=dataclasses.replace(variant.ensemble,
                                                                                pretrain_steps=spec.fit_steps))
            self.models[name] = make_model(variant, env, schedule)
        # Actor expansion at every H > 0 through every model; H = 0 is the run's agent's own loss.
        self.actor_expansion = {(name, h): make_agent(_variant(config, "actor", h, name), env, model)
                                for name, model in self.models.items() for h in spec.horizons if h > 0}

    @property
    def ensemble(self):
        return self.models.get("ensemble")

    def init(self, key: jax.Array, snapshot: Any, capacity: int, obs_shape: tuple[int, ...],
             action_size: int) -> ProbeState:
        """``key``: the seed's key (the probes fold their own stream out of it); ``snapshot``:
        of the envs ``[num_envs]`` (shapes only), ``capacity``: the replay's rows."""
        key = jax.random.fold_in(key, PROBE_STREAM)
        snapshots = rb.init(jax.tree_util.tree_map(jnp.zeros_like, {"snapshot": snapshot}), capacity)
        if self.ensemble is None:
            return ProbeState(key, snapshots, None, None)
        key, k_model = jax.random.split(key)
        params, opt = self.ensemble.init(k_model, obs_shape, action_size)
        return ProbeState(key, snapshots, params, opt)

    @staticmethod
    def record(state: ProbeState, snapshots: Any) -> ProbeState:
        """Keep the snapshots ``[steps, num_envs, ...]`` of the ``s`` of the rows that the replay
        was given over those vectorised steps, in order."""
        def add(buffer, snapshot):
            return rb.add(buffer, {"snapshot": snapshot}), None

        buffer, _ = jax.lax.scan(add, state.snapshots, snapshots)
        return state.replace(snapshots=buffer)

    @staticmethod
    def sample(state: ProbeState, replay: rb.Replay, key: jax.Array, batch: int) -> dict:
        """``batch`` uniform transitions of the replay (:func:`dimreturn.rl.replay.sample`) with the
        snapshot of their ``s``."""
        rows, envs = rb.window_indices(replay, key, batch, 1)
        return {**rb.take(replay, rows[:, 0], envs), **rb.take(state.snapshots, rows[:, 0], envs)}

    def measure(self, agent: Any, state: ProbeState, agent_state: Any, norm: Any, replay: rb.Replay
                ) -> tuple[ProbeState, dict[str, jax.Array]]:
        """Fit the ensemble, then every probe of the agent at this checkpoint (one seed)."""
        key, k_fit, k_held_out, k_train, k_grad, k_batch, k_target = jax.random.split(state.key, 7)
        params: dict[str, Any] = {"oracle": None}
        metrics: dict[str, jax.Array] = {}
        if self.ensemble is not None:
            fresh = state.ensemble.replace(targets=RunningMoments.create(self.ensemble.out_size))
            weights, opt = self.ensemble.pretrain(fresh, state.ensemble_opt, norm, replay, k_fit)
            state = state.replace(ensemble=weights, ensemble_opt=opt)
            params["ensemble"] = weights
            quality = self.ensemble.one_step_metrics(weights, replay, k_held_out, k_train)
            metrics.update({f"probe_{k}": v for k, v in quality.items()})
        metrics.update(self.actor_gradients(agent, agent_state, state, params, norm, replay, k_grad))
        batch = self.sample(state, replay, k_batch, self.spec.samples)
        metrics.update(self.targets(agent, agent_state, params, norm, batch, k_target))
        return state.replace(key=key), metrics

    def actor_gradient_std(self, agent: Any, agent_state: Any, params: dict[str, Any], norm: Any,
                           batch: dict, key: jax.Array) -> dict[str, jax.Array]:
        """Actor expansion's gradient std (``grad_stats``, as the agents log it) on one minibatch
        ``batch`` of replayed states, per column ``probe_actor_grad_std_{model}_h{H}``."""
        p = agent_state.params
        size = batch["obs"].shape[0]
        chunk = self.spec.micro_batch or size
        if size % chunk:
            raise ValueError(f"probes.micro_batch = {chunk} does not divide the minibatch of {size}")
        # The gradient of the batch-mean loss is the mean of the gradients of its equal chunks'
        # means: chunks one after the other bound the memory of the backward pass.
        chunks = jax.tree_util.tree_map(lambda x: x.reshape((size // chunk, chunk) + x.shape[1:]), batch)

        def std(loss_of, model_params):
            if size == chunk:
                g, _ = jax.grad(loss_of, has_aux=True)(p.policy, p, model_params, norm, batch, key)
                return grad_stats(g)["std"]

            def one(i_part):
                i, part = i_part
                return jax.grad(loss_of, has_aux=True)(p.policy, p, model_params, norm, part,
                                                       jax.random.fold_in(key, i))[0]

            g = jax.lax.map(one, (jnp.arange(size // chunk), chunks))
            return grad_stats(jax.tree_util.tree_map(lambda x: x.mean(0), g))["std"]

        plain = std(agent.actor_loss, None) if 0 in self.spec.horizons else None
        out = {}
        for name in self.models:
            for h in self.spec.horizons:
                out[f"probe_actor_grad_std_{name}_h{h}"] = plain if h == 0 else std(
                    self.actor_expansion[(name, h)].actor_loss, params[name])
        return out

    def actor_gradients(self, agent: Any, agent_state: Any, state: ProbeState, params: dict[str, Any], norm: Any,
                        replay: rb.Replay, key: jax.Array) -> dict[str, jax.Array]:
        """:meth:`actor_gradient_std` averaged over ``gradient_batches`` minibatches of
        ``batch_size`` (one after the other: a minibatch's rollouts and their gradients bound the memory)."""
        def one(k):
            k_batch, k_actor = jax.random.split(k)
            batch = self.sample(state, replay, k_batch, self.batch_size)
            return self.actor_gradient_std(agent, agent_state, params, norm, batch, k_actor)

        stds = jax.lax.map(one, jax.random.split(key, self.spec.gradient_batches))
        return jax.tree_util.tree_map(lambda x: x.mean(0), stds)

    def targets(self, agent: Any, agent_state: Any, params: dict[str, Any], norm: Any, batch: dict,
                key: jax.Array) -> dict[str, jax.Array]:
        """The CE targets' variance and bias against Monte Carlo returns on the pairs of ``batch``
        (``obs``, ``action``, ``snapshot`` ``[N, ...]``)."""
        spec, gamma = self.spec, self.gamma
        max_h = max(spec.horizons)
        names = list(self.models)

        policy = agent.target_policy(agent_state, norm)  # the policy that critic targets evaluate

        def value(obs, k):  # V(s) = min Q'(s, a) - alpha log pi(a|s), a ~ pi
            return agent.target_value(agent_state, norm, obs, k)

        def particle(snapshot, action, k):
            """One particle of the CE target of every model and H: ``[models, horizons]``."""
            k_first, k_roll, k_v = jax.random.split(k, 3)
            s1, obs1, r0, d0 = first_step(self.oracle, snapshot, action, k_first)
            rows = []
            for i, name in enumerate(names):
                model = self.models[name]
                k_start, k_ro = jax.random.split(jax.random.fold_in(k_roll, i))
                start = s1 if model.needs_snapshots else model.start(None, obs1, k_start)
                # every H shares one rollout of max(H) steps from s_1: the CE target at H reads its first H
                ro = rollout(model, params[name], start, obs1, policy, max_h, k_ro, done=d0)
                # V(s_{H+1}) with one key per H for every model: at H = 0 all models give one number
                rows.append(jnp.stack([
                    expansion_target(r0, d0, ro.rewards[:h], ro.terminated[:h],
                                     value(ro.obs[h], jax.random.fold_in(k_v, h)), gamma, ro.entropies[:h])
                    for h in spec.horizons]))
            return jnp.stack(rows)

        def per_sample(obs, snapshot, action, k):
            del obs
            k_t, k_mc = jax.random.split(k)
            y = jax.vmap(lambda kk: particle(snapshot, action, kk))(jax.random.split(k_t, spec.particles))
            mc = jax.vmap(lambda kk: monte_carlo(self.oracle, policy, snapshot, action, kk, spec.mc_horizon, gamma))(
                jax.random.split(k_mc, spec.particles))
            return y.var(0), y.mean(0) - mc.mean(), mc.mean(), mc.var()

        var, bias, mc_mean, mc_var = mean_over_samples(per_sample, batch, key, spec.chunk)
        out = {"probe_mc_return_mean": mc_mean, "probe_mc_return_var": mc_var}
        for i, name in enumerate(names):
            for j, h in enumerate(spec.horizons):
                out[f"probe_target_var_{name}_h{h}"] = var[i, j]
                out[f"probe_target_bias_{name}_h{h}"] = bias[i, j]
        return out
