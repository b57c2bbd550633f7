"""Peer baseline: rejax's DQN (``rejax.DQN``) on gymnax MinAtar, thin CLI runner.

Run with the peer venv::

    /work/peers/rejax/bin/python benchmarks/peers/rejax_dqn.py --env Breakout-MinAtar \
        --frames 50000 --seed 0

Prints one line ``RESULT {json}`` (frames/s and wall seconds exclude the XLA compile: the whole
rejax training program, a ``lax.scan`` over eval periods, is compiled ahead with
``jax.jit(...).lower(...).compile()`` and timed separately).

Compatibility shim (why ``GymnaxV0Step`` exists): rejax 0.1.3 (latest on PyPI) unpacks the old
gymnax 0.0.x step API, ``obs, state, reward, done, info = env.step(...)``, in DQN's
``collect_transitions`` and in ``rejax.evaluate``; gymnax 1.0 returns six values
``(obs, state, reward, terminated, truncated, info)``, so unwrapped it fails at trace time with
``ValueError: too many values to unpack (expected 5)``. The shim wraps the gymnax env and
returns ``done = terminated | truncated``, exactly what gymnax 0.0.x returned as ``done``.

Settings mapped onto rejax's DQN fields:
* one env, one gradient update per frame (``num_envs=1``, ``num_epochs=1``) once
  ``global_step > fill_buffer`` (replay start, uniform random actions before it);
* ``target_update_freq`` frames between *hard* target copies (``polyak=0``);
* epsilon linear ``eps_start -> eps_end`` over ``--eps-frames`` frames counted from frame 0
  (``exploration_fraction = eps_frames / frames``);
* ``ddqn=False`` (vanilla DQN max target) unless ``--ddqn``; no reward/obs normalisation;
  no gradient clipping (rejax default ``max_grad_norm=inf``).
Fixed inside rejax, not settable: Adam with optax's default eps (1e-8); replay minibatch drawn
*without replacement* via ``jax.random.choice(..., replace=False, p=mask)`` over the whole buffer
(a costly op per update, part of the peer's speed); evaluation is 128 episodes with
epsilon 0.005 every ``eval_freq`` frames plus one before training, capped at
``max_steps_in_episode``.
Network: ``--network conv`` (default) is the MinAtar reference Q-network of Young & Tian (2019),
Conv 16 3x3 stride 1 VALID + ReLU, Dense 128 + ReLU, Dense |A| -- the architecture our DQN
uses; ``--network mlp`` is rejax's own default (MLP 64x64 swish).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="Breakout-MinAtar", help="gymnax env id")
    p.add_argument("--frames", type=int, default=50_000, help="total env frames (agent steps)")
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--replay-start", type=int, default=5_000,
                   help="frames of uniform random actions before updates start")
    p.add_argument("--target-update", type=int, default=1_000, help="frames between hard copies")
    p.add_argument("--lr", type=float, default=2.5e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--eps-start", type=float, default=1.0)
    p.add_argument("--eps-end", type=float, default=0.1)
    p.add_argument("--eps-frames", type=int, default=100_000)
    p.add_argument("--eval-freq", type=int, default=None,
                   help="frames between evals (default: frames/10, at least 1000)")
    p.add_argument("--max-steps-in-episode", type=int, default=10_000,
                   help="gymnax truncation / eval cap (gymnax MinAtar default is 1000)")
    p.add_argument("--network", choices=["conv", "mlp"], default="conv")
    p.add_argument("--ddqn", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.eval_freq is None:
        args.eval_freq = max(args.frames // 10, 1000)
    return args


class GymnaxV0Step:
    """Presents a gymnax>=1.0 env with the 0.0.x step signature that rejax 0.1.3 expects."""

    def __init__(self, env):
        self._env = env

    def __getattr__(self, name):
        if name.startswith("__") or name == "_env":  # copy/pickle probes before __init__
            raise AttributeError(name)
        return getattr(self._env, name)

    def __deepcopy__(self, memo):  # rejax deep-copies its config; gymnax envs are stateless
        return self

    def reset(self, key, params=None):
        return self._env.reset(key, params)

    def step(self, key, state, action, params=None):
        out = self._env.step(key, state, action, params)
        if len(out) == 5:  # already old API
            return out
        obs, state, reward, terminated, truncated, info = out
        return obs, state, reward, terminated | truncated, info

    # rejax marks env as a static (non-pytree) field and hashes it for jit static args
    def __hash__(self):
        return hash((type(self), id(self._env)))

    def __eq__(self, other):
        return isinstance(other, GymnaxV0Step) and other._env is self._env


def make_conv_qnet():
    import jax.numpy as jnp
    from flax import linen as nn

    class MinAtarQNetwork(nn.Module):
        """Young & Tian (2019) MinAtar DQN network (our architecture, not rejax code)."""

        action_dim: int

        @nn.compact
        def __call__(self, obs):
            x = obs.astype(jnp.float32)
            x = nn.relu(nn.Conv(16, (3, 3), strides=1, padding="VALID")(x))
            x = x.reshape((x.shape[0], -1))
            x = nn.relu(nn.Dense(128)(x))
            return nn.Dense(self.action_dim)(x)

        def take(self, obs, action):
            q = self(obs)
            return jnp.take_along_axis(q, action[:, None], axis=1).squeeze(1)

    return MinAtarQNetwork


def main(argv=None):
    args = parse_args(argv)
    import gymnax
    import jax
    import numpy as np
    import rejax
    from rejax.networks import EpsilonGreedyPolicy

    base_env, env_params = gymnax.make(args.env)
    env_params = env_params.replace(max_steps_in_episode=args.max_steps_in_episode)
    env = GymnaxV0Step(base_env)
    config = dict(
        env=env, env_params=env_params, total_timesteps=args.frames, eval_freq=args.eval_freq,
        num_envs=1, num_epochs=1, buffer_size=args.buffer_size, fill_buffer=args.replay_start,
        batch_size=args.batch_size, learning_rate=args.lr, gamma=args.gamma,
        eps_start=args.eps_start, eps_end=args.eps_end,
        exploration_fraction=args.eps_frames / args.frames,
        target_update_freq=args.target_update, polyak=0.0, ddqn=args.ddqn,
    )
    algo = rejax.DQN.create(**config)
    if args.network == "conv":
        n_actions = base_env.action_space(env_params).n
        algo = algo.replace(agent=EpsilonGreedyPolicy(make_conv_qnet())(action_dim=n_actions))

    rng = jax.random.PRNGKey(args.seed)
    train = jax.jit(algo.train)
    t0 = time.perf_counter()
    compiled = train.lower(rng).compile()
    compile_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    ts, (lengths, returns) = compiled(rng)
    jax.block_until_ready(returns)
    run_s = time.perf_counter() - t1

    # Cost of one evaluation (128 episodes) with the final policy, to estimate training speed
    # without the in-graph evals (episode lengths vary along training: an estimate only).
    ev = jax.jit(lambda ts, key: algo.eval_callback(algo, ts, key))
    jax.block_until_ready(ev(ts, rng))
    t2 = time.perf_counter()
    jax.block_until_ready(ev(ts, jax.random.PRNGKey(args.seed + 1)))
    eval_s = time.perf_counter() - t2

    returns = np.asarray(returns)  # [1 + num_eval_periods, 128]
    n_periods = returns.shape[0] - 1
    frames_done = int(ts.global_step)
    eval_frames = [0] + [min((i + 1) * args.eval_freq, frames_done) for i in range(n_periods)]
    curve = [[f, float(r.mean())] for f, r in zip(eval_frames, returns)]
    out = {
        "peer": "rejax.DQN", "rejax_version": _version("rejax"),
        "gymnax_version": _version("gymnax"), "jax_version": jax.__version__,
        "device": str(jax.devices()[0]), "env": args.env, "seed": args.seed,
        "settings": vars(args), "frames": frames_done,
        "compile_seconds": compile_s,
        "wall_seconds_excl_compile": run_s,  # training + the in-graph evaluations
        "frames_per_s": frames_done / run_s,
        "final_eval_seconds": eval_s,
        "frames_per_s_excl_eval_est": frames_done / max(run_s - len(curve) * eval_s, 1e-9),
        "num_evals": len(curve), "eval_episodes": int(returns.shape[1]),
        "curve": curve, "final_eval_return": curve[-1][1],
        "final_eval_return_std": float(returns[-1].std()),
        "final_eval_length": float(np.asarray(lengths)[-1].mean()),
    }
    print("RESULT " + json.dumps(out), flush=True)


def _version(pkg):
    from importlib.metadata import version
    try:
        return version(pkg)
    except Exception:
        return None


if __name__ == "__main__":
    main()
