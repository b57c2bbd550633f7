"""Stand-ins for ``dimreturn.rl.train.run`` and the cost table in the store, sweep and plan tests:
no JAX, fast, picklable.

:class:`FakeRun` returns a well-formed :class:`RunResult` and leaves marker files
(``<key>.<pid>.<n>.start`` / ``.end``) so a test counts how often each config really ran, even
across processes that were killed. :func:`hours_estimate` is a fake cost table.
"""

from __future__ import annotations

import os
import signal
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from dimreturn.config import Config
from dimreturn.campaign.costs import Estimate
from dimreturn.rl.records import RunResult, SeedFate


def fake_result(config: Config, diverge_seed: int | None = None) -> RunResult:
    """Curves with the columns records.py promises: ``num_evals`` rows per seed."""
    steps = np.linspace(config.min_replay, config.total_steps, config.num_evals).astype(np.int64)
    rows = []
    for seed in range(config.seeds):
        for i, step in enumerate(steps):
            rows.append(dict(seed=seed, step=int(step), eval_return=float(i + seed + config.horizon),
                             critic_loss=1.0 / (i + 1), target_var=0.1 * config.horizon))
    metrics = pd.DataFrame(rows).astype({"seed": "int64", "step": "int64"})
    fates = [SeedFate(seed) for seed in range(config.seeds)]
    if diverge_seed is not None:
        fates[diverge_seed] = SeedFate(diverge_seed, "diverged", int(steps[-1]), "non-finite loss")
    return RunResult(config, metrics, fates, compile_s=0.5, run_s=1.0)


def quick_run(config: Config, progress: bool = True) -> RunResult:
    return fake_result(config)


def slow_run(config: Config, progress: bool = True) -> RunResult:
    """A run of ten minutes that leaves its markers in ``$SWEEP_FAKES_MARKERS`` (for the CLI)."""
    return FakeRun(os.environ["SWEEP_FAKES_MARKERS"], seconds=600)(config, progress)


def _xla_loop():
    """A compiled XLA loop ``loop(n)`` of ``n`` iterations (ten microseconds or more each), never
    returning to Python meanwhile; and ``start(key)`` leaves the run's marker in ``$SWEEP_FAKES_MARKERS``."""
    import jax
    import jax.numpy as jnp

    jitted = jax.jit(lambda x, n: jax.lax.fori_loop(0, n, lambda i, x: jnp.sin(x) + 1e-3, x))
    x = jnp.ones(1000)
    jitted(x, 1).block_until_ready()  # compiled before the marker: the marker means "inside the computation"

    def start(key: str) -> None:
        Path(os.environ["SWEEP_FAKES_MARKERS"]).mkdir(parents=True, exist_ok=True)
        (Path(os.environ["SWEEP_FAKES_MARKERS"]) / f"{key}.{os.getpid()}.start").touch()

    return (lambda n: jitted(x, n)), start


def xla_bound_run(config: Config, progress: bool = True) -> RunResult:
    """A run that spends hours inside one XLA computation (as a probed HalfCheetah interval spends
    minutes), its main thread never returning to Python meanwhile."""
    loop, start = _xla_loop()
    pending = loop(2**31 - 1)
    start(config.key)
    np.asarray(pending)
    return fake_result(config)


def thread_bound_run(config: Config, progress: bool = True) -> RunResult:
    """A run whose main thread waits in Python while a thread of its own spends hours inside XLA
    (as JAX's compile of a large program does)."""
    import threading

    loop, start = _xla_loop()

    def busy() -> None:
        while True:  # hours in all, inside XLA but for a moment between calls
            np.asarray(loop(2**24))

    threading.Thread(target=busy).start()  # not a daemon: the interpreter's exit waits for it
    start(config.key)
    threading.Event().wait()  # as JAX waits for its compile (a Thread.join interrupted would forget the thread)
    return fake_result(config)


def hours_estimate(config: Config) -> Estimate | None:
    """A fake cost table: horizon + 1 hours per run, a tenth of it compiling; actor expansion
    has no estimate."""
    if config.expansion == "actor":
        return None
    total = (config.horizon + 1) * 3600.0
    return Estimate(compile_s=total / 10, run_s=total * 9 / 10, source="measured")


def no_estimate(config: Config) -> Estimate | None:
    """A cost table that covers nothing."""
    return None


def markers(folder: Path, key: str, phase: str) -> list[Path]:
    return sorted(Path(folder).glob(f"{key}.*.{phase}"))


@dataclass
class FakeRun:
    """A picklable run function.

    ``fail_envs`` / ``fail_horizons``: configs there raise. ``block_at``: the n-th run started in
    ``folder`` (1-based, counted over all processes) blocks until killed or interrupted; later
    starts (a rerun of the same config) go through.
    ``seconds``: how long each run takes. ``diverge_horizon``: seed 0 of runs at that horizon
    diverges. ``die_horizons``: the process running such a config kills itself (SIGKILL).
    """

    folder: str
    seconds: float = 0.0
    fail_envs: tuple[str, ...] = ()
    fail_horizons: tuple[int, ...] = ()
    block_at: int | None = None
    diverge_horizon: int | None = None
    die_horizons: tuple[int, ...] = ()

    def __call__(self, config: Config, progress: bool = True) -> RunResult:
        folder = Path(self.folder)
        folder.mkdir(parents=True, exist_ok=True)
        tag = f"{config.key}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
        (folder / f"{tag}.start").touch()
        if self.block_at is not None and len(list(folder.glob("*.start"))) == self.block_at:
            # Written whole, then renamed: a test that sees the marker reads the pid, never an empty file.
            (folder / f"blocked.{tag}").write_text(str(os.getpid()))
            os.replace(folder / f"blocked.{tag}", folder / "blocked")
            while True:  # until the test kills this process
                time.sleep(3600)
        if config.horizon in self.die_horizons:
            os.kill(os.getpid(), signal.SIGKILL)
        if self.seconds:
            time.sleep(self.seconds)
        if config.env in self.fail_envs or config.horizon in self.fail_horizons:
            raise RuntimeError(f"fake failure of {config.method} on {config.env} at H={config.horizon}")
        result = fake_result(config, diverge_seed=0 if config.horizon == self.diverge_horizon else None)
        (folder / f"{tag}.end").touch()
        return result


def synthetic_run(config: Config, progress: bool = True) -> RunResult:
    """A record with every metric column a real run of ``config`` logs (the paper-shaped synthetic
    curves of :mod:`dimreturn.analysis.synthetic`, at the config's schedule and seeds, and the Q3
    columns for a target-analysis run): executes a budget's pages without training anything."""
    from dimreturn.analysis import synthetic
    from dimreturn.rl.records import CONTINUOUS_METRICS, DQN_METRICS

    # The synthetic table stores H = 0 once per agent beside any method's runs: ask for one.
    method, horizon = (config.method, config.horizon) if config.horizon else (f"{config.agent}-retrace", 1)
    table = synthetic.learning_curves(envs=(config.env,), methods=(method,), horizons=(horizon,), seeds=config.seeds,
                                      num_evals=config.num_evals, total_steps={config.env: config.total_steps},
                                      particles=config.particles, gammas=(config.gamma,),
                                      rng_seed=int(config.key[:8], 16) % 2**31)
    table = table[(table["method"] == config.method) & (table["horizon"] == config.horizon)]
    family = DQN_METRICS if config.discrete else CONTINUOUS_METRICS
    extra = [c for c in table.columns if c.startswith(("model_", "compounding_error_h"))]
    metrics = table[["seed", "step", *[c for c in family if c in table], *extra]].reset_index(drop=True)
    if config.discrete:
        metrics = metrics.assign(q_mean=metrics["target_mean"], epsilon=0.1)
    if config.target_analysis is not None:
        for h in config.target_analysis.horizons:
            metrics[f"wasserstein_h{h}"] = 5.0 / (1 + h) ** 0.5
            metrics[f"target_mean_h{h}"] = metrics["eval_return"] / 20
            metrics[f"target_var_h{h}"] = 1e-2 * (1 + h) ** 2
        metrics["mc_return_mean"] = metrics["eval_return"] / 20
        metrics["mc_return_var"] = 1.0
    metrics = metrics.astype({"seed": "int64", "step": "int64"})
    return RunResult(config, metrics, [SeedFate(s) for s in range(config.seeds)], compile_s=60.0,
                     run_s=600.0 * (1 + config.horizon))


def probe_worker_that_dies_on_the_baseline(config_dict: dict, send) -> None:
    """A cost-probe worker (dimreturn.campaign.costs.measure_missing): the H = 0 run's process is killed
    before it answers; every other config answers with a made-up probe at once."""
    import dataclasses
    import signal

    from dimreturn.campaign.costs import Probe

    config = Config.from_dict(config_dict)
    if config.horizon == 0:
        os.kill(os.getpid(), signal.SIGKILL)
    probe = Probe(config.key, config_dict, 10, 1.0, 0.1, [0.2, 0.2], 0.01, 0.01, 1.0, 0.1, [0.2, 0.2], 0.01, 0.01)
    send.send(("ok", dataclasses.asdict(probe)))
    send.close()
