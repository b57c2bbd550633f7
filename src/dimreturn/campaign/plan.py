"""Planning runs with their estimated costs: what the missing runs take on ``jobs`` parallel
slots, and which of them fit a deadline.

Estimates come from the cost model (:func:`dimreturn.campaign.costs.default_estimate`: runs measured on
this machine, less what a run's checkpoint already holds). Every function here takes the
estimator as an argument, an :data:`Estimator`, so that tests pass a fake cost table; this
module imports nothing of the cost model.

One scheduling rule serves the dry runs, the progress bar and the executors, :class:`Queue`:
runs are taken longest first, and a slot free at time ``t`` takes the longest remaining run
that ends by the deadline (``t + estimate <= deadline``), skipping those that do not fit. A
run without an estimate is never started under a deadline (nothing says it would end in
time); without a deadline such runs go last. :func:`plan_deadline` simulates ``jobs`` slots
with the queue from ``now``. The local executor asks the same queue at the real clock each
time a slot frees, so the real finishing times replace the simulated ones: a run that ends
early leaves room for a run the simulation left out. Given a ``busy`` test (another process is
training that config now: :meth:`dimreturn.campaign.store.Store.busy`), the queue starts the runs no one
else is training first and waits for the others' records last, so that two processes needing
the same grid (two notebooks, two sweeps of one store) split it instead of one trailing the other.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field
from typing import Callable, Mapping, Optional, Protocol, Sequence

from dimreturn.config import Config


class Estimate(Protocol):
    """What planning reads of a cost estimate (:class:`dimreturn.campaign.costs.Estimate` is one)."""

    total_s: float


#: ``estimate(config) -> Estimate | None``; None: no measurement covers the config.
Estimator = Callable[[Config], Optional[Estimate]]


def seconds_of(configs: Sequence[Config], estimate: Estimator) -> dict[str, float | None]:
    """Each config's estimated wall time in seconds (compile and run), None where unknown."""
    out = {}
    for config in configs:
        e = estimate(config)
        out[config.key] = None if e is None else float(e.total_s)
    return out


class Queue:
    """The runs left to start, longest estimate first; :meth:`take` is the scheduling rule.

    ``seconds``: estimated seconds per config key (None: unknown). ``deadline``: a time on the
    clock the caller passes to :meth:`take` (None: no deadline). Ties keep the given order.
    ``busy``: whether another process is training a config now; such a run is taken only when
    every other run that may start is taken (its slot then waits for the other's record).
    """

    def __init__(self, todo: Sequence[Config], seconds: Mapping[str, float | None], deadline: float | None = None,
                 busy: Callable[[Config], bool] | None = None):
        self.seconds = seconds
        self.deadline = deadline
        self.busy = busy or (lambda config: False)
        self.known = sorted((c for c in todo if seconds[c.key] is not None), key=lambda c: -seconds[c.key])
        self.unknown = [c for c in todo if seconds[c.key] is None]
        self.started: list[Config] = []

    def take(self, now: float) -> Config | None:
        """The run a slot free at ``now`` starts, or None: nothing left that ends by the deadline."""
        fits = [(self.known, i) for i, c in enumerate(self.known)
                if self.deadline is None or now + self.seconds[c.key] <= self.deadline]
        if self.deadline is None:
            fits += [(self.unknown, i) for i in range(len(self.unknown))]
        if not fits:
            return None
        runs, i = next(((runs, i) for runs, i in fits if not self.busy(runs[i])), fits[0])
        return self._start(runs.pop(i))

    def _start(self, config: Config) -> Config:
        self.started.append(config)
        return config

    @property
    def left(self) -> list[Config]:
        """What was not started: the runs that no longer fit, then those without an estimate."""
        return self.known + self.unknown


@dataclass(frozen=True)
class Planned:
    """A run of a plan: when its slot starts it and when it is expected to end."""

    config: Config
    start: float
    end: float


@dataclass
class Plan:
    """What :func:`plan_deadline` expects: the runs started (in start order), the runs left out
    because they do not fit the deadline, the runs without an estimate (started last without
    a deadline, not started with one)."""

    jobs: int
    now: float
    deadline: float | None
    seconds: dict[str, float | None]
    started: list[Planned] = field(default_factory=list)
    left_out: list[Config] = field(default_factory=list)
    unknown: list[Config] = field(default_factory=list)

    @property
    def order(self) -> list[Config]:
        """The configs an executor runs, in the order it starts them."""
        return [p.config for p in self.started] + (self.unknown if self.deadline is None else [])

    @property
    def wall_s(self) -> float:
        """Seconds from ``now`` until the last estimated run ends (runs without an estimate aside)."""
        return max((p.end for p in self.started), default=self.now) - self.now

    @property
    def job_s(self) -> float:
        """Estimated seconds of all started runs together (the job-hours, in seconds)."""
        return sum(p.end - p.start for p in self.started)

    def summary(self, runs: int | None = None, stored: int | None = None) -> str:
        """One line: how many runs are missing and what they take; ``runs``/``stored`` prefix the
        grid's counts. With a deadline, what fits it and what is left out."""
        n = len(self.started) + len(self.left_out) + len(self.unknown)
        head = f"{n} missing" if runs is None else f"{runs} run{'s' * (runs != 1)}, {stored} stored, {n} missing"
        if n == 0:
            return head
        if self.deadline is None:
            words = []
            if self.started:
                of = "" if not self.unknown else f" for {len(self.started)} of them"
                words.append(f"estimated {hours(self.wall_s)} at --jobs {self.jobs} "
                             f"({hours(self.job_s, 'job-hours')}){of}")
            if self.unknown:
                words.append(f"{len(self.unknown)} without an estimate")
            return head + ": " + "; ".join(words)
        words = [f"{len(self.started)} fit the deadline ({hours(self.deadline - self.now)} from now): "
                 f"{hours(self.wall_s)} at --jobs {self.jobs} ({hours(self.job_s, 'job-hours')})"]
        if self.left_out:
            left = sum(self.seconds[c.key] for c in self.left_out)
            words.append(f"{len(self.left_out)} left out for the deadline ({hours(left, 'job-hours')})")
        if self.unknown:
            words.append(f"{len(self.unknown)} not started without an estimate")
        return head + ": " + "; ".join(words)


def plan_deadline(todo: Sequence[Config], estimate: Estimator, jobs: int, deadline: float | None = None,
                  now: float = 0.0) -> Plan:
    """Simulate ``jobs`` slots, all free at ``now``, taking runs from a :class:`Queue` until
    nothing left fits ``deadline`` (a time on the same clock as ``now``; None: no deadline)."""
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs = {jobs!r} is not allowed; allowed: an integer >= 1")
    seconds = seconds_of(todo, estimate)
    queue = Queue(todo, seconds, deadline)
    plan = Plan(jobs, now, deadline, seconds)
    free = [(now, slot) for slot in range(jobs)]  # (when the slot is free, slot)
    while free:
        t, slot = heapq.heappop(free)
        config = queue.take(t)
        if config is None:
            continue  # nothing fits from t on: the slot stays idle
        if seconds[config.key] is None:  # no deadline, no estimate: runs, but takes no simulated time
            plan.unknown.append(config)
            heapq.heappush(free, (t, slot))
            continue
        plan.started.append(Planned(config, t, t + seconds[config.key]))
        heapq.heappush(free, (t + seconds[config.key], slot))
    plan.left_out = list(queue.known)
    if deadline is not None:
        plan.unknown = list(queue.unknown)
    return plan


def hours(seconds: float, unit: str = "h") -> str:
    """'12.5 h', '0.04 h': hours, with two decimals below a tenth of an hour."""
    h = seconds / 3600
    return f"{h:.1f} {unit}" if h >= 0.1 or h == 0 else f"{h:.2f} {unit}"
