"""Run a named grid at a budget into the results store, skipping what is stored.

:func:`sweep` resolves a grid (:mod:`dimreturn.campaign.grids`) into configs, checks the store
(:mod:`dimreturn.campaign.store`) and hands what is missing to an executor:

``local``
    in this process, one run after another (``jobs=1``, the default); with ``jobs=2`` each run
    in its own spawned process, two at a time (stepping a simulator uses about one core, so
    two runs nearly double throughput on a two-core machine).
``submitit-local``
    through submitit's local executor: each run a separate ``python -m submitit`` process,
    ``jobs`` at a time; the same code path as ``slurm``, minus the scheduler.
``slurm``
    a SLURM job array through submitit, one config per task (its seeds are vmapped into one
    program by the training code), a GPU per task by default (or ``gres``); with ``device="cuda"``
    each task runs in the CUDA environment (``make venv DEVICE=cuda``: ``.venv-cuda``, from
    ``environment-cuda.lock``), with ``JAX_PLATFORMS`` unset. Tasks are checkpointable: on
    preemption or timeout submitit requeues them, and a requeued task finds a record stored
    by its earlier attempt and stops.

Every executor runs :func:`run_and_store` per config: a failing run is caught, its traceback
written to the store's ``failures/``, and the others go on. A config is trained under its key's
lock and written once, atomically, so two processes sharing a store never train it twice and a
killed sweep resumes where it stopped when started again. JAX's persistent compilation
cache is on by default (:mod:`dimreturn.compile_cache`).

Runs start longest estimate first (:mod:`dimreturn.campaign.plan`, estimates from :mod:`dimreturn.campaign.costs`),
and a ``deadline`` starts only runs expected to end by it: the ``local`` executor picks the
next run at the real clock whenever a slot frees; ``submitit-local`` and ``slurm`` select the
runs up front from the simulated schedule (for SLURM with ``array_parallelism`` tasks at a time
from now: queue waits are not modelled). The progress bar counts estimated seconds, so its
ETA means something. SIGINT or SIGTERM stops the worker processes before the sweep exits.

Its command line is ``dimreturn sweep`` (:mod:`dimreturn.cli`; ``python -m dimreturn.cli sweep``).
"""

from __future__ import annotations

import contextlib
import functools
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

from tqdm.auto import tqdm

from dimreturn.campaign import provenance
from dimreturn.compile_cache import enable_compilation_cache
from dimreturn.config import Config, describe
from dimreturn.campaign.grids import Grid, get_grid
from dimreturn.campaign.costs import default_estimate
from dimreturn.campaign.plan import Estimator, Plan, Queue, hours, plan_deadline
from dimreturn.campaign.processes import Interrupted, signals_raise, spawned  # noqa: F401  (Interrupted: re-exported)
from dimreturn.rl.records import RunResult
from dimreturn.campaign.store import Quarantined, Store

EXECUTORS = ("local", "submitit-local", "slurm")
#: The environments a SLURM task can run in: the CPU lock's, or the CUDA lock's (:func:`cuda_python`).
DEVICES = ("cpu", "cuda")
#: What a SLURM task in the CUDA environment runs first: the submitting shell's ``JAX_PLATFORMS``
#: (the Makefile exports ``cpu``; sbatch passes the environment on) must not force the CPU.
CUDA_SETUP = ("unset JAX_PLATFORMS",)


def cuda_python() -> Path:
    """The interpreter of the CUDA environment of the repository holding this package
    (``make venv DEVICE=cuda``)."""
    from dimreturn.campaign.device import CUDA_VENV

    return Path(__file__).resolve().parents[3] / CUDA_VENV / "bin" / "python"
#: ``run_fn(config, progress=bool) -> RunResult``: what a sweep calls to train one config.
RunFn = Callable[..., RunResult]


def train_run(config: Config, progress: bool = True) -> RunResult:
    """The default run function, :func:`dimreturn.rl.train.run`, imported when first called."""
    from dimreturn.rl.train import run

    return run(config, progress=progress)


@dataclass
class Outcome:
    """What became of one config in a sweep."""

    key: str
    name: str  # describe(config)
    status: str  # "done" | "stored" (found already stored) | "failed" | "submitted"
    error: str | None = None  # one line; the traceback is in `log`
    log: str | None = None
    diverged: list[dict] = field(default_factory=list)  # SeedFate.to_dict() of the seeds that diverged
    compile_s: float | None = None
    run_s: float | None = None
    job_id: str | None = None


_EXCEPTION_LINE = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Interrupt|Exit)\b.*")


def _headline(text: str) -> str:
    """The line of an error text worth a summary: a traceback's last exception line, else its start."""
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    raised = [line for line in lines if _EXCEPTION_LINE.match(line)]
    return raised[-1] if raised else " ".join(lines[:2])


def _failed(store: Store, config: Config, error: BaseException | str, context: str = "") -> Outcome:
    """Log a failed run in the store (whole traceback) and sum it up in one line."""
    text = error if isinstance(error, str) else f"{type(error).__name__}: {error}"
    log = store.record_failure(config, error if not context else f"{context}\n{text}")
    line = context + (": " if context else "") + _headline(text)
    where = str(log) if log else f"none: the store {store.root} cannot be written"
    return Outcome(config.key, describe(config), "failed", error=line[:500], log=where)


def run_and_store(config: Config, results: str | Path, run_fn: RunFn | None = None,
                  compilation_cache: str | Path | None | bool = None, progress: bool = False) -> Outcome:
    """Train one config and store its record; the unit of work of every executor.

    Runs under the key's lock (:meth:`~dimreturn.campaign.store.Store.lock`) and does nothing if a
    valid record is stored already (a requeued task, a second sweep, another process that held
    the lock first): each config is trained and written once. Exceptions of the run are caught
    and logged in the store: one bad config stops nothing. Once the record is stored, the run's
    checkpoint (:mod:`dimreturn.rl.checkpoint`) is removed. ``compilation_cache``: a directory,
    None for the default one, False for none.
    """
    from dimreturn.rl import checkpoint

    store = Store(results)
    try:
        with store.lock(config):
            if store.has(config):
                return Outcome(config.key, describe(config), "stored")
            if compilation_cache is not False:
                enable_compilation_cache(None if compilation_cache in (None, True) else compilation_cache)
            with provenance.load_during() as load:  # the cost report tells runs made on a crowded machine
                result = (run_fn or train_run)(config, progress=progress)
            if result.config.key != config.key:
                raise ValueError(f"the run function returned a result for config {result.config.key}, "
                                 f"not {config.key}")
            store.save(result, {**provenance.collect(config.compiler_options), **load})
        checkpoint.remove(config)
    except Exception as error:
        return _failed(store, config, error)
    return Outcome(config.key, describe(config), "done", diverged=[s.to_dict() for s in result.diverged],
                   compile_s=result.compile_s, run_s=result.run_s)


# ----- executors: each yields one Outcome per config as runs finish ---------------------------
Task = Callable[..., Outcome]  # task(config, progress=bool): run_and_store with the sweep's settings


def _in_process(queue: Queue, task: Task, progress: bool, clock: Callable[[], float]) -> Iterator[Outcome]:
    while (config := queue.take(clock())) is not None:
        yield task(config, progress=progress)  # the run's own progress bar, under the sweep's


def _child(task: Task, config: Config, send) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the sweep decides
    send.send(task(config, progress=False))
    send.close()


def _in_subprocesses(queue: Queue, task: Task, jobs: int, store: Store,
                     clock: Callable[[], float]) -> Iterator[Outcome]:
    """``jobs`` runs at a time, each in a fresh spawned process (:func:`dimreturn.campaign.processes.spawned`);
    a process that dies without an answer (killed, out of memory) fails only its run. A free slot
    takes the queue's next run at the real clock. Closed early (an interrupt, an error), no
    process outlives the sweep."""
    pool = spawned(lambda: queue.take(clock()), functools.partial(_child, task), jobs)
    with contextlib.closing(pool):
        for config, outcome, exitcode in pool:
            yield outcome or _failed(store, config, f"worker process died with exit code {exitcode}")


class ClusterTask:
    """A submitit task: one config, checkpointable so that a preempted task is requeued.

    The requeued task runs the same config: the training run resumes from its last checkpoint
    (:mod:`dimreturn.rl.checkpoint`, in the home directory by default, so on any node of a cluster
    that shares it; elsewhere set ``DIMRETURN_CHECKPOINTS`` to a shared filesystem), and a
    record its earlier attempt stored makes it a no-op.
    """

    def __init__(self, task: Task):
        self.task = task

    def __call__(self, config: Config) -> Outcome:
        return self.task(config, progress=False)

    def checkpoint(self, config: Config):
        # The run saves its own state as it goes: resubmitting the same config is all there is to do.
        import submitit

        return submitit.helpers.DelayedSubmission(self, config)


@dataclass(frozen=True)
class ClusterOptions:
    """Resources per task for the submitit executors (``slurm``, and ``submitit-local``).

    ``gpus_per_task``: the GPUs each config's task asks for (``--gpus-per-node``; 0 for CPU
    clusters); ``gres``: a generic resource request instead, e.g. ``gpu:a100:1`` (``--gres``).
    ``device``: the environment a SLURM task runs in (:data:`DEVICES`): ``cuda`` runs
    ``python`` (default :func:`cuda_python`) after :data:`CUDA_SETUP`; ``cpu`` this interpreter.
    ``additional``: further sbatch options, e.g. ``{"account": "rl", "qos": "normal"}``;
    ``setup``: shell lines run before each task, e.g. ``("module load cuda",)``.
    """

    partition: str | None = None
    gpus_per_task: int = 1
    cpus_per_task: int = 8
    mem_gb: float = 32.0
    timeout_min: int = 24 * 60
    array_parallelism: int = 64
    poll_s: float = 30.0  # seconds between looks at the queue
    result_grace_s: float = 15.0  # a task gone from the queue has this long to show its result file
    additional: Mapping[str, Any] = field(default_factory=dict)
    setup: tuple[str, ...] = ()
    gres: str | None = None
    device: str = "cpu"
    python: str | None = None

    def __post_init__(self):
        if self.device not in DEVICES:
            raise ValueError(f"device {self.device!r} is not allowed; allowed: {', '.join(DEVICES)}")

    @property
    def gpus(self) -> bool:
        """Whether a task asks for a GPU."""
        return self.gpus_per_task > 0 or bool(self.gres)

    def task_python(self) -> str | None:
        """The interpreter a SLURM task runs (None: this one)."""
        return self.python or (str(cuda_python()) if self.device == "cuda" else None)

    def parameters(self, cluster: str, name: str) -> dict[str, Any]:
        common = dict(name=name, timeout_min=self.timeout_min, nodes=1, tasks_per_node=1,
                      cpus_per_task=self.cpus_per_task, gpus_per_node=self.gpus_per_task, mem_gb=self.mem_gb)
        if cluster != "slurm":
            return common
        setup = list(CUDA_SETUP if self.device == "cuda" else ()) + list(self.setup)
        slurm = dict(slurm_array_parallelism=self.array_parallelism,
                     slurm_additional_parameters=dict(self.additional), slurm_setup=setup)
        if self.partition:
            slurm["slurm_partition"] = self.partition
        if self.gres:  # instead of --gpus-per-node
            common.pop("gpus_per_node")
            slurm["slurm_gres"] = self.gres
        return {**common, **slurm}


def _slurm_queue() -> set[str] | None:
    """Ids (``123``, ``123_4``) of this user's jobs that SLURM still holds; None if squeue fails.

    submitit learns that a job ended from sacct, which needs SLURM's accounting database; on a
    cluster without one a task killed before writing its result would be waited for forever.
    """
    try:
        listed = subprocess.run(["squeue", "--me", "-h", "-r", "-o", "%i"], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return None
    return set(listed.stdout.split()) if listed.returncode == 0 else None


def _on_submitit(todo: Sequence[Config], task: Task, cluster: str, options: ClusterOptions, name: str,
                 jobs: int, store: Store, wait: bool) -> Iterator[Outcome]:
    """SLURM: one job array, throttled by the scheduler. Local: ``jobs`` submitit processes at a
    time (its local executor would start every job at once)."""
    if not todo:
        return
    import submitit

    python = options.task_python() if cluster == "slurm" else None
    executor = submitit.AutoExecutor(folder=store.root / ".submitit" / "%j", cluster=cluster,
                                     **({"slurm_python": python} if python else {}))
    executor.update_parameters(**options.parameters(cluster, name))
    work = ClusterTask(task)
    if cluster == "slurm":
        running, pending = list(zip(executor.map_array(work, list(todo)), todo)), []
        if not wait:
            yield from (Outcome(c.key, describe(c), "submitted", job_id=j.job_id) for j, c in running)
            return
    else:
        running, pending = [], list(todo)
    left_queue: dict[str, float] = {}  # job id -> when squeue first stopped listing it
    while pending or running:
        while pending and len(running) < jobs:
            config = pending.pop(0)
            job = executor.submit(work, config)
            job._results_timeout_s = 0  # local disk: no result file yet means none is coming
            running.append((job, config))
        queue = _slurm_queue() if cluster == "slurm" else None
        finished = []
        for job, config in running:
            if job.done():
                finished.append((job, config))
            elif queue is not None and job.job_id not in queue:
                # Gone without a result file: give a shared filesystem time to show it.
                since = left_queue.setdefault(job.job_id, time.monotonic())
                if time.monotonic() - since > options.result_grace_s:
                    finished.append((job, config))
        if not finished:
            time.sleep(options.poll_s if cluster == "slurm" else 0.2)  # polling the scheduler
            continue
        for job, config in finished:
            running.remove((job, config))
            try:
                if not job.done():  # job.result() would wait for sacct's verdict, forever without accounting
                    raise RuntimeError(f"job left the queue without a result; its stderr ends:\n{_tail(job.stderr())}")
                outcome = job.result()
            except Exception as error:  # the task never returned: killed, out of memory, cancelled
                outcome = _failed(store, config, str(error),
                                  context=f"job {job.job_id} did not finish (stderr: {job.paths.stderr})")
            outcome.job_id = job.job_id
            yield outcome


def _tail(text: str | None, lines: int = 10) -> str:
    return "\n".join((text or "(empty)").splitlines()[-lines:])


# ----- the sweep -------------------------------------------------------------------------------
@dataclass
class Summary:
    """What a sweep did. ``str(summary)`` is the report :func:`sweep` prints."""

    grid: str
    budget: str
    executor: str
    configs: list[Config]
    skipped: list[Config]  # stored before the sweep began
    outcomes: list[Outcome]
    stored_diverged: list[tuple[str, dict]]  # (describe(config), seed fate) of skipped records
    quarantined: list[Quarantined]
    dropped: list[str]
    wall_s: float = 0.0
    #: not started for the deadline: (config, estimated seconds; None: no estimate)
    left_out: list[tuple[Config, float | None]] = field(default_factory=list)

    def _with(self, status: str) -> list[Outcome]:
        return [o for o in self.outcomes if o.status == status]

    @property
    def done(self) -> list[Outcome]:
        return self._with("done")

    @property
    def failed(self) -> list[Outcome]:
        return self._with("failed")

    @property
    def submitted(self) -> list[Outcome]:
        return self._with("submitted")

    @property
    def diverged(self) -> list[tuple[str, dict]]:
        """(run name, seed fate) of every diverged seed of the grid, run now or stored before."""
        return [(o.name, fate) for o in self.outcomes for fate in o.diverged] + self.stored_diverged

    @property
    def ok(self) -> bool:
        """No run failed (runs left out for the deadline are not failures)."""
        return not self.failed

    def __str__(self) -> str:
        skipped = len(self.skipped) + len(self._with("stored"))
        head = (f"sweep {self.grid} at budget {self.budget} ({self.executor}): {len(self.configs)} runs; "
                f"{len(self.done)} done, {skipped} already stored, {len(self.failed)} failed")
        if self.submitted:
            head += f", {len(self.submitted)} submitted (sweep again to collect them)"
        if self.left_out:
            head += f", {len(self.left_out)} left out for the deadline"
        lines = [head + f"; {self.wall_s:.0f} s"]
        lines += [f"  dropped at this budget: {line}" for line in self.dropped]
        for q in self.quarantined:
            lines.append(f"  invalid record {q.key} moved to {q.moved_to} and rerun: {'; '.join(q.problems)}")
        for name, fate in self.diverged:
            at = f" at step {fate['terminated_at']:,}" if fate.get("terminated_at") is not None else ""
            lines.append(f"  diverged: {name} seed {fate['seed']}{at} ({fate.get('reason') or 'unknown'})")
        for o in self.failed:
            lines.append(f"  FAILED: {o.name}: {o.error} (traceback: {o.log})")
        for config, seconds in self.left_out:
            why = "no estimate: not started under a deadline" if seconds is None else \
                f"estimated {hours(seconds)}, does not fit"
            lines.append(f"  left out for the deadline: {describe(config)} ({why})")
        return "\n".join(lines)


class _Progress:
    """The sweep's one progress bar, over the runs it starts. It counts estimated seconds when
    every such run has an estimate -- tqdm's rate is then estimated seconds per second, and its
    ETA a real one -- else runs. Its postfix: runs done of the runs to start, and failures. A run
    the real clock fits in beyond the plan (one before it ended early) adds to the total."""

    FORMAT = "{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}{postfix}]"

    def __init__(self, plan: Plan, queue: Queue | None, desc: str, disable: bool):
        self.plan, self.queue = plan, queue
        self.in_seconds = bool(plan.order) and all(plan.seconds[c.key] is not None for c in plan.order)
        self.keys = {c.key for c in plan.order}  # the runs to start, so far
        self.done = self.failed = 0
        self.bar = tqdm(total=self._total(), desc=desc, bar_format=self.FORMAT, disable=disable, position=0)
        self._postfix()

    def _weight(self, key: str) -> float:
        return (self.plan.seconds.get(key) or 0.0) if self.in_seconds else 1

    def _total(self) -> float:
        return sum(self._weight(k) for k in self.keys)

    def _postfix(self) -> None:
        self.bar.set_postfix_str(f"{self.done}/{len(self.keys)} runs, {self.failed} failed", refresh=False)

    def advance(self, outcome: Outcome) -> None:
        if self.queue is not None:
            self.keys |= {c.key for c in self.queue.started}
        self.bar.total = self._total()
        self.done += 1
        self.failed += outcome.status == "failed"
        self._postfix()
        self.bar.update(self._weight(outcome.key))

    def close(self) -> None:
        self.bar.close()


def sweep(grid: str | Grid, budget: str = "quick", *, envs: Iterable[str] | None = None,
          horizons: Iterable[int] | None = None, methods: Iterable[str] | None = None,
          gammas: Iterable[float] | None = None, seeds: int | None = None, **options) -> Summary:
    """Run every config of ``grid`` at ``budget`` that the results store does not hold yet.

    Overrides (``envs``, ``horizons``, ``methods``, ``gammas``, ``seeds``) are validated
    against the grid before anything runs; ``options`` are those of :func:`run_configs`.
    Prints and returns the :class:`Summary`.
    """
    grid = get_grid(grid)
    plan = grid.resolve(budget, envs=envs, horizons=horizons, methods=methods, gammas=gammas, seeds=seeds)
    return run_configs(grid.name, budget, plan.configs, dropped=plan.dropped, **options)


def run_configs(name: str, budget: str, configs: Sequence[Config], *, dropped: Sequence[str] = (),
                executor: str = "local", results: str | Path = "results", jobs: int = 1,
                run_fn: RunFn | None = None, compilation_cache: str | Path | None | bool = None,
                cluster: ClusterOptions | None = None, wait: bool = True, progress: bool = True,
                verbose: bool = True, deadline: float | None = None, estimate: Estimator | None = None,
                clock: Callable[[], float] = time.time) -> Summary:
    """Run the ``configs`` that ``results`` lacks (a grid's, or the book's in one pool), longest
    estimate first; ``name`` labels the summary and the progress bar.

    ``jobs``: runs at a time for ``local`` (more than one: each in a subprocess) and
    ``submitit-local``; SLURM throttles by ``cluster.array_parallelism``. ``run_fn`` replaces
    :func:`dimreturn.rl.train.run` (it must be picklable for the subprocess and cluster
    executors). ``compilation_cache``: a directory, None for
    :func:`~dimreturn.compile_cache.default_cache_dir`, False for none. ``wait=False`` returns
    once a SLURM array is submitted. ``deadline``: a ``clock()`` time (default: ``time.time``)
    by which the started runs are expected to end; runs that do not fit, and runs without an
    estimate, are left out and listed in the summary (:mod:`dimreturn.campaign.plan`). ``estimate``:
    the cost table (default :func:`dimreturn.campaign.costs.estimate`). Prints and returns the
    :class:`Summary`.
    """
    if executor not in EXECUTORS:
        raise ValueError(f"executor {executor!r} is not allowed; allowed: {', '.join(EXECUTORS)}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs = {jobs!r} is not allowed; allowed: an integer >= 1")
    cluster = cluster or ClusterOptions()
    started = time.monotonic()
    store = Store(results)
    store.check_writable()  # a bad location fails here, before any training
    skipped = [c for c in configs if store.has(c)]
    todo = [c for c in configs if c.key not in {s.key for s in skipped}]
    slots = cluster.array_parallelism if executor == "slurm" else jobs
    plan = plan_deadline(todo, estimate or default_estimate, slots, deadline, clock())
    # An absolute store path: cluster tasks may start in another working directory.
    task = functools.partial(run_and_store, results=str(store.root.resolve()), run_fn=run_fn,
                             compilation_cache=compilation_cache)
    queue = None
    if executor == "local":
        queue = Queue(todo, plan.seconds, deadline, busy=store.busy)
        outcomes = (_in_process(queue, task, progress, clock) if jobs == 1
                    else _in_subprocesses(queue, task, jobs, store, clock))
    else:  # submitit cannot ask when a slot frees: the simulated schedule selects up front
        outcomes = _on_submitit(plan.order, task, "slurm" if executor == "slurm" else "local", cluster,
                                f"dimreturn-{name}-{budget}", jobs, store, wait)

    finished = []
    bar = _Progress(plan, queue, f"{name} @ {budget}", disable=not progress or not plan.order)
    with signals_raise(signal.SIGTERM), contextlib.closing(outcomes), contextlib.closing(bar):
        for outcome in outcomes:
            finished.append(outcome)
            bar.advance(outcome)
    left = queue.left if queue is not None else plan.left_out + (plan.unknown if deadline is not None else [])
    stored_diverged = [(describe(c), fate) for c in skipped
                       for fate in store.provenance(c)["seeds"] if fate["status"] != "ok"]
    summary = Summary(name, budget, executor, list(configs), skipped, finished, stored_diverged,
                      list(store.quarantined), list(dropped), time.monotonic() - started,
                      [(c, plan.seconds[c.key]) for c in left])
    if verbose:
        print(summary, flush=True)
    return summary


def dry_run(grid: str | Grid, budget: str, results: str | Path, *, jobs: int = 1, deadline: float | None = None,
            estimate: Estimator | None = None, now: float | None = None, **overrides) -> str:
    """The report of ``sweep --dry-run``: a line per config (stored; or missing, with its
    estimate and when the plan starts it at ``jobs``, or that the deadline leaves it out), what
    the budget drops, and the plan's summary line (:meth:`~dimreturn.campaign.plan.Plan.summary`)."""
    grid = get_grid(grid)
    resolved = grid.resolve(budget, **overrides)
    store = Store(results, read_only=True)  # an invalid record is reported, not moved
    missing = [c for c in resolved.configs if not store.has(c)]
    missing_keys = {c.key for c in missing}
    plan = plan_deadline(missing, estimate or default_estimate, jobs, deadline, time.time() if now is None else now)
    starts = {p.config.key: p.start - plan.now for p in plan.started}
    lines = []
    for config in resolved.configs:
        if config.key not in missing_keys:
            lines.append(f"stored   {describe(config)}")
            continue
        seconds = plan.seconds[config.key]
        fate = "no estimate" if seconds is None else f"estimated {hours(seconds)}"
        if config.key in starts:
            fate += f", starts at +{hours(starts[config.key])}"
        elif deadline is not None:
            fate += ": not started under a deadline" if seconds is None else ", left out for the deadline"
        lines.append(f"missing  {describe(config)}  ({fate})")
    lines += resolved.dropped
    runs = len(resolved.configs)
    lines.append(f"{grid.name} at {budget}: {plan.summary(runs, runs - len(missing))}")
    return "\n".join(lines)

