"""What a run costs on this machine: measured segments of the real program, and a fitted model.

A run is its compile, its start (init, warm-up, a learned model's pre-training) and
``num_intervals`` log intervals, each ``steps_per_interval`` vectorised env steps with their
updates followed by an evaluation. :func:`measure` times these pieces of a config's own compiled
program: :meth:`Train.compile`, ``start``, and ``advance`` with its scan cut to at most
:data:`SEGMENT_STEPS` env steps (the same step body; a whole interval of a long run takes
minutes), plus the evaluation alone, each in wall-clock seconds and in CPU seconds of the process
(all its threads). The answer, a :class:`Probe`, gives the seconds of one vectorised env step with
its updates (``step``), of one evaluation (``eval``) and of the start. Estimates are in CPU
seconds, i.e. job-seconds: what a run costs a job of a sweep, one process per core, whatever else
shared the machine while it was probed.

:class:`CostTable` keeps the probes of a machine (committed as ``src/dimreturn/measured/costs.json``) and
estimates any config from them:

* a config whose kind (env, agent, method, particles, target analysis, horizon) was probed: its
  own probe, scaled to its schedule (``start + num_intervals * (steps_per_interval * step +
  eval)``) and linearly to its seed count (the seeds are vmapped in one program);
* another horizon of a probed family (the kind without the horizon): ``step`` on a line in the
  horizon through the family's probes and the plain agent's (H = 0; a target's cost grows with
  the model steps it takes), the compile on a line through the family's probes (or the one
  probe's: it is mostly the expansion's machinery), the start and the evaluation of the nearest
  probe. Particles are part of the family: they are vmapped too, so their cost is not
  proportional to their number.

``python -m dimreturn.cli costs measure --budget quick`` probes what the table lacks (each family's
largest horizon, each plain agent); ``report`` writes ``costs.md``: the
probes, the estimate of every config of the budget, and the estimates checked against the whole
runs of a results store (their recorded compile and run seconds), with the error.
"""

from __future__ import annotations

import json
import contextlib
import dataclasses
import math
import os
import signal
import statistics
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from dimreturn.config import BUDGET_NAMES, Config, describe
from dimreturn.files import measured_table, write_atomic

#: Env steps of a timed segment at most (an InvertedPendulum quick interval is ~190 steps, a
#: MinAtar one ~10,000 frames).
SEGMENT_STEPS = {"brax": 200, "minatar": 1_000}
#: Timed segments per probe; the first is left out of ``step_s`` (first-call costs).
SEGMENTS = 3


def default_table_path() -> Path:
    """``$DIMRETURN_COSTS`` or the package's ``measured/costs.json`` (:func:`dimreturn.files.measured_table`)."""
    return measured_table("costs.json", "DIMRETURN_COSTS")


@dataclass(frozen=True)
class Estimate:
    """A run's estimated cost on the machine of the cost table, in seconds."""

    compile_s: float
    run_s: float
    source: str  # "measured" (this kind was timed) or "fitted" (a line through its family)

    @property
    def total_s(self) -> float:
        return self.compile_s + self.run_s


def family(config: Config) -> tuple:
    """What shares one cost line over the horizon: env, agent, method, particles, and the Q3 target
    analysis and the Q4/Q5 probes the run measures, if any (their size sets their cost; the
    discount and the seed count change no program's cost per seed; how often the probes measure
    does not change what one measurement costs: :func:`_run_s` counts the probed checkpoints)."""
    probes = None if config.probes is None else dataclasses.replace(config.probes, every=1)
    return (config.env, config.agent, config.method, config.particles, config.target_analysis, probes)


def kind(config: Config) -> tuple:
    """What one probe stands for: the family and the horizon."""
    return family(config) + (config.horizon,)


def _plain_kind(config: Config) -> tuple:
    """The kind of ``config``'s agent at H = 0 (no expansion, one particle); its probes are not part
    of it (a probe's ``step`` leaves the checkpoint's probes out, so a probed run's serves as well)."""
    return (config.env, config.agent, config.agent, 1, config.target_analysis, 0)


def _plain_of(kind_: tuple) -> tuple:
    """A kind without its probes, to compare with :func:`_plain_kind`."""
    return kind_[:5] + kind_[6:]


@dataclass
class Probe:
    """The timed pieces of one config's program (all its seeds, this machine).

    Each piece is timed twice: wall-clock seconds, and the CPU seconds of the process (all its
    threads). Estimates use the CPU seconds: on a machine shared with other work they are what the
    piece costs with a core to itself, which is what a job of a sweep gets (one process per core).
    """

    key: str
    config: dict  # Config.to_dict()
    segment_steps: int  # vectorised env steps of a timed segment
    compile_s: float  # Train.compile: start and advance
    start_s: float  # init + warm-up (+ pre-training)
    segment_s: list[float]  # each timed segment of advance, evaluation included
    eval_s: float  # one evaluation alone (median)
    step_s: float  # one vectorised env step with its updates: median segment less eval (and probes), per step
    compile_cpu_s: float
    start_cpu_s: float
    segment_cpu_s: list[float]
    eval_cpu_s: float
    step_cpu_s: float
    machine: dict = field(default_factory=dict)  # cpu, cores, device, load before, code, date
    #: The Q4/Q5 probes of one checkpoint alone (median; 0 for a run without): a cost per
    #: interval, not per step, since a probed run measures them once at each checkpoint.
    probes_s: float = 0.0
    probes_cpu_s: float = 0.0

    @property
    def cfg(self) -> Config:
        return Config.from_dict(self.config)

    @property
    def device(self) -> str:
        """The device it was made on (:func:`device_label`); a probe that names none was made with
        ``JAX_PLATFORMS=cpu``, before the device was recorded."""
        return self.machine.get("device", "cpu")

    def cost(self, piece: str) -> float:
        """The seconds an estimate uses of ``piece`` (compile, start, eval, step): CPU seconds on a
        CPU; on an accelerator wall seconds (the process's CPU seconds are the host's, not the
        device's)."""
        return getattr(self, f"{piece}_cpu_s" if self.device == "cpu" else f"{piece}_s")


class _Clock:
    """Wall and process CPU seconds of a block: ``with clock: ...`` then ``clock.wall, clock.cpu``."""

    def __enter__(self):
        self._wall, self._cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self._wall, time.process_time() - self._cpu


def device_label(platform: str, kind: str) -> str:
    """How a probe names the device it was made on: ``cpu``, or ``<platform>:<JAX's device kind>``
    (``gpu:NVIDIA H100 80GB HBM3``)."""
    return "cpu" if platform == "cpu" else f"{platform}:{kind}"


def _machine() -> dict:
    import jax

    from dimreturn import machine

    git = machine.git_state()
    first = jax.devices()[0]
    return dict(cpu=machine.cpu_model(), cores=os.cpu_count(), device=device_label(first.platform, first.device_kind),
                load_before=os.getloadavg()[0],
                code=git["commit"], dirty=git["dirty"],
                date=datetime.now(timezone.utc).isoformat(timespec="seconds"))


def measure(config: Config, segments: int = SEGMENTS, steps: int | None = None) -> Probe:
    """Time ``config``'s compile, start, ``segments`` cut intervals and one evaluation alone;
    ``steps``: env steps of a segment at most (default :data:`SEGMENT_STEPS` of its family).
    With probes, they are also timed alone, once after the last segment (their program does the
    same work at every checkpoint, and on the locomotion tasks one call takes minutes), and left
    out of the segments that ended with them (:attr:`Probe.probes_s`)."""
    import jax

    from dimreturn.rl.contracts import schedule
    from dimreturn.rl.train import Train

    machine = _machine()
    real = schedule(config)
    # The loop of the run, its intervals cut to segments (the warm-up, which the model's
    # hold-out is sized by, stays the run's).
    steps = min(real.steps_per_interval, steps or SEGMENT_STEPS[config.preset.family])
    train = Train(config, schedule=dataclasses.replace(real, steps_per_interval=steps))
    keys = train.keys()
    with _Clock() as compiled:
        start, advance = train.compile(keys)
    with _Clock() as started:
        rs = jax.block_until_ready(start(keys))
    evaluate = jax.jit(train.over_seeds(lambda pair: train.evaluate(*pair)))
    eval_keys = jax.random.split(jax.random.PRNGKey(1), config.seeds)
    jax.block_until_ready(evaluate((rs, eval_keys)))  # compile (not counted: the run's compile has it)
    probe_alone = None
    if train.probes is not None:  # the checkpoint's probes alone, compiled apart as the evaluation is,
        # and over the seeds as the run measures them: one after the other
        # compiled ahead of time, not by a first call: one call takes minutes on the locomotion tasks
        probe_alone = jax.jit(lambda s: train.measure_probes(s)[1]).lower(rs).compile()
    segments_, evals, probed = [], [], []
    due = []  # per segment: whether it ended with the probes (dimreturn.rl.probes.probed)
    for i in range(1, segments + 1):
        with _Clock() as segment:
            rs, metrics = advance(rs)
            jax.block_until_ready(metrics)
        with _Clock() as evaluated:
            jax.block_until_ready(evaluate((rs, eval_keys)))
        segments_.append(segment)
        evals.append(evaluated)
        if probe_alone is not None:
            from dimreturn.rl.probes import probed as probed_at

            if i == segments:
                with _Clock() as clock:
                    jax.block_until_ready(probe_alone(rs))
                probed.append(clock)
            due.append(bool(probed_at(config.probes.every, i, real.num_intervals)))

    def per_step(of: str) -> tuple[list[float], float, float, float]:
        times = [getattr(c, of) for c in segments_]
        eval_ = statistics.median(getattr(c, of) for c in evals)
        probes_ = statistics.median(getattr(c, of) for c in probed) if probed else 0.0
        # each segment less its evaluation and, where it ended with them, the probes
        net = [t - eval_ - (probes_ if due and due[j] else 0.0) for j, t in enumerate(times)]
        counted = net[1:] or net
        return times, eval_, max(statistics.median(counted), 0.0) / steps, probes_

    (wall_seg, wall_eval, wall_step, wall_probes), (cpu_seg, cpu_eval, cpu_step, cpu_probes) = \
        per_step("wall"), per_step("cpu")
    return Probe(config.key, config.to_dict(), steps, compiled.wall, started.wall, wall_seg, wall_eval, wall_step,
                 compiled.cpu, started.cpu, cpu_seg, cpu_eval, cpu_step, machine,
                 probes_s=wall_probes, probes_cpu_s=cpu_probes)


# ----- the table -----------------------------------------------------------------------------------
class CostTable:
    """The probes of one machine, and estimates of any config from them."""

    def __init__(self, probes: Iterable[Probe] = ()):
        self.probes: dict[str, Probe] = {p.key: p for p in probes}

    @classmethod
    def load(cls, path: str | os.PathLike | None = None) -> "CostTable":
        path = Path(path) if path else default_table_path()
        if not path.is_file():
            return cls()
        return cls(Probe(**p) for p in json.loads(path.read_text())["probes"])

    def save(self, path: str | os.PathLike | None = None) -> Path:
        path = Path(path) if path else default_table_path()
        probes = sorted(self.probes.values(), key=lambda p: (kind(p.cfg)[:3], p.cfg.horizon, p.cfg.particles))
        text = json.dumps(dict(probes=[asdict(p) for p in probes]), indent=1, sort_keys=True) + "\n"
        return write_atomic(path, text.encode())

    def for_device(self, device: str) -> "CostTable":
        """The probes made on ``device`` (:func:`device_label`: ``cpu``, ``gpu:<kind>``)."""
        return CostTable(p for p in self.probes.values() if p.device == device)

    def add(self, probe: Probe) -> None:
        self.probes[probe.key] = probe

    def _by_kind(self) -> dict[tuple, Probe]:
        return {kind(p.cfg): p for p in self.probes.values()}

    def estimate(self, config: Config) -> Estimate | None:
        """``config``'s compile and run job-seconds on the table's machine, or None (no probe of its
        family, or no line through it)."""
        by_kind = self._by_kind()
        exact = by_kind.get(kind(config))
        if exact is not None:
            return Estimate(exact.cost("compile"), _run_s(config, exact, exact.cost("step")), "measured")
        expanded = [p for p in self.probes.values() if family(p.cfg) == family(config) and p.cfg.horizon > 0]
        if not expanded or config.horizon == 0:
            return None
        nearest = min(expanded, key=lambda p: abs(p.cfg.horizon - config.horizon))
        points = [(p.cfg.horizon, p.cost("step") / _seed_scale(p.cfg, nearest.cfg)) for p in expanded]
        plain = min((p for k, p in by_kind.items() if _plain_of(k) == _plain_kind(config)),  # the line's start:
                    key=lambda p: p.cfg.probes is not None, default=None)  # the same agent at H = 0
        if plain is not None:
            points.append((0, plain.cost("step") / _seed_scale(plain.cfg, nearest.cfg)))
        if len(points) < 2:
            return None
        step_s = _line(points, config.horizon)
        # The compile is mostly the expansion's machinery, not its length: a line through the
        # family's own probes, or the one probe's.
        compile_s = (_line([(p.cfg.horizon, p.cost("compile")) for p in expanded], config.horizon)
                     if len(expanded) >= 2 else expanded[0].cost("compile"))
        return Estimate(compile_s, _run_s(config, nearest, step_s), "fitted")

    def check(self, runs: Sequence[tuple[Config, float, float]]) -> list[dict]:
        """Estimates against whole runs ``(config, compile_s, run_s)``: one row each, with the error."""
        rows = []
        for config, compile_s, run_s in runs:
            est = self.estimate(config)
            if est is None:
                continue
            rows.append(dict(key=config.key, name=_name(config), source=est.source,
                             compile_est=est.compile_s, compile=compile_s, run_est=est.run_s, run=run_s,
                             error=(est.total_s - (compile_s + run_s)) / (compile_s + run_s)))
        return rows


def _seed_scale(config: Config, probe_config: Config) -> float:
    """Cost of ``config``'s seeds over the probe's: linear (the seeds are vmapped on one core)."""
    return config.seeds / probe_config.seeds


def _run_s(config: Config, probe: Probe, step_s_at_probe_seeds: float) -> float:
    from dimreturn.rl.probes import probed as probed_at
    from dimreturn.rl.train import schedule

    sch = schedule(config)
    scale = _seed_scale(config, probe.cfg)
    start = probe.cost("start") * scale * (sch.warmup_steps / max(schedule(probe.cfg).warmup_steps, 1))
    probed = 0 if config.probes is None else sum(  # the checkpoints that end with the probes
        bool(probed_at(config.probes.every, i, sch.num_intervals)) for i in range(1, sch.num_intervals + 1))
    return (start + sch.num_intervals * scale * (sch.steps_per_interval * step_s_at_probe_seeds + probe.cost("eval"))
            + probed * scale * probe.cost("probes"))


def _line(points: Sequence[tuple[float, float]], x: float) -> float:
    """Least-squares line through ``points`` at ``x`` (never below the smallest point's value / 2)."""
    xs, ys = zip(*points)
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    sxx = sum((a - mx) ** 2 for a in xs)
    slope = sum((a - mx) * (b - my) for a, b in zip(xs, ys)) / sxx if sxx else 0.0
    return max(my + slope * (x - mx), min(ys) / 2)


_DEFAULT: CostTable | None = None


def estimate(config: Config, table: CostTable | None = None) -> Estimate | None:
    """``config``'s estimated cost from ``table`` (default: the committed one); None if it has no probe for it."""
    global _DEFAULT
    if table is None:
        if _DEFAULT is None:
            _DEFAULT = CostTable.load()
        table = _DEFAULT
    return table.estimate(config)


# ----- which configs to probe ----------------------------------------------------------------------
def budget_configs(budget: str) -> list[Config]:
    """Every distinct config of every grid at ``budget``."""
    from dimreturn.campaign.grids import GRIDS

    return list({c.key: c for g in GRIDS.values() for c in g.configs(budget)}.values())


def probe_set(configs: Sequence[Config]) -> list[Config]:
    """The configs to time so that every one of ``configs`` is estimated: every H = 0 kind and each
    family's largest horizon (the line through the plain agent and it). Ordered cheap first; the
    Q3 probe last (the slowest to probe)."""
    chosen: dict[tuple, Config] = {}
    largest: dict[tuple, Config] = {}
    for c in configs:
        if c.horizon == 0:
            chosen.setdefault(kind(c), c)
        elif family(c) not in largest or c.horizon > largest[family(c)].horizon:
            largest[family(c)] = c
    for c in largest.values():
        chosen.setdefault(kind(c), c)
    return sorted(chosen.values(), key=lambda c: (c.target_analysis is not None, c.discrete, c.horizon * c.particles,
                                                     c.env, c.method))


def default_estimate(config: Config, table: CostTable | None = None) -> Estimate | None:
    """:func:`estimate` with the committed cost table (or ``table``),
    less the part of the run its checkpoint already holds (:func:`dimreturn.rl.checkpoint.progress`:
    a resumed run trains only its remaining intervals; its compile is counted whole)."""
    from dimreturn.rl import checkpoint

    whole = estimate(config, table)
    done = checkpoint.progress(config) if whole is not None else 0.0
    return whole if not done else dataclasses.replace(whole, run_s=whole.run_s * (1.0 - done))


def _name(c: Config) -> str:
    return describe(c)


# ----- command line -------------------------------------------------------------------------------
def probe_worker(config_dict: dict, send, steps: int | None = None) -> None:
    from dimreturn.compile_cache import enable_compilation_cache

    try:
        enable_compilation_cache()
        send.send(("ok", asdict(measure(Config.from_dict(config_dict), steps=steps))))
    except Exception as error:  # reported, the other probes go on
        send.send(("error", f"{type(error).__name__}: {error}"))
    send.close()


def measure_missing(budget: str, table_path: Path, jobs: int = 1, limit: int | None = None,
                    worker: Callable[[dict, Any], None] | None = None,
                    configs: Sequence[Config] | None = None, steps: int | None = None) -> CostTable:
    """Probe (``jobs`` at a time, each in its own process) what the table lacks for ``budget``
    (or of ``configs``, in their order). A probe that fails or whose process dies is reported; the
    others go on. ``worker(config dict, connection)`` runs in the probe's process (a test replaces
    it; default :func:`probe_worker` with ``steps``, the env steps of a timed segment at most)."""
    import functools

    from tqdm.auto import tqdm

    from dimreturn.campaign.processes import signals_raise, spawned

    table = CostTable.load(table_path)
    have = set(table._by_kind())
    if configs is None:
        from dimreturn.campaign.grids import campaign_configs

        wanted = probe_set(budget_configs(budget) + campaign_configs(budget))  # the book's runs, the campaign's
    else:
        wanted = configs
    todo = [c.to_dict() for c in wanted if kind(c) not in have][:limit]
    worker = worker or functools.partial(probe_worker, steps=steps)
    pool = spawned(lambda: todo.pop(0) if todo else None, worker, jobs)
    with tqdm(total=len(todo), desc=f"cost probes @ {budget}", unit="probe") as bar, \
            signals_raise(signal.SIGTERM), contextlib.closing(pool):  # interrupted: no probe outlives the command
        for config_dict, answer, exitcode in pool:
            c = Config.from_dict(config_dict)
            answer = answer or ("error", f"its process ended without an answer (exit code {exitcode})")
            if answer[0] == "ok":
                table = CostTable.load(table_path)  # another measure may have written meanwhile
                table.add(Probe(**answer[1]))
                table.save(table_path)
                bar.write(f"probed {_name(c)}: compile {answer[1]['compile_cpu_s']:.0f} s, "
                          f"step {answer[1]['step_cpu_s'] * 1e3:.1f} ms, eval {answer[1]['eval_cpu_s']:.2f} s "
                          f"(CPU; wall {answer[1]['compile_s']:.0f} s, {answer[1]['step_s'] * 1e3:.1f} ms)")
            else:
                bar.write(f"FAILED {_name(c)}: {answer[1]}")
            bar.update()
    return CostTable.load(table_path)


def stored_runs(results: str | os.PathLike, budget: str) -> list[tuple[Config, float, float]]:
    """``(config, compile_s, run_s)`` of every valid record of ``budget`` in a results store: the
    book's grids, then the campaign's cells not in them yet."""
    from dimreturn.campaign.grids import campaign_configs
    from dimreturn.campaign.store import Store

    store = Store(results)
    runs = []
    for c in budget_configs(budget) + campaign_configs(budget):
        if store.has(c):
            prov = store.provenance(c)
            runs.append((c, float(prov["compile_s"]), float(prov["run_s"])))
    return runs


def _load(record: Path) -> str:
    """The machine's 1-minute load average as the record's run started and its mean over the run,
    as its provenance has them ("not recorded" for records older than either)."""
    try:
        prov = json.loads((record / "provenance.json").read_text())
    except (OSError, ValueError):
        prov = {}
    return " / ".join("not recorded" if prov.get(k) is None else f"{float(prov[k]):.1f}"
                      for k in ("load_before", "load_mean"))


def plan_hours(configs: Sequence[Config], table: CostTable, jobs: int) -> tuple[float, float, list[Config]]:
    """(job-hours, wall hours on ``jobs`` slots longest first, configs without an estimate): the
    sweep's own schedule (:func:`dimreturn.campaign.plan.plan_deadline`) with this table's estimates."""
    from dimreturn.campaign.plan import plan_deadline

    plan = plan_deadline(list(configs), table.estimate, jobs)
    return plan.job_s / 3600, plan.wall_s / 3600, list(plan.unknown)


def report(budget: str, table: CostTable, results: str | os.PathLike | None) -> str:
    """Markdown: the probes, every config's estimate at ``budget``, and the check against whole runs."""
    probes = sorted(table.probes.values(), key=lambda p: (kind(p.cfg)[:3], p.cfg.horizon, p.cfg.particles))
    machines = sorted({f"{p.machine.get('cpu')} ({p.machine.get('cores')} cores)" for p in probes})
    codes = sorted({str(p.machine.get("code"))[:7] for p in probes})
    lines = [f"Probes timed on {', '.join(machines)}; code {', '.join(codes)}; "
             f"`python -m dimreturn.cli costs measure --budget {budget}` adds what is missing, "
             f"`python -m dimreturn.cli costs report --budget {budget} --results results` writes this page.", "",
             "CPU seconds of the probe's process (all its threads): what each piece costs a job with a core "
             "to itself; in brackets the wall-clock seconds, longer where the machine was shared (the load "
             "average before each probe is in costs.json).", "",
             "| run | seeds | compile s | start s | ms per env step (all seeds) | ms per seed-transition | eval s |",
             "|---|---|---|---|---|---|---|"]
    for p in probes:
        c = p.cfg
        lines.append(f"| {_name(c)} | {c.seeds} | {p.compile_cpu_s:.0f} ({p.compile_s:.0f}) "
                     f"| {p.start_cpu_s:.1f} ({p.start_s:.1f}) | {p.step_cpu_s * 1e3:.1f} ({p.step_s * 1e3:.1f}) "
                     f"| {p.step_cpu_s * 1e3 / (c.seeds * c.num_envs):.2f} | {p.eval_cpu_s:.2f} ({p.eval_s:.2f}) |")
    configs = budget_configs(budget)
    job_h, wall1, unknown = plan_hours(configs, table, 1)
    _, wall2, _ = plan_hours(configs, table, 2)
    lines += ["", f"**{budget}: {len(configs)} runs, {job_h:.1f} job-hours estimated** (wall: {wall1:.1f} h on one "
              f"job, {wall2:.1f} h on two){'; no estimate for ' + str(len(unknown)) if unknown else ''}.", "",
              "| run | estimate | compile s | run s | hours |", "|---|---|---|---|---|"]
    for c in sorted(configs, key=lambda c: -(table.estimate(c).total_s if table.estimate(c) else 0)):
        e = table.estimate(c)
        if e is None:
            lines.append(f"| {_name(c)} | none | | | |")
        else:
            lines.append(f"| {_name(c)} | {e.source} | {e.compile_s:.0f} | {e.run_s:.0f} | {e.total_s / 3600:.2f} |")
    if results is not None:
        rows = table.check(stored_runs(results, budget))
        if rows:
            errors = [abs(r["error"]) for r in rows]
            from dimreturn.campaign.store import Store

            store = Store(results)
            lines += ["", f"Estimates against {len(rows)} whole runs of `{results}` (compile + run, wall-clock): "
                      f"median absolute error {statistics.median(errors):.0%}, largest {max(errors):.0%}. A run made "
                      "while the machine ran more processes than it has cores takes longer than its estimate; "
                      "its provenance has the load average as the run started and, for runs stored since "
                      "it was recorded, its mean over the run.", "",
                      "| run | estimate | estimated s | measured s | error | load before / mean |",
                      "|---|---|---|---|---|---|"]
            for r in rows:
                load = _load(store.root / r["key"])
                lines.append(f"| {r['name']} | {r['source']} | {r['compile_est'] + r['run_est']:.0f} "
                             f"| {r['compile'] + r['run']:.0f} | {r['error']:+.0%} | {load} |")
    return "\n".join(lines) + "\n"
