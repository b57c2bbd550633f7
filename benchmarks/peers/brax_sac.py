"""Peer baseline: Brax's own SAC trainer (``brax.training.agents.sac.train``), thin CLI runner.

Run with the peer venv, not ours (brax 0.14.2's trainer needs ``jax.device_put_replicated``,
which jax 0.10 removed; google/brax#671). Make it with MuJoCo pinned to our lock's version
(brax 0.14.2's ``generalized`` pipeline fails on MuJoCo 4.1: ``MjModel`` has no ``geom_solmix``)::

    python3 -m venv /work/peers/brax-sac
    /work/peers/brax-sac/bin/pip install jax==0.9.2 jaxlib==0.9.2 brax==0.14.2 mujoco==4.0.1 \
        mujoco-core==4.0.1 mujoco-studio==4.0.1 mujoco-studio-wasm==4.0.1 mujoco-mjx==3.17.0

and run it as::

    /work/peers/brax-sac/bin/python benchmarks/peers/brax_sac.py --env inverted_pendulum \
        --transitions 10000 --action-repeat 4 --discounting 0.95 --min-replay-size 512 \
        --num-evals 21 --seed 0

It prints exactly one line starting with ``RESULT `` followed by JSON (``import brax.envs``
prints "Failed to import warp" on stdout, so never parse the last line blindly).

Counting semantics of brax 0.14.2 SAC (read from brax/training/agents/sac/train.py)
-------------------------------------------------------------------------------------
* One *actor step* = one action for each of ``num_envs`` envs = ``num_envs`` transitions put in
  the replay buffer. The EpisodeWrapper repeats that action ``action_repeat`` times (rewards
  summed), so one actor step advances ``env_steps`` by ``num_envs * action_repeat``.
* ``num_timesteps`` is counted in those env steps: **collected transitions =
  num_timesteps / action_repeat** (warm-up included). ``--transitions N`` below sets
  ``num_timesteps = N * action_repeat``.
* ``episode_length`` is also in env steps (before action repeat): an episode is
  ``episode_length // action_repeat`` agent steps, and eval unrolls that many. Eval return is the
  sum of the repeated-step rewards, so its scale does not depend on ``action_repeat``.
* ``min_replay_size`` is in transitions: the warm-up runs ``ceil(min_replay_size / num_envs)``
  actor steps (with the *initial stochastic policy*, not a uniform random one) and makes no
  gradient update; it consumes ``ceil(min_replay_size/num_envs) * num_envs * action_repeat``
  of ``num_timesteps``.
* After warm-up, each actor step is followed by ``grad_updates_per_step`` SGD steps (alpha,
  critic, actor, then Polyak target update), each on its own batch of ``batch_size``. So
  **updates per collected transition = grad_updates_per_step / num_envs**; "one update per
  transition" with 128 envs needs ``--grad-updates-per-step 128``. Warm-up transitions get none:
  total updates = (transitions - warm-up transitions) * grad_updates_per_step / num_envs.
* Training runs in ``max(num_evals - 1, 1)`` epochs of
  ``ceil((num_timesteps - warmup_env_steps) / (epochs * num_envs * action_repeat))`` actor
  steps, so the run can overshoot ``num_timesteps``; the RESULT reports the actual counts.
  Choose ``num_evals - 1`` dividing the post-warm-up actor steps for an exact budget.
* Fixed inside brax (not settable here): alpha learning rate 3e-4, alpha init 1.0 (log_alpha=0),
  target entropy -0.5*|A|, networks 2x256 ReLU, tanh-Gaussian policy, twin Q, replay sampled
  uniformly with replacement. ``deterministic_eval`` defaults to False (stochastic eval).

Timing: brax calls ``progress_fn`` after the initial eval and after each epoch, with
``training/sps`` (epoch env steps / epoch seconds, evals excluded). The first epoch includes the
XLA compile of the training epoch; ``train_seconds_excl_compile`` sums epochs 2..N and
extrapolates to the whole run at their rate, ``compile_seconds_est`` is epoch 1 minus a steady
epoch. Use ``num_evals >= 3`` to get that split.

``--turns`` lets another process take turns with brax's epochs (``benchmarks/sac.py turns`` runs
ours between them): the runner prints ``TURN <seconds>`` after the initial evaluation (0) and
after each epoch (that epoch's seconds, as ``training/sps`` counts them), then waits for a line on
stdin before the next epoch; nothing of brax's own timing changes (the wait is outside its epochs).

Custom env hook: ``--env-module path/to/file.py:ClassName`` (or ``pkg.module:ClassName``) loads a
``brax.envs.base.PipelineEnv`` subclass, instantiated as ``ClassName(backend=..., **env_kwargs)``
(``--env-kwargs '{"...": ...}'``); falls back to ``ClassName(**env_kwargs)`` if it takes no
backend. This is where the cartpole swing-up goes.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import math
import os
import sys
import time


def _load_env_class(spec: str):
    target, _, cls_name = spec.rpartition(":")
    if not target or not cls_name:
        raise SystemExit(f"--env-module must be 'path.py:Class' or 'module:Class', got {spec!r}")
    if target.endswith(".py") or os.path.sep in target:
        mod_spec = importlib.util.spec_from_file_location("_peer_custom_env", target)
        module = importlib.util.module_from_spec(mod_spec)
        sys.modules["_peer_custom_env"] = module
        mod_spec.loader.exec_module(module)
    else:
        module = importlib.import_module(target)
    return getattr(module, cls_name)


def make_env(args):
    from brax import envs

    kwargs = json.loads(args.env_kwargs) if args.env_kwargs else {}
    if args.env_module:
        cls = _load_env_class(args.env_module)
        try:
            return cls(backend=args.backend, **kwargs)
        except TypeError:
            return cls(**kwargs)
    return envs.get_environment(args.env, backend=args.backend, **kwargs)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="inverted_pendulum",
                   help="brax env name: inverted_pendulum, hopper, walker2d, halfcheetah, ...")
    p.add_argument("--env-module", default=None,
                   help="custom PipelineEnv as 'file.py:Class' or 'module:Class' (overrides --env "
                        "for construction; --env is then only the label)")
    p.add_argument("--env-kwargs", default=None, help="JSON dict of env constructor kwargs")
    p.add_argument("--backend", default="generalized",
                   choices=["generalized", "positional", "spring", "mjx"])
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--num-timesteps", type=int, default=None,
                        help="brax's budget, in env steps = transitions * action_repeat")
    budget.add_argument("--transitions", type=int, default=None,
                        help="collected transitions incl. warm-up (sets num_timesteps = N*AR)")
    p.add_argument("--num-envs", type=int, default=1)
    p.add_argument("--action-repeat", type=int, default=1)
    p.add_argument("--episode-length", type=int, default=1000, help="env steps, before AR")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--min-replay-size", type=int, default=512, help="transitions")
    p.add_argument("--max-replay-size", type=int, default=2**20, help="transitions")
    p.add_argument("--discounting", type=float, default=0.99)
    p.add_argument("--learning-rate", type=float, default=3e-4)
    p.add_argument("--grad-updates-per-step", type=int, default=None,
                   help="SGD steps per actor step (default: num_envs = one per transition)")
    p.add_argument("--num-evals", type=int, default=21)
    p.add_argument("--num-eval-envs", type=int, default=128)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reward-scaling", type=float, default=1.0)
    p.add_argument("--normalize-observations", type=int, default=1, choices=[0, 1])
    p.add_argument("--tau", type=float, default=0.005)
    p.add_argument("--deterministic-eval", action="store_true",
                   help="evaluate the mean action (brax default: stochastic)")
    p.add_argument("--turns", action="store_true",
                   help="take turns with another process: before each epoch print 'TURN <seconds of the "
                        "epoch before>' (0 before the first) and wait for a line on stdin")
    args = p.parse_args(argv)
    if args.num_timesteps is None:
        args.num_timesteps = (args.transitions if args.transitions is not None else 10_000) \
            * args.action_repeat
    if args.grad_updates_per_step is None:
        args.grad_updates_per_step = args.num_envs
    return args


def main(argv=None):
    args = parse_args(argv)
    import jax
    from brax.training.agents.sac import train as sac

    env = make_env(args)
    ar, ne = args.action_repeat, args.num_envs
    warmup_actor_steps = -(-args.min_replay_size // ne)
    epochs = max(args.num_evals - 1, 1)
    per_epoch = -(-(args.num_timesteps - warmup_actor_steps * ne * ar) // (epochs * ne * ar))

    records = []  # one per progress_fn call

    def progress(step, metrics):
        rec = {"step": int(step), "time": time.perf_counter(),
               "eval_return": float(metrics.get("eval/episode_reward", math.nan)),
               "eval_return_std": float(metrics.get("eval/episode_reward_std", math.nan)),
               "eval_seconds": float(metrics.get("eval/epoch_eval_time", math.nan))}
        if "training/sps" in metrics:
            rec["epoch_sps"] = float(metrics["training/sps"])
            rec["train_walltime"] = float(metrics["training/walltime"])
        records.append(rec)
        print(f"# step {rec['step']} eval_return {rec['eval_return']:.2f} "
              f"sps {rec.get('epoch_sps', float('nan')):.1f}", file=sys.stderr, flush=True)
        if args.turns:  # the epoch's seconds as brax counts them (0 before the first), then wait
            seconds = per_epoch * ne * ar / rec["epoch_sps"] if "epoch_sps" in rec else 0.0
            print(f"TURN {seconds!r}", flush=True)
            if len(records) <= epochs:  # no wait after the last epoch
                sys.stdin.readline()

    load_start = os.getloadavg()[0]
    t0 = time.perf_counter()
    sac.train(
        environment=env,
        num_timesteps=args.num_timesteps,
        episode_length=args.episode_length,
        action_repeat=ar,
        num_envs=ne,
        num_eval_envs=args.num_eval_envs,
        learning_rate=args.learning_rate,
        discounting=args.discounting,
        seed=args.seed,
        batch_size=args.batch_size,
        num_evals=args.num_evals,
        normalize_observations=bool(args.normalize_observations),
        reward_scaling=args.reward_scaling,
        tau=args.tau,
        min_replay_size=args.min_replay_size,
        max_replay_size=args.max_replay_size,
        grad_updates_per_step=args.grad_updates_per_step,
        deterministic_eval=args.deterministic_eval,
        progress_fn=progress,
    )
    total_wall = time.perf_counter() - t0

    train_recs = [r for r in records if "epoch_sps" in r]
    epoch_env_steps = per_epoch * ne * ar
    epoch_secs = [epoch_env_steps / r["epoch_sps"] for r in train_recs]
    final_env_steps = records[-1]["step"] if records else 0
    transitions = final_env_steps // ar
    warmup_transitions = warmup_actor_steps * ne
    out = {
        "peer": "brax.training.agents.sac", "brax_version": _version("brax"),
        "jax_version": jax.__version__, "device": str(jax.devices()[0]),
        "env": args.env_module or args.env, "seed": args.seed,
        "settings": {k: v for k, v in vars(args).items()},
        "env_steps": final_env_steps,  # brax units (x action_repeat)
        "transitions": transitions,
        "warmup_transitions": warmup_transitions,
        "grad_updates": (transitions - warmup_transitions) * args.grad_updates_per_step // ne,
        "epochs": len(train_recs), "actor_steps_per_epoch": per_epoch,
        "total_wall_seconds": total_wall,  # whole train() call: compiles, warm-up, evals
        # brax's training/walltime: warm-up (incl. its compile) + all epochs, evals excluded
        "train_seconds_brax": train_recs[-1]["train_walltime"] if train_recs else math.nan,
        "epoch_seconds": epoch_secs,
        "loadavg_1min": [load_start, os.getloadavg()[0]],  # >2 means shared cores (2 here)
        "eval_seconds_total": sum(r["eval_seconds"] for r in records
                                  if not math.isnan(r["eval_seconds"])),
    }
    if len(epoch_secs) >= 2:
        steady = sum(epoch_secs[1:]) / (len(epoch_secs) - 1)
        out["compile_seconds_est"] = epoch_secs[0] - steady
        out["train_seconds_excl_compile"] = steady * len(epoch_secs)  # all epochs at steady rate
        out["env_steps_per_s"] = epoch_env_steps / steady
        out["transitions_per_s"] = per_epoch * ne / steady
        out["grad_updates_per_s"] = per_epoch * args.grad_updates_per_step / steady
        # median over epochs 2..N: robust to other processes sharing the cores
        med = sorted(epoch_secs[1:])[(len(epoch_secs) - 2) // 2]
        out["env_steps_per_s_median"] = epoch_env_steps / med
        out["transitions_per_s_median"] = per_epoch * ne / med
    else:
        secs = sum(epoch_secs) or math.nan
        out["train_seconds_excl_compile"] = math.nan
        out["env_steps_per_s"] = epoch_env_steps * len(epoch_secs) / secs
        out["transitions_per_s"] = out["env_steps_per_s"] / ar
    out["curve"] = [[r["step"] // ar, r["eval_return"]] for r in records]  # (transitions, ret)
    out["curve_env_steps"] = [[r["step"], r["eval_return"]] for r in records]
    out["final_eval_return"] = records[-1]["eval_return"] if records else math.nan
    print("RESULT " + json.dumps(out), flush=True)


def _version(pkg):
    from importlib.metadata import version
    try:
        return version(pkg)
    except Exception:
        return None


if __name__ == "__main__":
    main()
