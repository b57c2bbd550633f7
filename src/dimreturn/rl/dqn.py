"""DQN on MinAtar with critic expansion (oracle) and Retrace: the paper's discrete part.

tex section "Diminishing Returns on Discrete State-Action Tasks": DQN (Mnih et al. 2013) with the
H-step Q-function of ``eq:n_step_q``, the greedy policy ``pi(s) = argmax_a Q(s, a)`` and no
entropy term (``alpha = 0``). The network, replay, epsilon schedule and target network are the
MinAtar reference DQN of Young & Tian (2019); where the paper is silent we say what we chose:

* **Network**: conv 16 filters 3x3, stride 1, no padding, ReLU; dense 128, ReLU; one Q per action.
  Observations are MinAtar's binary ``[10, 10, C]`` images, fed as they are (the loop's running
  normaliser is not used, as in Young & Tian and rejax).
* **Loss**: Huber (delta 1) of ``Q(s_0, a_0) - y``, as Young & Tian (``smooth_l1_loss``) and the
  DQN of Mnih et al. 2015 (error clipping). ``critic_loss`` is that mean Huber loss.
* **Optimiser**: ``config.dqn.optimizer``: ``'adam'`` (eps 0.01/32, Dopamine's DQN) or
  ``'rmsprop'`` (Young & Tian: centred, decay 0.95, eps 0.01 outside the square root).
* **Epsilon-greedy behaviour**: linear from ``eps_start`` to ``eps_end`` over ``eps_steps`` frames
  counted from the end of the warm-up (as Young & Tian count from the replay start); the
  warm-up itself is uniform. The chosen action's probability under this ``mu`` is stored.
* **Target network**: hard copy of the online network every ``target_period`` frames of learning
  (``target_period * updates_per_step`` gradient updates).
* **Whose greedy policy**: every target uses the *target* network, both for the greedy actions
  (the oracle rollout's policy, the Retrace target policy) and for the bootstrap
  ``V(s) = max_a Q'(s, a)``. The target is then the H-step value of one fixed policy (greedy in
  ``Q'``) under its own value estimate, constant between target copies except for the
  simulator's randomness; ``H = 0`` is the DQN target ``r + gamma max_a Q'(s', a)`` exactly.

Every target is :func:`dimreturn.rl.estimators.expansion_target` (with ``max_a Q'`` as the
bootstrap) or :func:`dimreturn.rl.estimators.retrace_target` through :func:`greedy_retrace_target`
below (pure functions of small arrays, tested by hand).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from dimreturn.rl import estimators, replay as rb
from dimreturn.config import Config, DQNHyper
from dimreturn.envs.base import Env, tree_where
from dimreturn.rl.models import DynamicsModel, rollout
from dimreturn.rl.networks import Normalizer
from dimreturn.rl.train_utils import grad_stats

HUBER_DELTA = 1.0
OPTIMIZERS = ("adam", "rmsprop")


class PatchConv(nn.Module):
    """``nn.Conv(features, (k, k), strides=1, padding='VALID')`` (same parameters, same result)
    computed as one matmul over the input's ``k x k`` patches (im2col).

    Why: on a CPU, XLA's convolution weight-gradient for these tiny images is several times
    slower than the matmul form, and that gradient is most of the cost of a DQN update
    (``benchmarks/dqn.py speed``). The patches come from ``lax.conv_general_dilated_patches``:
    built from slices instead, XLA fuses them into the replay gather and then copies the whole
    replay buffer every frame.
    """

    features: int
    kernel_size: int = 3

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, C = self.kernel_size, x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, C, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        lead = x.shape[:-3]
        patches = jax.lax.conv_general_dilated_patches(  # features ordered (channel, row, column)
            x.reshape((-1,) + x.shape[-3:]), (k, k), (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        y = patches @ jnp.transpose(kernel, (2, 0, 1, 3)).reshape(C * k * k, self.features) + bias
        return y.reshape(lead + y.shape[1:])


class QNetwork(nn.Module):
    """MinAtar reference Q-network (Young & Tian 2019): ``[..., 10, 10, C] -> [..., A]``."""

    num_actions: int
    conv_features: int = 16
    hidden: int = 128

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = nn.relu(PatchConv(self.conv_features, 3)(obs))
        x = x.reshape(x.shape[:-3] + (-1,))
        x = nn.relu(nn.Dense(self.hidden)(x))
        return nn.Dense(self.num_actions)(x)


def make_optimizer(hp: DQNHyper) -> optax.GradientTransformation:
    if hp.optimizer == "adam":
        return optax.adam(hp.lr, eps=0.01 / 32)
    if hp.optimizer == "rmsprop":
        return optax.rmsprop(hp.lr, decay=0.95, eps=0.01, eps_in_sqrt=False, centered=True)
    raise ValueError(f"config field 'dqn.optimizer' = {hp.optimizer!r} is not allowed; allowed: "
                     f"{', '.join(OPTIMIZERS)}")


# ----- the targets, as pure functions of one sample ----------------------------------------------
def greedy_traces(q: jax.Array, actions: jax.Array, log_mu: jax.Array) -> jax.Array:
    """``min(1, pi(a|s) / mu(a|s))`` with ``pi`` greedy in ``q`` (``[T, A]``): 1 where the replayed
    action is greedy, 0 where it is not, so the trace is cut at the first non-greedy action."""
    pi = (jnp.argmax(q, -1) == actions).astype(q.dtype)
    mu = jnp.minimum(jnp.exp(log_mu), 1.0)  # a rounded-up probability must not shrink a trace
    return jnp.minimum(1.0, pi / mu)


def greedy_retrace_target(rewards: jax.Array, actions: jax.Array, log_mu: jax.Array, q_next: jax.Array,
                          terminated: jax.Array, truncated: jax.Array, gamma: float,
                          lam: float = 1.0) -> jax.Array:
    """Retrace target of ``Q(s_0, a_0)`` with the greedy target policy, tex ``eq:n_step_retrace``.

    Over a replayed window of ``H + 1`` transitions: ``rewards``, ``actions``, ``log_mu`` (the
    stored log-probability of each action under the epsilon-greedy behaviour), ``terminated``,
    ``truncated``: ``[H+1]``; ``q_next``: ``[H+1, A]`` the target network at each step's real
    next observation ``s_1..s_{H+1}``. ``Q'(s_t, a_t)``, ``pi(s_t)`` and ``V(s_t) = max_a Q'(s_t, a)``
    for ``t = 1..H`` are read off ``q_next[t-1]``: inside an episode ``s_t`` is the next
    observation of step ``t - 1``, and after an episode end the trace is zero, so whatever
    ``q_next`` says there is never used.
    """
    H = rewards.shape[0] - 1
    q_t = q_next[:H]
    q_taken = jnp.take_along_axis(q_t, actions[1:, None], -1)[:, 0]
    traces = greedy_traces(q_t, actions[1:], log_mu[1:])
    return estimators.retrace_target(rewards, q_taken, q_next.max(-1), traces, terminated, truncated,
                                     gamma, lam)


def unfused(tree: Any) -> Any:
    """The same values, through an identity matmul on each float leaf (exact for finite values).

    Why: the loop writes this frame's replay row right before the minibatch is gathered; when the
    gathered rows feed elementwise code (restoring simulator snapshots), XLA on a CPU fuses the
    row write into the gather and then copies every such replay field whole, every frame (the
    simulator snapshots of the whole replay, for critic expansion). A dot is never fused with its
    operands there.
    Integer and boolean leaves are small and stay as they are.
    """
    def one(x):
        if not jnp.issubdtype(x.dtype, jnp.floating) or x.ndim < 2:
            return x
        B = x.shape[0]
        return (jnp.eye(B, dtype=x.dtype) @ x.reshape(B, -1)).reshape(x.shape)
    return jax.tree_util.tree_map(one, tree)


# ----- the agent -----------------------------------------------------------------------------------
@struct.dataclass
class DQNState:
    online: Any
    target: Any
    opt: Any
    updates: jax.Array  # int32 gradient updates done (drives the hard target copies)


class DQNAgent:
    """DQN with ``config.expansion`` in ``none`` (H = 0), ``critic`` (oracle) or ``retrace``: an
    :class:`~dimreturn.rl.contracts.Agent`; its constructor is an :data:`~dimreturn.rl.contracts.AgentFactory`."""

    draws_model_keys = False

    def __init__(self, config: Config, env: Env, model: DynamicsModel):
        if not env.discrete:
            raise ValueError(f"DQN needs a discrete env, not {env.name!r}")
        self.config = config
        self.hp = config.dqn
        self.env = env
        self.model = model
        self.expansion = config.expansion
        self.horizon = config.horizon
        self.gamma = config.gamma
        if self.expansion == "critic" and not model.needs_snapshots:
            raise ValueError("DQN critic expansion needs the oracle (config.model = 'oracle')")
        if self.expansion == "critic":
            env.prepare_restore()
        self.num_actions = env.num_actions
        self.q_net = QNetwork(env.num_actions, self.hp.conv_features, self.hp.hidden)
        self.tx = make_optimizer(self.hp)
        self.replay_fields = {"snapshot": False, "next_snapshot": self.expansion == "critic"}
        self.window = self.horizon + 1 if self.expansion == "retrace" else 1
        self.target_period_updates = max(1, self.hp.target_period * self.hp.updates_per_step)

    # ----- initialisation and behaviour ------------------------------------------------------
    def init(self, key: jax.Array, obs_shape: tuple[int, ...]) -> DQNState:
        online = self.q_net.init(key, jnp.zeros(obs_shape))
        return DQNState(online, online, self.tx.init(online), jnp.int32(0))

    def q_values(self, params: Any, obs: jax.Array) -> jax.Array:
        return self.q_net.apply(params, obs)

    def epsilon(self, step: jax.Array) -> jax.Array:
        """Linear ``eps_start -> eps_end`` over ``eps_steps`` frames after the warm-up."""
        frac = jnp.clip((step - self.config.min_replay) / max(self.hp.eps_steps, 1), 0.0, 1.0)
        return jnp.asarray(self.hp.eps_start + frac * (self.hp.eps_end - self.hp.eps_start), jnp.float32)

    def _epsilon_greedy(self, q: jax.Array, eps: jax.Array, key: jax.Array):
        k_explore, k_action = jax.random.split(key)
        greedy = jnp.argmax(q, -1).astype(jnp.int32)
        action = jnp.where(jax.random.uniform(k_explore) < eps,
                           jax.random.randint(k_action, (), 0, self.num_actions), greedy)
        prob = eps / self.num_actions + (1.0 - eps) * (action == greedy)
        return action, {"log_prob": jnp.log(prob).astype(jnp.float32)}

    def random_act(self, key: jax.Array):
        """Warm-up: uniform actions, ``mu(a) = 1 / A``."""
        action = jax.random.randint(key, (), 0, self.num_actions)
        return action, {"log_prob": jnp.float32(-jnp.log(self.num_actions))}

    def act(self, state: DQNState, norm: Normalizer, obs: jax.Array, key: jax.Array, step: jax.Array):
        del norm
        return self._epsilon_greedy(self.q_values(state.online, obs), self.epsilon(step), key)

    def eval_act(self, state: DQNState, norm: Normalizer, obs: jax.Array, key: jax.Array) -> jax.Array:
        """Greedy (``eval_eps = 0``) or epsilon-greedy with ``eval_eps``."""
        del norm
        return self._epsilon_greedy(self.q_values(state.online, obs), jnp.float32(self.hp.eval_eps), key)[0]

    # ----- critic targets --------------------------------------------------------------------
    def greedy_policy(self, params: Any):
        """The rollout policy ``argmax_a Q(s, a)`` (no entropy bonus: ``alpha = 0``)."""
        def policy(obs, key):
            del key
            return jnp.argmax(self.q_values(params, obs), -1).astype(jnp.int32), jnp.zeros(())
        return policy

    def policy(self, state: DQNState, norm: Normalizer):
        """Greedy in the online network (:meth:`dimreturn.rl.contracts.Agent.policy`; observations
        unnormalised, as everywhere in DQN)."""
        del norm
        return self.greedy_policy(state.online)

    def target_policy(self, state: DQNState, norm: Normalizer):
        """Greedy in the target network, which every target follows
        (:meth:`dimreturn.rl.contracts.Agent.target_policy`)."""
        del norm
        return self.greedy_policy(state.target)

    def target_q(self, state: DQNState, norm: Normalizer, obs: jax.Array, action: jax.Array) -> jax.Array:
        """``Q'(s, a)`` of the target network (:meth:`dimreturn.rl.contracts.Agent.target_q`)."""
        del norm
        return jnp.take_along_axis(self.q_values(state.target, obs), action[..., None], -1)[..., 0]

    def target_value(self, state: DQNState, norm: Normalizer, obs: jax.Array, key: jax.Array) -> jax.Array:
        """``max_a Q'(s, a)`` (:meth:`dimreturn.rl.contracts.Agent.target_value`)."""
        del norm, key
        return self.q_values(state.target, obs).max(-1)

    def oracle_rollouts(self, target: Any, batch: Any, key: jax.Array):
        """``H`` oracle steps of the greedy policy from each replayed real next state ``s_1``
        (restored from its snapshot with fresh simulator randomness; frozen if ``s_1`` is terminal)."""
        B = batch["reward"].shape[0]
        k_start, k_roll = jax.random.split(key)
        snapshots = unfused(batch["next_snapshot"])
        starts = jax.vmap(self.model.start)(snapshots, batch["next_obs"], jax.random.split(k_start, B))
        policy = self.greedy_policy(target)
        return jax.vmap(lambda s, o, d, k: rollout(self.model, None, s, o, policy, self.horizon, k, done=d))(
            starts, batch["next_obs"], batch["terminated"], jax.random.split(k_roll, B))

    def critic_target(self, state: DQNState, model: Any, norm: Normalizer, batch: Any, key: jax.Array
                      ) -> tuple[jax.Array, jax.Array]:
        """Stop-gradient targets ``[B]`` of the replayed ``(s_0, a_0)`` (windows ``[B, H+1]`` for
        Retrace) from the target network ``state.target``, and their particle variance: zero, one
        rollout per target (:meth:`dimreturn.rl.contracts.Agent.critic_target`). ``model``: unused (the
        oracle has no parameters); ``norm`` only passes through to :meth:`target_value`, which feeds
        observations as they are."""
        del model
        target = state.target
        B = batch["reward"].shape[0]
        if self.expansion == "retrace":
            q_next = self.q_values(target, batch["next_obs"])  # [B, H+1, A]
            y = jax.vmap(greedy_retrace_target, (0, 0, 0, 0, 0, 0, None, None))(
                batch["reward"], batch["action"], batch["log_prob"], q_next, batch["terminated"],
                batch["truncated"], self.gamma, self.hp.retrace_lambda)
            return y, jnp.zeros(B)
        if self.expansion == "critic":
            ro = self.oracle_rollouts(target, batch, key)
            rewards, ended, last_obs = ro.rewards, ro.terminated, ro.obs[:, -1]
        else:  # plain DQN: no model steps
            rewards, ended, last_obs = jnp.zeros((B, 0)), jnp.zeros((B, 0), bool), batch["next_obs"]
        v_last = self.target_value(state, norm, last_obs, key)  # V(s_{H+1}) = max_a Q'(s_{H+1}, a)
        y = jax.vmap(estimators.expansion_target, (0, 0, 0, 0, 0, None))(
            batch["reward"], batch["terminated"], rewards, ended, v_last, self.gamma)
        return y, jnp.zeros(B)

    def _loss(self, online: Any, first: Any, y: jax.Array):
        q = jnp.take_along_axis(self.q_values(online, first["obs"]), first["action"][:, None], -1)[:, 0]
        return optax.huber_loss(q, y, delta=HUBER_DELTA).mean(), q

    # ----- one gradient update ---------------------------------------------------------------
    def update(self, state: DQNState, model: Any, norm: Normalizer, replay: rb.Replay, key: jax.Array,
               step: jax.Array):
        """One minibatch TD update (one per collected frame), then the hard target copy if due.
        ``model``: the model's parameters (``None``: the oracle needs none)."""
        k_batch, k_target = jax.random.split(key)
        windows = rb.sample_windows(replay, k_batch, self.config.batch_size, self.window)
        first = jax.tree_util.tree_map(lambda x: x[:, 0], windows)
        batch = windows if self.expansion == "retrace" else first
        y = jax.lax.stop_gradient(self.critic_target(state, model, norm, batch, k_target)[0])
        (loss, q), grads = jax.value_and_grad(self._loss, has_aux=True)(state.online, first, y)
        upd, opt = self.tx.update(grads, state.opt, state.online)
        online = optax.apply_updates(state.online, upd)
        updates = state.updates + 1
        target = tree_where(updates % self.target_period_updates == 0, online, state.target)
        metrics = dict(critic_loss=loss, q_mean=q.mean(), target_mean=y.mean(), target_var=y.var(),
                       epsilon=self.epsilon(step))
        metrics.update({f"critic_grad_{k}": v for k, v in grad_stats(grads).items()})
        return DQNState(online, target, opt, updates), metrics
