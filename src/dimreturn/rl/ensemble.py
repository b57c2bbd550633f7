"""The learned dynamics model: an MBPO-style probabilistic ensemble (tex appendix 'Learned Dynamics Model').

Five MLPs (4 x 256 ReLU) map the normalised observation and the action to the mean and
log-variance of ``y = [s' - s, r]``. The log-variance passes through learned soft bounds
(PETS appendix A.1; init -10 and 0.5, penalty 0.01 on their spread). Training minimises the
Gaussian NLL of MBPO and of the authors' code, ``mean_{m,b} sum_d [(mu - y)^2 e^{-lv} + lv]``.
A prediction draws one member uniformly per sample and step and samples its Gaussian
(reparameterised, so actor expansion differentiates through it); termination is the env's
own rule on observations (``env.termination_fn``), never learned. The model state is the
observation, so the ensemble needs no snapshots for its rollouts.

Targets are standardised with running statistics of the training targets (``normalize_targets``):
the log-variance bounds are absolute numbers, and only in standardised units do -10 and 0.5
mean the same thing for a position delta of 1e-3 and a reward of 4. (MBPO's code and the
authors' standardise only the inputs.)

Held-out data: physical replay rows are cut into blocks of ``holdout_block`` rows; one block
in every ``round(1 / holdout_fraction)`` (the last of each period) is never used for model
training, in every env column. Since the ring buffer rewrites a row with a row, a held-out
position stays held out for the whole run, so the model never trains on a held-out
transition, and blocks of consecutive time steps keep whole open-loop windows out of training.

The schedule (see ``book/ensemble.md``): ``pretrain_steps`` updates on the warm-up data, then
``updates_per_step * num_envs`` updates after every vectorised env step (an integer >= 1), or,
with ``epochs_per_step > 0``, the authors' schedule: ``epochs_per_step`` passes over the
training data after every vectorised env step. Each member draws its own minibatch.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from dimreturn.rl import replay as rb
from dimreturn.config import Config, EnsembleHyper
from dimreturn.envs.base import Env
from dimreturn.rl.contracts import Schedule, schedule as loop_schedule
from dimreturn.rl.networks import MLP, Normalizer, RunningMoments

#: Open-loop horizons of the compounding-error metric (the paper's horizon grid, H > 0).
COMPOUNDING_HORIZONS = (1, 3, 5, 10, 20, 30)

LOG_2PI = math.log(2.0 * math.pi)


# ----- pure pieces ---------------------------------------------------------------------------
def soft_bound(raw: jax.Array, min_logvar: jax.Array, max_logvar: jax.Array) -> jax.Array:
    """PETS appendix A.1: a smooth clamp of the raw log-variance into ``(min, max)``.

    The result exceeds ``max`` by at most ``softplus(min - max)`` (3e-5 at the initial bounds).
    """
    lv = max_logvar - jax.nn.softplus(max_logvar - raw)
    return min_logvar + jax.nn.softplus(lv - min_logvar)


def gaussian_nll(mean: jax.Array, logvar: jax.Array, y: jax.Array) -> jax.Array:
    """``-log N(y; mean, diag(exp(logvar)))``, summed over the last axis."""
    return 0.5 * jnp.sum(jnp.square(y - mean) * jnp.exp(-logvar) + logvar + LOG_2PI, axis=-1)


def training_objective(mean: jax.Array, logvar: jax.Array, y: jax.Array, min_logvar: jax.Array,
                       max_logvar: jax.Array, penalty: float) -> jax.Array:
    """MBPO's loss: ``mean_{m,b} sum_d [(mu - y)^2 e^{-lv} + lv] + penalty (sum max - sum min)``.

    ``mean, logvar, y``: ``[members, batch, dims]``. Twice the Gaussian NLL less its constant,
    plus the pull that keeps the learned bounds tight.
    """
    nll = jnp.sum(jnp.square(mean - y) * jnp.exp(-logvar) + logvar, axis=-1).mean()
    return nll + penalty * (jnp.sum(max_logvar) - jnp.sum(min_logvar))


def mixture_nll(mean: jax.Array, logvar: jax.Array, y: jax.Array) -> jax.Array:
    """``-log (1/M) sum_m N(y; mu_m, var_m)`` per sample: the NLL of the predictive distribution
    that the model samples from (a uniformly drawn member). ``mean, logvar``: ``[M, B, D]``."""
    logp = -gaussian_nll(mean, logvar, y[None])  # [M, B]
    return -(jax.nn.logsumexp(logp, axis=0) - jnp.log(mean.shape[0]))


@dataclasses.dataclass(frozen=True)
class Holdout:
    """Which physical replay rows are held out: the last ``block`` rows of every ``period * block``.

    The buffer fills physical rows ``0, 1, ...`` and wraps, so the filled rows are always
    ``[0, size)``; both row sets are enumerated in closed form, so sampling from either is exact
    and uniform.
    """

    period: int
    block: int

    @property
    def span(self) -> int:
        return self.period * self.block

    def held_out(self, row: jax.Array) -> jax.Array:
        return (row % self.span) >= (self.period - 1) * self.block

    def counts(self, size: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(training rows, held-out rows) among the filled rows ``[0, size)``."""
        full, rem = size // self.span, size % self.span
        held = full * self.block + jnp.maximum(0, rem - (self.period - 1) * self.block)
        return size - held, held

    def train_row(self, i: jax.Array) -> jax.Array:
        per = (self.period - 1) * self.block
        return (i // per) * self.span + i % per

    def held_row(self, i: jax.Array) -> jax.Array:
        return (i // self.block) * self.span + (self.period - 1) * self.block + i % self.block


# ----- the model -----------------------------------------------------------------------------
@struct.dataclass
class EnsembleParams:
    """What a prediction reads. Only ``weights`` are trained (the optimiser state is Adam's)."""

    weights: Any  # {"nets": member-stacked MLP params, "min_logvar": [D], "max_logvar": [D]}
    input_norm: Normalizer  # the agent's observation normaliser at the last update
    targets: RunningMoments  # running statistics of the training targets [delta obs, reward]


class Ensemble:
    """The learned model behind the :class:`~dimreturn.rl.contracts.DynamicsModel` protocol: its
    rollout step and its lifecycle (init, pretrain, fit, metrics), which the loop calls.

    The constructor is a :data:`~dimreturn.rl.contracts.ModelFactory`. ``schedule``: the loop's
    (:func:`dimreturn.rl.contracts.schedule` of ``config`` by default; only its warm-up is read).
    ``overrides`` replace fields of ``config.ensemble``, e.g. the
    authors' schedule in the benchmark: ``Ensemble(config, env, epochs_per_step=1.0)``.
    """

    needs_snapshots = False
    learned = True
    #: The held-out compounding error restarts the simulator from the start's snapshot.
    replay_fields = {"snapshot": True}

    def __init__(self, config: Config, env: Env, schedule: Schedule | None = None, **overrides: Any):
        hp = config.ensemble or EnsembleHyper()
        known = {f.name for f in dataclasses.fields(hp)}
        unknown = set(overrides) - known
        if unknown:
            raise ValueError(f"Ensemble: unknown settings {sorted(unknown)}")
        self.hp = dataclasses.replace(hp, **overrides)
        for name in ("epochs_per_step", "normalize_targets", "holdout_block", "eval_transitions", "eval_starts"):
            setattr(self, name, getattr(self.hp, name))
        if len(env.obs_shape) != 1:
            raise ValueError(f"Ensemble: observations must be vectors, {env.name} has shape {env.obs_shape}")
        self.env = env
        self.num_envs = config.num_envs
        self.obs_size = env.obs_shape[0]
        self.out_size = self.obs_size + 1
        self.members = self.hp.members
        self.net = MLP(tuple(self.hp.hidden), 2 * self.out_size)
        self.tx = (optax.adamw(self.hp.lr, weight_decay=self.hp.weight_decay) if self.hp.weight_decay > 0
                   else optax.adam(self.hp.lr))
        ups = self.hp.updates_per_step * config.num_envs
        if self.epochs_per_step <= 0 and (ups < 1 or abs(ups - round(ups)) > 1e-9):
            # A rarer update would need lax.cond on the step, which vmap over seeds turns into
            # computing both branches: no saving.
            raise ValueError(
                f"config field 'ensemble.updates_per_step' = {self.hp.updates_per_step!r} is not allowed; "
                f"allowed: a value whose product with num_envs ({config.num_envs}) is an integer >= 1 "
                "(updates run after every vectorised env step)")
        self.updates_per_env_step = int(round(ups))
        period = max(2, round(1.0 / self.hp.holdout_fraction))
        warmup_rows = (schedule or loop_schedule(config)).warmup_steps
        # Tiny buffers (the smoke budget) get short blocks, so the warm-up holds both kinds.
        self.holdout = Holdout(period, max(1, min(int(self.holdout_block), warmup_rows // period)))
        self.horizons = COMPOUNDING_HORIZONS

    # ----- the protocol ---------------------------------------------------------------------
    def start(self, snapshot: Any, obs: jax.Array, key: jax.Array) -> jax.Array:
        del snapshot, key
        return obs

    def scaling(self, params: EnsembleParams) -> tuple[jax.Array, jax.Array]:
        """Shift and scale from standardised model outputs to raw targets ``[s' - s, r]``."""
        if self.normalize_targets:
            return params.targets.mean, params.targets.scale
        return jnp.zeros(self.out_size), jnp.ones(self.out_size)

    def _bounded(self, weights: Any, out: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean, raw = jnp.split(out, 2, axis=-1)
        return mean, soft_bound(raw, weights["min_logvar"], weights["max_logvar"])

    def predict(self, params: EnsembleParams, obs: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Every member on the same inputs ``obs [..., O], action [..., A]``: standardised mean and
        bounded log-variance, ``[..., M, D]``."""
        x = jnp.concatenate([params.input_norm(obs), action], axis=-1)
        return self._bounded(params.weights, jax.vmap(self.net.apply, (0, None), -2)(params.weights["nets"], x))

    def predict_own(self, weights: Any, params: EnsembleParams, obs: jax.Array, action: jax.Array):
        """Member ``m`` on its own inputs ``obs [M, B, O], action [M, B, A]``: ``[M, B, D]``."""
        x = jnp.concatenate([params.input_norm(obs), action], axis=-1)
        return self._bounded(weights, jax.vmap(self.net.apply)(weights["nets"], x))

    def step(self, params: EnsembleParams, state: jax.Array, action: jax.Array, key: jax.Array):
        """One sampled transition of one state: a uniform member, then its Gaussian."""
        obs = state
        k_member, k_noise = jax.random.split(key)
        mean, logvar = self.predict(params, obs, action)
        m = jax.random.randint(k_member, (), 0, self.members)
        y = mean[m] + jnp.exp(0.5 * logvar[m]) * jax.random.normal(k_noise, (self.out_size,))
        shift, scale = self.scaling(params)
        y = shift + scale * y
        next_obs = obs + y[:-1]
        terminated = jnp.asarray(self.env.termination_fn(obs, action, next_obs), bool)
        return next_obs, next_obs, y[-1], terminated

    # ----- the lifecycle ----------------------------------------------------------------------
    def init(self, key: jax.Array, obs_shape: tuple[int, ...], action_size: int) -> tuple[EnsembleParams, Any]:
        x = jnp.zeros((self.obs_size + action_size,))
        nets = jax.vmap(lambda k: self.net.init(k, x))(jax.random.split(key, self.members))
        weights = {"nets": nets,
                   "min_logvar": jnp.full((self.out_size,), self.hp.logvar_min_init, jnp.float32),
                   "max_logvar": jnp.full((self.out_size,), self.hp.logvar_max_init, jnp.float32)}
        params = EnsembleParams(weights, Normalizer.create(obs_shape), RunningMoments.create(self.out_size))
        return params, self.tx.init(weights)

    def pretrain(self, params: EnsembleParams, opt: Any, norm: Normalizer, replay: rb.Replay,
                 key: jax.Array) -> tuple[EnsembleParams, Any]:
        """``pretrain_steps`` updates on the warm-up data (after the target statistics of all of it)."""
        rows = jnp.arange(replay.capacity)
        filled = (rows < replay.size) & ~self.holdout.held_out(rows)
        y = self._targets(rb.fields(replay))  # [cap, n, D]
        w = jnp.broadcast_to(filled[:, None], y.shape[:2]).reshape(-1).astype(jnp.float32)
        params = params.replace(input_norm=norm, targets=params.targets.update(y.reshape(-1, self.out_size), w))
        params, opt, _ = self._fit(params, opt, replay, key, self.hp.pretrain_steps)
        return params, opt

    def fit(self, params: EnsembleParams, opt: Any, norm: Normalizer, replay: rb.Replay,
            key: jax.Array, step: jax.Array) -> tuple[EnsembleParams, Any, dict]:
        """After one vectorised env step: add the new row to the target statistics, take the
        agent's current normaliser, then update.

        Updates: ``updates_per_step * num_envs`` (static), or with ``epochs_per_step > 0`` the
        authors' ``floor(epochs * training transitions / batch)`` (a loop of dynamic length).
        """
        del step
        newest = (replay.head - 1) % replay.capacity
        row = rb.take(replay, newest)
        w = jnp.full((self.num_envs,), jnp.where(self.holdout.held_out(newest), 0.0, 1.0))
        params = params.replace(input_norm=norm, targets=params.targets.update(self._targets(row), w))
        if self.epochs_per_step > 0:
            n_train, _ = self.holdout.counts(replay.size)
            n = jnp.floor(self.epochs_per_step * n_train * self.num_envs / self.hp.batch_size).astype(jnp.int32)
            params, opt, loss = self._fit(params, opt, replay, key, jnp.maximum(n, 1))
        else:
            params, opt, loss = self._fit(params, opt, replay, key, self.updates_per_env_step)
        return params, opt, {"model_loss": loss}

    def _targets(self, data: Any) -> jax.Array:
        return jnp.concatenate([data["next_obs"] - data["obs"], data["reward"][..., None]], axis=-1)

    def _sample_train(self, replay: rb.Replay, key: jax.Array, shape: tuple[int, ...]) -> Any:
        """Uniform training transitions (never a held-out row), leaves ``shape + [...]``."""
        k_row, k_env = jax.random.split(key)
        n_train, _ = self.holdout.counts(replay.size)
        rows = self.holdout.train_row(jax.random.randint(k_row, shape, 0, jnp.maximum(n_train, 1)))
        envs = jax.random.randint(k_env, shape, 0, replay.num_envs)
        return rb.take(replay, rows, envs)

    def loss(self, weights: Any, params: EnsembleParams, batch: Any) -> jax.Array:
        """:func:`training_objective` on member-wise minibatches (leaves ``[M, B, ...]``)."""
        shift, scale = self.scaling(params)
        y = (self._targets(batch) - shift) / scale
        mean, logvar = self.predict_own(weights, params, batch["obs"], batch["action"])
        return training_objective(mean, logvar, y, weights["min_logvar"], weights["max_logvar"],
                                  self.hp.logvar_bound_penalty)

    def _fit(self, params: EnsembleParams, opt: Any, replay: rb.Replay, key: jax.Array,
             steps: int | jax.Array) -> tuple[EnsembleParams, Any, jax.Array]:
        """``steps`` Adam updates, each member on its own minibatch; returns the mean loss."""
        shape = (self.members, self.hp.batch_size)

        def update(i, carry):
            weights, adam, total = carry
            batch = self._sample_train(replay, jax.random.fold_in(key, i), shape)
            loss, g = jax.value_and_grad(self.loss)(weights, params, batch)
            upd, adam = self.tx.update(g, adam, weights)
            return optax.apply_updates(weights, upd), adam, total + loss

        init = (params.weights, opt, jnp.zeros(()))
        if isinstance(steps, int):
            (weights, opt, total), _ = jax.lax.scan(lambda c, i: (update(i, c), None), init, jnp.arange(steps))
        else:
            weights, opt, total = jax.lax.fori_loop(0, steps, update, init)
        return params.replace(weights=weights), opt, total / jnp.maximum(steps, 1)

    # ----- held-out evaluation ----------------------------------------------------------------------
    def _sample_held_out(self, replay: rb.Replay, key: jax.Array, batch: int) -> tuple[Any, jax.Array]:
        """``batch`` uniform held-out transitions and whether any exist."""
        k_row, k_env = jax.random.split(key)
        _, n_held = self.holdout.counts(replay.size)
        rows = self.holdout.held_row(jax.random.randint(k_row, (batch,), 0, jnp.maximum(n_held, 1)))
        envs = jax.random.randint(k_env, (batch,), 0, replay.num_envs)
        return rb.take(replay, rows, envs), n_held > 0

    def held_out_starts(self, replay: rb.Replay, key: jax.Array, count: int, length: int) -> tuple[Any, jax.Array]:
        """Windows ``[count, length]`` from held-out block starts and a validity mask ``[count]``.

        A start is drawn uniformly among the first ``block - length + 1`` rows of a uniformly
        drawn held-out block (so a window of ``length <= block`` rows stays held out) and env
        column; it is valid if it is filled and its window ends at or before the newest row.
        """
        k_block, k_off, k_env = jax.random.split(key, 3)
        h = self.holdout
        _, n_held = h.counts(replay.size)
        n_blocks = (n_held + h.block - 1) // h.block
        block = jax.random.randint(k_block, (count,), 0, jnp.maximum(n_blocks, 1))
        offset = jax.random.randint(k_off, (count,), 0, max(1, h.block - length + 1))
        start = block * h.span + (h.period - 1) * h.block + offset
        oldest = (replay.head - replay.size) % replay.capacity
        chrono = (start - oldest) % replay.capacity  # 0 = oldest row
        valid = (start < replay.size) & (chrono + length <= replay.size)
        rows = (start[:, None] + jnp.arange(length)[None, :]) % replay.capacity
        envs = jax.random.randint(k_env, (count,), 0, replay.num_envs)
        return rb.take(replay, rows, envs[:, None]), valid

    def metrics(self, params: EnsembleParams, norm: Normalizer, replay: rb.Replay, key: jax.Array) -> dict:
        """Model quality at the end of a log interval, on data the model never trained on.

        - ``model_nll``: held-out one-step NLL (nats per transition) of the ensemble's predictive
          distribution (the uniform mixture of the members' Gaussians) for the raw targets
          ``[s' - s, r]``.
        - ``model_mse``: held-out mean squared error of the mixture mean, averaged over the target
          dimensions, each in units of the running standard deviation of the training targets
          (1 = no better than predicting the average change).
        - ``model_loss``: the training objective (:func:`training_objective`) on a fresh training
          minibatch per member.
        - ``compounding_error_h{H}``: :func:`open_loop_error` from ``eval_starts`` held-out
          starts with the replayed actions, against the simulator restarted from the starts'
          snapshots.
        """
        k_one, k_train, k_starts, k_roll = jax.random.split(key, 4)
        out = self.one_step_metrics(params, replay, k_one, k_train)
        windows, valid = self.held_out_starts(replay, k_starts, int(self.eval_starts), max(self.horizons))
        first = jax.tree_util.tree_map(lambda x: x[:, 0], windows)
        errors = open_loop_error(self, params, self.env, norm, first["snapshot"], first["obs"],
                                 windows["action"], self.horizons, k_roll, valid)
        out.update({f"compounding_error_h{h}": e for h, e in errors.items()})
        return out

    def one_step_metrics(self, params: EnsembleParams, replay: rb.Replay, k_held_out: jax.Array,
                         k_train: jax.Array) -> dict:
        """``model_nll``, ``model_mse`` and ``model_loss`` of :meth:`metrics` (no snapshot needed)."""
        batch, any_held = self._sample_held_out(replay, k_held_out, int(self.eval_transitions))
        mean, logvar = self.predict(params, batch["obs"], batch["action"])  # [B, M, D]
        mean, logvar = jnp.swapaxes(mean, 0, 1), jnp.swapaxes(logvar, 0, 1)  # [M, B, D]
        shift, scale = self.scaling(params)
        y_raw = self._targets(batch)
        nll = mixture_nll(mean, logvar, (y_raw - shift) / scale).mean() + jnp.sum(jnp.log(scale))
        err = (shift + scale * mean.mean(0) - y_raw) / params.targets.scale
        train = self._sample_train(replay, k_train, (self.members, self.hp.batch_size))
        return {"model_loss": self.loss(params.weights, params, train),
                "model_nll": jnp.where(any_held, nll, jnp.nan),
                "model_mse": jnp.where(any_held, jnp.mean(jnp.square(err)), jnp.nan)}


def open_loop_error(model: Any, params: Any, env: Env, norm: Normalizer, snapshots: Any, obs0: jax.Array,
                    actions: jax.Array, horizons: tuple[int, ...], key: jax.Array,
                    valid: jax.Array | None = None) -> dict[int, jax.Array]:
    """Compounding error of ``model``'s open-loop predictions against the simulator.

    From each start (``snapshots``, ``obs0 [N, ...]``), the model predicts ``H`` steps ahead
    feeding back its own predictions (sampled as in a value-expansion rollout: a uniform member
    and its Gaussian) under the given actions ``[N, H_max, A]``; the simulator, restarted from
    the same snapshot, takes the same actions. The error at ``H`` is the RMSE of the
    ``H``-step-ahead observation, normalised per dimension by the agent's running observation
    std::

        e_H = sqrt( mean_{valid starts, dims} ((s_hat_H - s_H) / sigma_obs)^2 )

    over the starts whose true trajectory has not terminated before step ``H`` (the terminal
    observation itself counts) and that are ``valid``; NaN where none is. A perfect model
    (the :class:`~dimreturn.rl.models.Oracle`) scores exactly zero.
    """
    N, H = actions.shape[:2]
    valid = jnp.ones((N,), bool) if valid is None else valid

    def one(snap, o0, acts, k):
        k_start, k_steps = jax.random.split(k)
        state = model.start(snap, o0, k_start)

        def body(state, inp):
            a, kk = inp
            state, obs, _, _ = model.step(params, state, a, kk)
            return state, obs

        _, pred = jax.lax.scan(body, state, (acts, jax.random.split(k_steps, H)))

        def true_body(s, a):
            nxt = env.step(s, a)
            return nxt, (nxt.obs, nxt.terminated)

        _, (true, term) = jax.lax.scan(true_body, env.restore(snap), acts)
        return pred, true, term

    pred, true, term = jax.vmap(one)(snapshots, obs0, actions, jax.random.split(key, N))
    sq = jnp.square((pred - true) / norm.std).reshape(N, H, -1).mean(-1)  # [N, H]
    # alive before step h (1-indexed): no termination among steps 1..h-1
    alive = jnp.concatenate([jnp.ones((N, 1), bool), ~jnp.cumsum(term, axis=1).astype(bool)[:, :-1]], axis=1)
    out = {}
    for h in horizons:
        m = (alive[:, h - 1] & valid).astype(jnp.float32)
        count = m.sum()
        e = jnp.sqrt(jnp.sum(jnp.where(m > 0, sq[:, h - 1], 0.0)) / jnp.maximum(count, 1.0))
        out[h] = jnp.where(count > 0, e, jnp.nan)
    return out
