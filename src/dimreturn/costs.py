"""What a run costs on this machine: measured segments of the real program, and a fitted model.

A run's wall time is its compile plus its start (init, warm-up, a learned model's pre-training)
plus ``num_intervals`` log intervals. :func:`measure` times exactly these pieces of the real
compiled program of a config: the compile, the start, and the first log intervals. From them a
:class:`Rate` per config kind (env, agent, method, horizon, particles, target analysis) gives
seconds per seed-transition; :class:`CostTable` holds the measured rates, committed as
``book/measured/costs.json``, and :meth:`CostTable.estimate` turns them into an
:class:`Estimate` of any config: measured kinds directly, other horizons by a line in
``horizon * particles`` fitted to the measured ones of the same (env, agent, method).

Interface used by the sweep and the book (implemented below):

``estimate(config, table=None) -> Estimate | None``
    ``None`` when neither a measured rate nor a fit covers the config.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Estimate:
    """A run's estimated cost on the machine of the cost table, in seconds."""

    compile_s: float
    run_s: float
    source: str  # "measured" (this kind was timed) or "fitted" (a line through its family)

    @property
    def total_s(self) -> float:
        return self.compile_s + self.run_s
