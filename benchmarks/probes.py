"""What one probed checkpoint costs, part by part, for one seed (``dimreturn.rl.probes``).

    JAX_PLATFORMS=cpu .venv/bin/python benchmarks/probes.py --env halfcheetah \
        [--horizons 0 1 5] [--models oracle] [--samples 8] [--particles 4] [--mc-horizon 20] \
        [--gradient-batches 1] [--micro-batch 32] [--parts fit gradients targets mc] [--repeats 2]

A probed checkpoint (``CheckpointProbes.measure``) has four parts, each compiled and timed here
alone on the replay that the quick run's warm-up leaves (one seed; a run measures its seeds one
after the other, so a checkpoint costs ``seeds`` times the sum):

``fit``
    the ensemble's fit on the replay and its one-step metrics (``Probes.fit_steps`` updates);
``gradients``
    the actor-expansion gradient std of every model and horizon on ``gradient_batches``
    minibatches of ``batch_size`` states: each a forward rollout of H model steps and its
    backward pass, ``sum(horizons) * batch_size * gradient_batches`` model steps per model;
``targets``
    the CE targets and their Monte Carlo reference on ``samples`` replayed pairs;
``mc``
    ``targets`` with the CE part reduced to H = 0 (one transition): the Monte Carlo returns'
    ``samples * particles * mc_horizon`` simulator steps alone, so ``targets - mc`` is the CE part.

Each part's time is the median of ``--repeats`` calls after the compiling one, on this machine's
cores (wall and CPU seconds). The budget's spec for the env (``Probes.for_budget(budget, env)``) is
the default; the flags replace its fields, so that a small spec is timed, and each part's CPU
seconds are scaled to the budget's spec by the model steps it takes (a part's cost is linear in
them: each is a loop of rollouts one after the other), then summed to the probes' hours of the
budget's run of the env. Prints markdown (book/measured/probes.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time

import jax

from dimreturn.config import Config, Probes


def _clock(f, *args, repeats: int) -> tuple[float, float, float]:
    """(compile + first call wall s, median wall s, median CPU s) of ``f(*args)``."""
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    walls, cpus = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(f(*args))
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return first, statistics.median(walls), statistics.median(cpus)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="halfcheetah")
    p.add_argument("--budget", default="quick")
    p.add_argument("--parts", nargs="+", default=["fit", "gradients", "targets", "mc"],
                   choices=["fit", "gradients", "targets", "mc"])
    p.add_argument("--repeats", type=int, default=2)
    fields = {"horizons": int, "models": str, "samples": int, "particles": int, "mc_horizon": int,
              "gradient_batches": int, "micro_batch": int, "fit_steps": int, "chunk": int}
    for name, kind in fields.items():
        plural = name in ("horizons", "models")
        p.add_argument("--" + name.replace("_", "-"), type=kind, nargs="+" if plural else None)
    args = p.parse_args()

    from dimreturn.rl.probes import CheckpointProbes, probed
    from dimreturn.rl.train import Train

    spec = Probes.for_budget(args.budget, args.env)
    spec = dataclasses.replace(spec, **{k: (tuple(v) if isinstance(v, list) else v)
                                        for k in fields if (v := getattr(args, k)) is not None})
    config = Config(args.env, agent="sac", budget=args.budget, seeds=1, probes=spec)
    train = Train(config)
    probes, agent = train.probes, train.agent
    rs = jax.block_until_ready(jax.jit(train.start)(train.keys()))
    one = jax.tree_util.tree_map(lambda a: a[0], rs)
    key = jax.random.PRNGKey(0)
    params = {"oracle": None}
    if probes.ensemble is not None:
        params["ensemble"] = one.probe.ensemble

    def fit(s):
        weights, _ = probes.ensemble.pretrain(s.probe.ensemble, s.probe.ensemble_opt, s.norm, s.replay, key)
        return probes.ensemble.one_step_metrics(weights, s.replay, key, key)

    def gradients(s):
        return probes.actor_gradients(agent, s.agent, s.probe, params, s.norm, s.replay, key)

    def targets_of(cp):
        def f(s):
            batch = cp.sample(s.probe, s.replay, key, spec.samples)
            return cp.targets(agent, s.agent, params, s.norm, batch, key)
        return f

    parts = {"fit": fit, "gradients": gradients, "targets": targets_of(probes)}
    if "mc" in args.parts:  # the same probes with the CE part at H = 0 only
        no_ce = dataclasses.replace(config, probes=dataclasses.replace(spec, horizons=(0,)))
        parts["mc"] = targets_of(CheckpointProbes(no_ce, train.env, train.schedule))
    full = Probes.for_budget(args.budget, args.env)  # what the budget's run of this env measures
    print(f"<!-- benchmarks/probes.py {' '.join(sys.argv[1:])}: one seed, jax {jax.__version__}, "
          f"{jax.devices()[0].platform}; timed {spec}; scaled to the {args.budget} run's {full} -->")
    print(f"| part | model steps (fwd) | compile + first call (s) | wall s | CPU s | {args.budget}: model steps "
          f"| {args.budget}: CPU s, scaled |")
    print("|---|---|---|---|---|---|---|")
    scaled, measured = {}, {}  # per part: CPU s at the env's spec (scaled), and as timed
    for name in args.parts:
        if name == "fit" and probes.ensemble is None:
            continue
        first, wall, cpu = _clock(jax.jit(parts[name]), one, repeats=args.repeats)
        timed, target = model_steps(name, spec, config.batch_size), model_steps(name, full, config.batch_size)
        scaled[name], measured[name] = cpu * target / timed, cpu
        print(f"| {args.env} {name} | {timed:,} | {first:.1f} | {wall:.2f} | {cpu:.2f} | {target:,} "
              f"| {scaled[name]:.0f} |", flush=True)
    if not {"gradients", "targets"} <= set(scaled):
        return
    # The run's probes in hours: at the env's spec, and at the budget's common one where the env changes it.
    schedule = train.schedule  # the probes do not change the run's schedule
    seeds = Config(args.env, agent="sac", budget=args.budget).seeds
    common = Probes.for_budget(args.budget)
    for label, target in [(f"{args.env}'s spec", full)] + ([("the common spec", common)] if common != full else []):
        per_seed = sum(cpu * model_steps(name, target, config.batch_size) / model_steps(name, spec, config.batch_size)
                       for name, cpu in measured.items() if name != "mc")
        checkpoints = sum(bool(probed(target.every, i, schedule.num_intervals))
                          for i in range(1, schedule.num_intervals + 1))
        batches = f"{target.gradient_batches} gradient minibatch{'es' if target.gradient_batches > 1 else ''}"
        print(f"\n{args.env} at {args.budget}, {label} ({batches}, every "
              f"{target.every}): {per_seed:.0f} CPU s per seed and checkpoint, {per_seed * seeds / 60:.0f} min per "
              f"checkpoint of {seeds} seeds, {per_seed * seeds * checkpoints / 3600:.1f} h for the run's "
              f"{checkpoints} probed checkpoints")


def model_steps(part: str, spec: Probes, batch_size: int) -> int:
    """Model steps (simulator or ensemble, forward) of a probe part at ``spec``: its cost scales with them."""
    models = len(spec.models)
    return {"fit": spec.fit_steps,
            "gradients": sum(spec.horizons) * batch_size * spec.gradient_batches * models,
            "targets": spec.samples * spec.particles * (spec.mc_horizon + max(spec.horizons) * models),
            "mc": spec.samples * spec.particles * spec.mc_horizon}[part]


if __name__ == "__main__":
    main()
