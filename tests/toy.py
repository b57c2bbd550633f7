"""A tiny differentiable env implementing the adapter, for tests that need hand-checkable dynamics.

Linear point mass: ``s' = A s + B a``, reward ``-|s'|^2 - 0.1|a|^2``, terminated when
``|s'_0| > limit``. Snapshots are the state itself (plus t and key), so restore is trivially exact.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dimreturn.envs.base import Env, EnvState, Snapshot


class LinearEnv(Env):
    name = "linear"
    discrete = False
    num_actions = 0
    backend = "toy"

    def __init__(self, dim=3, action_size=2, action_repeat=1, episode_steps=50, limit=3.0, seed=0):
        k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
        self.A = 0.9 * jnp.eye(dim) + 0.05 * jax.random.normal(k1, (dim, dim))  # stable
        self.B = 0.5 * jax.random.normal(k2, (dim, action_size))
        self.obs_shape = (dim,)
        self.action_size = action_size
        self.action_repeat = action_repeat
        self.episode_steps = episode_steps
        self.limit = limit

    def reset(self, key):
        s = jax.random.uniform(key, self.obs_shape, minval=-0.5, maxval=0.5)
        return EnvState(sim=s, obs=s, reward=jnp.zeros(()), terminated=jnp.zeros((), bool),
                        truncated=jnp.zeros((), bool), t=jnp.int32(0), key=key)

    def sim_step(self, s, a):
        s2 = self.A @ s + self.B @ a
        return s2, -jnp.sum(s2**2) - 0.1 * jnp.sum(a**2)

    def step(self, state, action):
        def sub(carry, _):
            s, r, done = carry
            s2, ri = self.sim_step(s, action)
            term = jnp.abs(s2[0]) > self.limit
            s2 = jnp.where(done, s, s2)
            return (s2, r + jnp.where(done, 0.0, ri), done | term), None

        (s, r, term), _ = jax.lax.scan(sub, (state.sim, jnp.zeros(()), jnp.zeros((), bool)), None,
                                       length=self.action_repeat)
        t = state.t + 1
        return EnvState(sim=s, obs=s, reward=r, terminated=term,
                        truncated=(t >= self.episode_steps) & ~term, t=t, key=state.key)

    def snapshot(self, state):
        return Snapshot(sim=state.sim, t=state.t, key=state.key, terminated=state.terminated)

    def restore(self, snap):
        return EnvState(sim=snap.sim, obs=snap.sim, reward=jnp.zeros(()), terminated=snap.terminated,
                        truncated=jnp.zeros((), bool), t=snap.t, key=snap.key)

    def termination_fn(self, obs, action, next_obs):
        return jnp.abs(next_obs[..., 0]) > self.limit


class ToyModel:
    """A learned linear model ``s' = W [s, a]`` behind :class:`dimreturn.rl.contracts.DynamicsModel`,
    trained by one gradient step at pretraining and at each fit. Its parameters count the fits
    and mark the pretraining, its optimiser state counts the gradient steps, and it asks the
    replay to keep the snapshot of ``s`` (``replay_fields``): a test sees every lifecycle call.
    Its constructor is a :data:`dimreturn.rl.contracts.ModelFactory` (of the config and schedule it
    reads nothing)."""

    needs_snapshots = False
    learned = True
    replay_fields = {"snapshot": True}

    def __init__(self, config, env: LinearEnv, schedule, lr: float = 0.05, batch: int = 16):
        del config, schedule
        self.env, self.lr, self.batch = env, lr, batch

    def init(self, key, obs_shape, action_size):
        del key
        d = obs_shape[0]
        params = {"W": jnp.zeros((d, d + action_size)), "pretrained": jnp.zeros(()), "fits": jnp.zeros(())}
        return params, jnp.int32(0)

    def start(self, snapshot, obs, key):
        del snapshot, key
        return obs

    def step(self, params, state, action, key):
        del key
        nxt = params["W"] @ jnp.concatenate([state, action])
        return nxt, nxt, -jnp.sum(nxt**2) - 0.1 * jnp.sum(action**2), jnp.abs(nxt[0]) > self.env.limit

    def _loss(self, W, batch):
        x = jnp.concatenate([batch["obs"], batch["action"]], axis=-1)
        return jnp.mean(jnp.square(x @ W.T - batch["next_obs"]))

    def _sgd(self, params, replay, key):
        from dimreturn.rl import replay as rb

        W = params["W"] - self.lr * jax.grad(self._loss)(params["W"], rb.sample(replay, key, self.batch))
        return {**params, "W": W}

    def pretrain(self, params, opt, norm, replay, key):
        del norm
        return {**self._sgd(params, replay, key), "pretrained": jnp.ones(())}, opt + 1

    def fit(self, params, opt, norm, replay, key, step):
        del norm, step
        return {**self._sgd(params, replay, key), "fits": params["fits"] + 1}, opt + 1, {}

    def metrics(self, params, norm, replay, key):
        from dimreturn.rl import replay as rb

        del norm
        return {"toy_model_mse": self._loss(params["W"], rb.sample(replay, key, 64)),
                "toy_model_fits": params["fits"], "toy_model_pretrained": params["pretrained"]}


class ToyAgent:
    """A linear critic ``Q(s) = w . s`` behind :class:`dimreturn.rl.contracts.Agent`: uniform
    behaviour, the zero action in evaluation, and one TD step per update toward the H-step
    target through the model (:func:`dimreturn.rl.estimators.expansion_target`). Its constructor is
    a :data:`dimreturn.rl.contracts.AgentFactory` (``functools.partial`` sets the rest); of the
    config it reads nothing."""

    replay_fields = {"next_snapshot": False}
    window = 1
    draws_model_keys = False

    def __init__(self, config, env: LinearEnv, model, horizon: int = 2, gamma: float = 0.9, lr: float = 0.01):
        del config
        self.env, self.model, self.horizon, self.gamma, self.lr = env, model, horizon, gamma, lr

    def init(self, key, obs_shape):
        del key
        return {"w": jnp.zeros(obs_shape)}

    def random_act(self, key):
        A = self.env.action_size
        return (jax.random.uniform(key, (A,), minval=-1.0, maxval=1.0),
                {"log_prob": jnp.float32(-A * jnp.log(2.0))})

    def act(self, state, norm, obs, key, step):
        del state, norm, obs, step
        return self.random_act(key)

    def eval_act(self, state, norm, obs, key):
        del state, norm, obs, key
        return jnp.zeros((self.env.action_size,))

    def policy(self, state, norm):
        """The zero action, no entropy bonus (evaluation's; behaviour is uniform)."""
        del state, norm
        return lambda obs, key: (jnp.zeros((self.env.action_size,)), jnp.zeros(()))

    target_policy = policy

    def target_q(self, state, norm, obs, action):
        """The linear critic, whatever the action (it has no target copy)."""
        del norm, action
        return obs @ state["w"]

    def target_value(self, state, norm, obs, key):
        del norm, key
        return obs @ state["w"]

    def critic_target(self, state, model, norm, batch, key):
        """``[B]`` H-step targets: the replayed transition, then ``H`` model steps of the zero
        policy; one particle (variance zero)."""
        from dimreturn.rl.estimators import expansion_target
        from dimreturn.rl.models import rollout

        policy = self.target_policy(state, norm)

        def one(obs1, r0, d0, k):
            ro = rollout(self.model, model, self.model.start(None, obs1, k), obs1, policy, self.horizon, k, done=d0)
            return expansion_target(r0, d0, ro.rewards, ro.terminated, self.target_value(state, norm, ro.obs[-1], k),
                                    self.gamma)

        B = batch["reward"].shape[0]
        y = jax.vmap(one)(batch["next_obs"], batch["reward"], batch["terminated"], jax.random.split(key, B))
        return y, jnp.zeros(B)

    def update(self, state, model, norm, replay, key, step):
        from dimreturn.rl import replay as rb

        del step
        k_batch, k_target = jax.random.split(key)
        batch = rb.sample(replay, k_batch, 16)
        y = jax.lax.stop_gradient(self.critic_target(state, model, norm, batch, k_target)[0])
        loss, g = jax.value_and_grad(lambda w: jnp.mean(jnp.square(batch["obs"] @ w - y)))(state["w"])
        return {"w": state["w"] - self.lr * g}, {"critic_loss": loss, "critic_grad_mean": g.mean(),
                                                 "target_mean": y.mean()}
