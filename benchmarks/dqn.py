"""DQN benchmarks: does it learn (Breakout, quick budget), and how fast is it (vs rejax's DQN).

Usage (from the repo root, ``JAX_PLATFORMS=cpu`` on a CPU machine)::

    .venv/bin/python benchmarks/dqn.py speed --frames 20000 --repeats 3
    .venv/bin/python benchmarks/dqn.py learn --frames 150000 --seeds 5

``speed``: frames per second of the training program, compile excluded, one seed, one env,
one update per frame, batch 32, replay 100k, replay start 5000, hard target copy every 1000
frames, epsilon 1 -> 0.1 over 100k frames (the paper preset, Young & Tian 2019), for
dimreturn's DQN H=0, CE-oracle H=5 and Retrace H=5, and for rejax's DQN (peer venv,
``benchmarks/peers/rejax_dqn.py``, the same conv network and settings). Frames per second
count every collected frame, the 5000 uniform warm-up frames included, as rejax does. Each
repeat runs all four back to back (the machine is shared and noisy); the script reports the
median over repeats of each method's frames/s and of the per-repeat ratios. Evaluation is
reduced to one final evaluation for ours (1 env) and rejax's two (at start and end), both a
negligible part of the time.

``learn``: DQN H=0 on Breakout at the quick budget (seeds, eval envs and evaluations of
``BUDGETS['quick']``; ``--frames`` overrides its frame count); reports the IQM over seeds of the
final evaluation and of the best evaluation, next to the reference range of MinAtar's DQN
(Young & Tian 2019: ~10 at 5M frames).

Each mode prints ``RESULT {json}`` as its last line of stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PEER_PYTHON = Path(os.environ.get("REJAX_PYTHON", "/work/peers/rejax/bin/python"))
PEER_SCRIPT = ROOT / "benchmarks" / "peers" / "rejax_dqn.py"
GYMNAX_IDS = {"breakout": "Breakout-MinAtar", "freeway": "Freeway-MinAtar", "asterix": "Asterix-MinAtar",
              "space_invaders": "SpaceInvaders-MinAtar"}
OURS = (("dqn", "none", 0), ("dqn-ce-oracle", "critic", 5), ("dqn-retrace", "retrace", 5))
REFERENCE = {"breakout": 10.0, "freeway": 50.0, "asterix": 17.0, "space_invaders": 43.0}  # 5M frames


def iqm(values):
    """Interquartile mean (rliable's IQM: the mean of the middle 50%, scipy's trim_mean 0.25)."""
    from scipy.stats import trim_mean

    return float(trim_mean(values, 0.25))


# ----- speed -----------------------------------------------------------------------------------
def paper_config(env: str, expansion: str, horizon: int, frames: int, seeds: int = 1):
    """The paper preset (not a budget's shortened schedule), ``frames`` long, one final eval."""
    from dimreturn.config import Config, DQNHyper

    return Config(env, agent="dqn", expansion=expansion, horizon=horizon, budget="paper", seeds=seeds,
                  total_steps=frames, num_evals=1, eval_envs=1, dqn=DQNHyper())


class Ours:
    """One config compiled once; each call runs it from fresh keys and times it."""

    def __init__(self, config, seed: int = 0):
        import jax
        import jax.numpy as jnp

        from dimreturn.rl.train import Train

        self.config = config
        self.train = Train(config)
        self.keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(seed, seed + config.seeds))
        t0 = time.perf_counter()
        self.start, self.advance = self.train.compile(self.keys)
        self.compile_s = time.perf_counter() - t0

    def __call__(self) -> dict:
        import jax
        import numpy as np

        t0 = time.perf_counter()
        rs = self.start(self.keys)
        metrics = None
        for _ in range(self.train.schedule.num_intervals):
            rs, metrics = self.advance(rs)
        metrics = jax.tree_util.tree_map(np.asarray, jax.block_until_ready(metrics))
        run_s = time.perf_counter() - t0
        frames = int(metrics["step"].max())
        return dict(frames=frames, run_s=run_s, frames_per_s=frames * self.config.seeds / run_s,
                    compile_s=self.compile_s, eval_return=float(np.mean(metrics["eval_return"])))


def rejax(env: str, frames: int, seed: int = 0) -> dict:
    cmd = [str(PEER_PYTHON), str(PEER_SCRIPT), "--env", GYMNAX_IDS[env], "--frames", str(frames),
           "--eval-freq", str(frames), "--seed", str(seed)]
    out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    lines = [line for line in out.stdout.splitlines() if line.startswith("RESULT ")]
    if out.returncode != 0 or not lines:
        raise RuntimeError(f"rejax runner failed ({out.returncode}): {out.stderr[-2000:]}")
    r = json.loads(lines[-1][len("RESULT "):])
    return dict(frames=r["frames"], run_s=r["wall_seconds_excl_compile"], frames_per_s=r["frames_per_s"],
                frames_per_s_excl_eval_est=r["frames_per_s_excl_eval_est"], compile_s=r["compile_seconds"],
                eval_return=r["final_eval_return"])


def speed(args) -> dict:
    programs = {name: Ours(paper_config(args.env, expansion, horizon, args.frames))
                for name, expansion, horizon in OURS}
    runs = {name: [] for name in [*programs, "rejax"]}
    for r in range(args.repeats):
        order = ["dqn", "rejax", "dqn-ce-oracle", "dqn-retrace"]
        for name in order:
            result = rejax(args.env, args.frames, seed=r) if name == "rejax" else programs[name]()
            runs[name].append(result)
            print(f"repeat {r}: {name:14s} {result['frames_per_s']:8.1f} frames/s  "
                  f"(run {result['run_s']:.1f} s, compile {result['compile_s']:.1f} s)", flush=True)
    fps = {name: [x["frames_per_s"] for x in rs] for name, rs in runs.items()}
    ratios = {
        "dqn_over_rejax": [a / b for a, b in zip(fps["dqn"], fps["rejax"])],
        "ce5_over_dqn": [a / b for a, b in zip(fps["dqn-ce-oracle"], fps["dqn"])],
        "retrace5_over_dqn": [a / b for a, b in zip(fps["dqn-retrace"], fps["dqn"])],
    }
    return dict(mode="speed", env=args.env, frames=args.frames, repeats=args.repeats,
                median_frames_per_s={k: statistics.median(v) for k, v in fps.items()},
                median_ratios={k: statistics.median(v) for k, v in ratios.items()},
                frames_per_s=fps, ratios=ratios,
                compile_s={k: v[0]["compile_s"] for k, v in runs.items()}, device=_device())


# ----- learning ----------------------------------------------------------------------------------
def learn(args) -> dict:
    import numpy as np

    from dimreturn.config import Config
    from dimreturn.rl.train import Train

    overrides = {"total_steps": args.frames} if args.frames else {}
    if args.seeds:
        overrides["seeds"] = args.seeds
    config = Config(args.env, agent="dqn", budget="quick", **overrides)
    result = Train(config).run(progress=not args.no_progress)
    m = result.metrics
    last_step = m.step.max()
    final = m[m.step == last_step].eval_return.to_numpy()
    best = m.groupby("seed").eval_return.max().to_numpy()
    curve = m.groupby("step").eval_return.apply(lambda x: iqm(x.to_numpy())).reset_index()
    return dict(mode="learn", env=args.env, budget="quick", frames=int(last_step), seeds=config.seeds,
                eval_envs=config.eval_envs, num_evals=config.num_evals, eps_steps=config.dqn.eps_steps,
                final_eval_iqm=iqm(final), final_eval_per_seed=final.tolist(),
                best_eval_iqm=iqm(best), max_over_training_of_iqm=float(curve.eval_return.max()),
                curve_iqm=curve.values.tolist(), reference_at_5M_frames=REFERENCE[args.env],
                diverged=[s.to_dict() for s in result.diverged], compile_s=result.compile_s,
                run_s=result.run_s, frames_per_s=float(last_step * config.seeds / result.run_s),
                device=_device(), random_policy_check=bool(np.nanmax(final) > 0))


def _device() -> str:
    import jax

    return f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind} x{os.cpu_count()} cores"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="mode", required=True)
    s = sub.add_parser("speed", help="frames/s of ours (H=0, CE-oracle H=5, Retrace H=5) vs rejax's DQN")
    s.add_argument("--env", default="breakout", choices=sorted(GYMNAX_IDS))
    s.add_argument("--frames", type=int, default=20_000)
    s.add_argument("--repeats", type=int, default=3)
    lp = sub.add_parser("learn", help="DQN H=0 at the quick budget: IQM eval return over seeds")
    lp.add_argument("--env", default="breakout", choices=sorted(GYMNAX_IDS))
    lp.add_argument("--frames", type=int, default=None, help="default: the quick budget's")
    lp.add_argument("--seeds", type=int, default=None, help="default: the quick budget's")
    lp.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT / "src"))
    out = speed(args) if args.mode == "speed" else learn(args)
    print("RESULT " + json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
