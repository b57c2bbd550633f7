"""SAC and DDPG with critic expansion, actor expansion and Retrace: one agent family.

SAC and DDPG differ only where the paper says they do (the policy kind and the entropy
term): SAC has a tanh-Gaussian policy, a learned temperature (target entropy
``-0.5 |A|``) and is evaluated with its stochastic policy; DDPG has a deterministic policy,
``alpha = 0``, exploration noise before the tanh, target networks for both actor and critic,
and is evaluated with its mean action. Every target and objective is
:func:`dimreturn.rl.estimators.n_step_return` or :func:`dimreturn.rl.estimators.retrace_target`.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from dimreturn.rl import estimators, replay as rb
from dimreturn.config import Config
from dimreturn.envs.base import Env
from dimreturn.rl.models import DynamicsModel, rollout
from dimreturn.rl.networks import MLP, GaussianPolicy, Normalizer, TwinQ, tanh_log_prob
from dimreturn.rl.train_utils import grad_stats, soft_update


@struct.dataclass
class Params:
    policy: Any
    critic: Any
    target_critic: Any
    target_policy: Any  # DDPG only (None for SAC)
    log_alpha: jax.Array


@struct.dataclass
class AgentState:
    params: Params
    policy_opt: Any
    critic_opt: Any
    alpha_opt: Any


class ContinuousAgent:
    """SAC (``config.agent == 'sac'``) or DDPG (``'ddpg'``) with the configured expansion: an
    :class:`~dimreturn.rl.contracts.Agent`.

    Its constructor is an :data:`~dimreturn.rl.contracts.AgentFactory`. Public helpers of the
    targets and objectives (the Q3, probe and appendix-A analyses and the tests use them):
    :meth:`dist`, :meth:`target_action`, :meth:`policy_action`, :meth:`value`,
    :meth:`retrace_target`, :meth:`critic_loss`, :meth:`actor_loss`.
    """

    draws_model_keys = True

    def __init__(self, config: Config, env: Env, model: DynamicsModel):
        self.config = config
        self.hp = config.continuous
        self.env = env
        self.model = model
        self.sac = config.agent == "sac"
        self.expansion = config.expansion
        self.horizon = config.horizon
        self.particles = config.particles
        self.gamma = config.gamma
        A = env.action_size
        self.action_size = A
        self.target_entropy = self.hp.target_entropy_scale * A
        if self.sac:
            self.policy_net = GaussianPolicy(self.hp.hidden, A)
        else:
            self.policy_net = MLP(self.hp.hidden, A)
        self.critic_net = TwinQ(self.hp.hidden)
        self.policy_tx = optax.adam(self.hp.actor_lr)
        self.critic_tx = optax.adam(self.hp.critic_lr)
        self.alpha_tx = optax.adam(self.hp.alpha_lr)
        # Snapshots its rollouts restart the simulator from (the costly part of a replay row).
        self.replay_fields = {"snapshot": self.expansion == "actor" and model.needs_snapshots,
                              "next_snapshot": self.expansion == "critic" and model.needs_snapshots}
        self.window = self.horizon + 1 if self.expansion == "retrace" else 1

    # ----- initialisation -----------------------------------------------------------------
    def init(self, key: jax.Array, obs_shape: tuple[int, ...]) -> AgentState:
        k_pi, k_q, _ = jax.random.split(key, 3)  # the third is the model's (Train.init)
        obs = jnp.zeros(obs_shape)
        act = jnp.zeros((self.action_size,))
        policy = self.policy_net.init(k_pi, obs)
        critic = self.critic_net.init(k_q, obs, act)
        log_alpha = jnp.log(jnp.asarray(self.hp.alpha_init if self.sac else 1.0, jnp.float32))
        params = Params(policy, critic, critic, None if self.sac else policy, log_alpha)
        return AgentState(params, self.policy_tx.init(policy), self.critic_tx.init(critic),
                          self.alpha_tx.init(log_alpha))

    def alpha(self, params: Params) -> jax.Array:
        return jnp.exp(params.log_alpha) if self.sac else jnp.zeros(())

    # ----- the policy ---------------------------------------------------------------------
    def dist(self, policy_params: Any, nobs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Pre-tanh mean and std. DDPG's behaviour is its mean plus fixed Gaussian noise."""
        if self.sac:
            return self.policy_net.apply(policy_params, nobs)
        mean = self.policy_net.apply(policy_params, nobs)
        return mean, jnp.full_like(mean, self.hp.exploration_noise)

    def sample(self, policy_params: Any, nobs: jax.Array, key: jax.Array
               ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Behaviour sample: (action, pre-tanh action, log-prob), reparameterised."""
        return self._draw(*self.dist(policy_params, nobs), key)

    @staticmethod
    def _draw(mean: jax.Array, std: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        raw = mean + std * jax.random.normal(key, mean.shape)
        return jnp.tanh(raw), raw, tanh_log_prob(mean, std, raw)

    def random_act(self, key: jax.Array):
        """Warm-up: uniform actions; their pre-tanh value and density in action space."""
        action = jax.random.uniform(key, (self.action_size,), minval=-1.0, maxval=1.0)
        raw = jnp.arctanh(jnp.clip(action, -1.0 + 1e-6, 1.0 - 1e-6))
        return action, {"raw_action": raw, "log_prob": jnp.float32(-self.action_size * jnp.log(2.0))}

    def act(self, state: AgentState, norm: Normalizer, obs: jax.Array, key: jax.Array, step: jax.Array):
        del step
        action, raw, log_prob = self.sample(state.params.policy, norm(obs), key)
        return action, {"raw_action": raw, "log_prob": log_prob}

    def eval_act(self, state: AgentState, norm: Normalizer, obs: jax.Array, key: jax.Array) -> jax.Array:
        """SAC: the stochastic policy; DDPG: the mean (as the authors evaluated)."""
        if self.sac:
            return self.sample(state.params.policy, norm(obs), key)[0]
        return jnp.tanh(self.policy_net.apply(state.params.policy, norm(obs)))

    def target_dist(self, params: Params, nobs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Pre-tanh mean and std of the policy that targets evaluate (DDPG: the target policy's)."""
        return self.dist(params.policy if self.sac else params.target_policy, nobs)

    def target_action(self, params: Params, nobs: jax.Array, key: jax.Array, dist=None
                      ) -> tuple[jax.Array, jax.Array]:
        """Action and entropy bonus of the policy that targets evaluate; ``dist``: its
        :meth:`target_dist` at ``nobs`` where the caller has it already."""
        mean, std = self.target_dist(params, nobs) if dist is None else dist
        if self.sac:
            a, _, logp = self._draw(mean, std, key)
            return a, -self.alpha(params) * logp
        return jnp.tanh(mean), jnp.zeros(nobs.shape[:-1])

    def policy_action(self, params: Params, nobs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Action and entropy bonus of the current policy without exploration noise: SAC a
        sample of its policy with ``-alpha log pi(a|s)``, DDPG the online policy's mean, no bonus."""
        if self.sac:
            return self.target_action(params, nobs, key)
        return jnp.tanh(self.policy_net.apply(params.policy, nobs)), jnp.zeros(nobs.shape[:-1])

    def policy(self, state: AgentState, norm: Normalizer):
        """:meth:`policy_action` as a rollout takes it (:meth:`dimreturn.rl.contracts.Agent.policy`)."""
        return lambda obs, key: self.policy_action(state.params, norm(obs), key)

    def target_policy(self, state: AgentState, norm: Normalizer):
        """:meth:`target_action` as a rollout takes it (:meth:`dimreturn.rl.contracts.Agent.target_policy`)."""
        return lambda obs, key: self.target_action(state.params, norm(obs), key)

    def value(self, params: Params, critic: Any, norm: Normalizer, obs: jax.Array, key: jax.Array) -> jax.Array:
        """``V(s) = min_i Q_i(s, a) - alpha log pi(a|s)``, one action sample (``eq:n_step_q``)."""
        nobs = norm(obs)
        a, ent = self.target_action(params, nobs, key)
        return self.critic_net.apply(critic, nobs, a).min(-1) + ent

    def target_q(self, state: AgentState, norm: Normalizer, obs: jax.Array, action: jax.Array) -> jax.Array:
        """``min_i Q'_i(s, a)`` (:meth:`dimreturn.rl.contracts.Agent.target_q`)."""
        return self.critic_net.apply(state.params.target_critic, norm(obs), action).min(-1)

    def target_value(self, state: AgentState, norm: Normalizer, obs: jax.Array, key: jax.Array) -> jax.Array:
        """:meth:`value` of the target critic (:meth:`dimreturn.rl.contracts.Agent.target_value`)."""
        return self.value(state.params, state.params.target_critic, norm, obs, key)

    # ----- critic targets -----------------------------------------------------------------
    def critic_target(self, state: AgentState, model: Any, norm: Normalizer, batch: Any, key: jax.Array):
        """Stop-gradient targets ``[B]`` for the replayed ``(s_0, a_0)``, and their particle variance
        (:meth:`dimreturn.rl.contracts.Agent.critic_target`)."""
        params = state.params
        B = batch["reward"].shape[0]
        if self.expansion == "retrace":
            return self.retrace_target(params, norm, batch, key), jnp.zeros(B)
        if self.expansion != "critic":  # plain SAC/DDPG target, eq:max_ent_critic_loss
            v = self.target_value(state, norm, batch["next_obs"], key)
            y = jax.vmap(estimators.expansion_target, (0, 0, 0, 0, 0, None, 0))(
                batch["reward"], batch["terminated"], jnp.zeros((B, 0)), jnp.zeros((B, 0), bool), v, self.gamma,
                jnp.zeros((B, 0)))
            return y, jnp.zeros(B)
        # Critic expansion, eq:h_step_critic_loss: H model steps from the real s_1.
        k_start, k_roll = jax.random.split(key)
        starts = jax.vmap(self.model.start)(batch.get("next_snapshot"), batch["next_obs"],
                                            jax.random.split(k_start, B))
        policy = self.target_policy(state, norm)

        def one(start, obs0, r0, d0, k):
            def particle(kp):
                k_ro, k_v = jax.random.split(kp)
                ro = rollout(self.model, model, start, obs0, policy, self.horizon, k_ro, done=d0)
                boot = self.target_value(state, norm, ro.obs[-1], k_v)
                return estimators.expansion_target(r0, d0, ro.rewards, ro.terminated, boot, self.gamma,
                                                   ro.entropies)
            ys = jax.vmap(particle)(jax.random.split(k, self.particles))
            return ys.mean(), ys.var()

        y, pvar = jax.vmap(one)(starts, batch["next_obs"], batch["reward"], batch["terminated"],
                                jax.random.split(k_roll, B))
        return y, pvar

    def retrace_target(self, params: Params, norm: Normalizer, w: Any, key: jax.Array) -> jax.Array:
        """Retrace over replayed windows ``[B, H+1]`` (eq:n_step_retrace).

        One policy pass and one target-critic pass per window: both read ``s_t`` (``t = 1..H+1``)
        from the real next observations ``next_obs[t-1]``, for ``V(s_t)`` and, ``t <= H``, for the
        replayed ``Q'(s_t, a_t)`` and ``pi(a_t|s_t)``. ``next_obs[t-1]`` is ``obs[t]`` wherever
        the trace reaches ``t``; the two differ only after an episode end, where ``c_t = 0`` and
        ``Q'(s_t, a_t)`` is not used.
        """
        H = self.horizon
        nobs = norm(w["next_obs"])  # s_1..s_{H+1}
        mean, std = dist = self.target_dist(params, nobs)
        a, ent = self.target_action(params, nobs, key, dist)
        q = self.critic_net.apply(params.target_critic, jnp.concatenate([nobs, nobs[:, :H]], 1),
                                  jnp.concatenate([a, w["action"][:, 1:]], 1)).min(-1)
        v, q = q[:, :H + 1] + ent, q[:, H + 1:]  # V(s_1..s_{H+1}), Q'(s_1..s_H, a_1..a_H)
        log_pi = tanh_log_prob(mean[:, :H], std[:, :H], w["raw_action"][:, 1:])
        traces = jnp.exp(jnp.minimum(0.0, log_pi - w["log_prob"][:, 1:]))
        return jax.vmap(estimators.retrace_target, (0, 0, 0, 0, 0, 0, None, None))(
            w["reward"], q, v, traces, w["terminated"], w["truncated"], self.gamma, self.hp.retrace_lambda)

    def critic_loss(self, critic: Any, state: AgentState, model: Any, norm: Normalizer, batch: Any,
                    key: jax.Array):
        """``0.5 E[(Q_i(s, a) - y)^2]`` over both heads of ``critic``, ``y`` the
        :meth:`critic_target` of ``state`` (carrying no gradient): ``eq:max_ent_critic_loss``,
        ``eq:h_step_critic_loss`` of arXiv 2412.20537, or Retrace's. Returns the loss and ``(y,
        particle variance)``."""
        y, pvar = jax.lax.stop_gradient(self.critic_target(state, model, norm, batch, key))
        first = jax.tree_util.tree_map(lambda x: x[:, 0], batch) if self.expansion == "retrace" else batch
        q = self.critic_net.apply(critic, norm(first["obs"]), first["action"])
        return 0.5 * jnp.mean(jnp.square(q - y[:, None])), (y, pvar)

    # ----- actor objective ----------------------------------------------------------------
    def _actor_policy(self, policy_params: Any, alpha: jax.Array, norm: Normalizer):
        """The differentiable policy of the actor objective: (action, entropy bonus)."""
        if self.sac:
            def act(obs, k):
                a, _, logp = self.sample(policy_params, norm(obs), k)
                return a, -alpha * logp
        else:
            def act(obs, k):
                del k
                return jnp.tanh(self.policy_net.apply(policy_params, norm(obs))), jnp.zeros(())
        return act

    def actor_loss(self, policy_params: Any, params: Params, model: Any, norm: Normalizer,
                   batch: Any, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Minus the actor objective ``Q^H(s, a) - alpha log pi(a|s)``, ``a ~ pi`` reparameterised,
        of ``policy_params`` (the other networks and the temperature from ``params``); returns it
        and ``log pi(a|s)`` at the replayed states (the temperature's update reads it).

        tex ``eq:max_ent_actor_loss`` (H = 0) and ``eq:h_step_actor_loss`` (actor expansion): the
        gradient flows through ``H`` model steps from the replayed ``s_0`` (through the physics
        for the oracle), with the online critic at ``s_H``; as in the authors' code the expanded
        objective is divided by ``H + 1``. DDPG: deterministic ``a = mu(s)``, no entropy.
        """
        alpha = self.alpha(params)
        act = self._actor_policy(policy_params, alpha, norm)

        def value(obs, k):  # (Q(s, a) - alpha log pi(a|s), log pi(a|s)), a ~ pi(s)
            if self.sac:
                a, _, logp = self.sample(policy_params, norm(obs), k)
            else:
                a, logp = act(obs, k)[0], jnp.zeros(())
            return self.critic_net.apply(params.critic, norm(obs), a).min(-1) - alpha * logp, logp

        B = batch["obs"].shape[0]
        k_start, k_roll, k_logp = jax.random.split(key, 3)
        if self.expansion != "actor":
            objective, logp = jax.vmap(value)(batch["obs"], jax.random.split(k_roll, B))
            return -objective.mean(), logp

        starts = jax.vmap(self.model.start)(batch.get("snapshot"), batch["obs"], jax.random.split(k_start, B))

        def one(start, obs0, k):
            def particle(kp):
                k_ro, k_v = jax.random.split(kp)
                ro = rollout(self.model, model, start, obs0, act, self.horizon, k_ro)
                return estimators.n_step_return(ro.rewards, ro.entropies, ro.terminated,
                                                value(ro.obs[-1], k_v)[0], self.gamma)
            return jax.vmap(particle)(jax.random.split(k, self.particles)).mean()

        objective = jax.vmap(one)(starts, batch["obs"], jax.random.split(k_roll, B))
        # log pi(a|s) at the replayed states, for the temperature update.
        logp = jax.lax.stop_gradient(self.sample(policy_params, norm(batch["obs"]), k_logp)[2])
        return -objective.mean() / (self.horizon + 1), logp

    # ----- one gradient update ------------------------------------------------------------
    def update(self, state: AgentState, model: Any, norm: Normalizer, replay: rb.Replay, key: jax.Array,
               step: jax.Array):
        """Critic, actor, temperature and target updates on one minibatch (one per transition);
        ``model``: the dynamics model's parameters that the expansion's rollouts read.

        All three losses see the parameters from before this update (the actor's objective the
        old critic and temperature); then all are stepped. So do the authors' code and brax's SAC
        (``brax.training.agents.sac`` 0.14.2), and the two gradients are independent of each other.
        """
        del step
        k_batch, k_target, k_actor = jax.random.split(key, 3)
        B = self.config.batch_size
        windows = rb.sample_windows(replay, k_batch, B, self.window)
        batch = jax.tree_util.tree_map(lambda x: x[:, 0], windows)
        p = state.params
        metrics = {}

        # Critic, eq:max_ent_critic_loss / eq:h_step_critic_loss.
        target_in = windows if self.expansion == "retrace" else batch
        (critic_loss, (y, pvar)), cg = jax.value_and_grad(self.critic_loss, has_aux=True)(
            p.critic, state, model, norm, target_in, k_target)

        # Actor, eq:max_ent_actor_loss / eq:h_step_actor_loss.
        (actor_loss, logp), ag = jax.value_and_grad(self.actor_loss, has_aux=True)(
            p.policy, p, model, norm, batch, k_actor)
        upd, policy_opt = self.policy_tx.update(ag, state.policy_opt)
        c_upd, critic_opt = self.critic_tx.update(cg, state.critic_opt)

        # Temperature (SAC), brax form ``alpha (-log pi(a|s) - target entropy)`` with log pi of the
        # actor's own samples (same policy parameters, so no second forward pass).
        alpha_opt = state.alpha_opt
        if self.sac:
            def alpha_loss_fn(log_alpha):
                return jnp.mean(jnp.exp(log_alpha) * jax.lax.stop_gradient(-logp - self.target_entropy))

            alpha_loss, g = jax.value_and_grad(alpha_loss_fn)(p.log_alpha)
            a_upd, alpha_opt = self.alpha_tx.update(g, state.alpha_opt)
            p = p.replace(log_alpha=optax.apply_updates(p.log_alpha, a_upd))
            metrics.update(alpha_loss=alpha_loss, alpha=self.alpha(p))
        p = p.replace(policy=optax.apply_updates(p.policy, upd), critic=optax.apply_updates(p.critic, c_upd))

        # Targets (DDPG: both networks, same tau).
        p = p.replace(target_critic=soft_update(p.target_critic, p.critic, self.hp.tau))
        if not self.sac:
            p = p.replace(target_policy=soft_update(p.target_policy, p.policy, self.hp.tau))

        metrics.update(critic_loss=critic_loss, actor_loss=actor_loss, target_mean=y.mean(), target_var=y.var(),
                       target_particle_var=pvar.mean())
        metrics.update({f"critic_grad_{k}": v for k, v in grad_stats(cg).items()})
        metrics.update({f"actor_grad_{k}": v for k, v in grad_stats(ag).items()})
        new = state.replace(params=p, policy_opt=policy_opt, critic_opt=critic_opt, alpha_opt=alpha_opt)
        return new, metrics
