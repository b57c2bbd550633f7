"""The device JAX will use, and what runs cost on it, said before anything trains.

:func:`local_device` names the device a run started here would use (JAX's first device). Where
``JAX_PLATFORMS`` is not ``cpu`` it asks a short subprocess: a process that has opened a GPU
holds most of its memory (JAX preallocates), which the sweep's worker processes then lack.

:func:`estimator` estimates a config's device-seconds on a device: from the cost probes made on
that device (:meth:`dimreturn.campaign.costs.CostTable.for_device`), and on an accelerator without such a probe from the paper's own A100 timings,
``tab:computation_times`` (:data:`PAPER_TABLE`, the table's LaTeX rows as the paper has them),
scaled by the work of the run: FLOPs of one update (the package's ``measured/flops.json``,
:mod:`dimreturn.campaign.flops`) x updates x seeds, over the same for the table's cell
(:func:`paper_estimate`). :func:`cost_line` sums the missing runs of a budget in words, each
estimate labelled by its source; :func:`refusal` is the one line with which the book and the
sweep refuse to start the paper budget on a CPU without ``--yes``.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from typing import Callable, Sequence

from dimreturn.config import Config

#: The Makefile's virtual environment for ``DEVICE=cuda`` (``environment-cuda.lock``).
CUDA_VENV = ".venv-cuda"


@dataclass(frozen=True)
class Device:
    """Where runs go: ``platform`` ``cpu``, ``gpu`` or ``tpu``; ``kind`` JAX's ``device_kind``
    (``NVIDIA H100 80GB HBM3``; ``cpu`` for a CPU); ``count`` such devices; ``where``: ``here``,
    or the cluster's words for tasks that run elsewhere."""

    platform: str
    kind: str
    count: int = 1
    where: str = "here"

    @property
    def accelerator(self) -> bool:
        return self.platform != "cpu"

    @property
    def label(self) -> str:
        """What a cost probe records of its device (:func:`dimreturn.campaign.costs.device_label`)."""
        from dimreturn.campaign.costs import device_label

        return device_label(self.platform, self.kind)

    def __str__(self) -> str:
        what = "cpu" if not self.accelerator else f"{self.platform}, {self.count} x {self.kind}"
        return what if self.where == "here" else f"{what} ({self.where})"


_PROBE = ("import json, jax; d = jax.devices(); "
          "print(json.dumps(dict(platform=d[0].platform, kind=d[0].device_kind, count=len(d))))")


def local_device() -> Device:
    """The device JAX gives a run started here: in this process under ``JAX_PLATFORMS=cpu``, else in
    a subprocess (this one then holds no GPU memory). Raises RuntimeError with JAX's last line if
    JAX cannot start (e.g. ``JAX_PLATFORMS=cuda`` and no GPU)."""
    if os.environ.get("JAX_PLATFORMS", "").strip().lower() == "cpu":
        import jax

        devices = jax.devices()
        return Device(devices[0].platform, devices[0].device_kind, len(devices))
    done = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True)
    if done.returncode != 0:
        last = [line for line in done.stderr.splitlines() if line.strip()][-1:] or [f"exit {done.returncode}"]
        raise RuntimeError(f"JAX could not start a device (JAX_PLATFORMS={os.environ.get('JAX_PLATFORMS', '')!r}): "
                           f"{last[0]}")
    found = json.loads(done.stdout.strip().splitlines()[-1])
    return Device(found["platform"], found["kind"], found["count"])


# ----- the paper's A100 timings ------------------------------------------------------------------
#: tab:computation_times of arXiv 2412.20537 (appendix, "Computation Times": "the computation times
#: on an NVIDIA A100 GPU" of SAC with oracle dynamics), its rows as the paper's LaTeX has them;
#: ``tests/test_device.py`` compares them with the paper where its source is at hand.
PAPER_TABLE = r"""
     \textbf{H} & \textbf{0} & \textbf{1} & \textbf{3} & \textbf{5} & \textbf{10} & \textbf{20} & \textbf{30} \\
     \midrule\midrule
     \textbf{InvertedPendulum} \\
     \SAC{}-\CExpansion{}  & 6m &  8m & 10m & 12m & 18m & 28m & 42m \\
     \SAC{}-\AExpansion{}  & 6m & 14m & 30m & 42m & 1h  & 2h  & 3h \\
     \RETRACE{} & 6m &  6m &  7m &  8m & 10m & 14m & 18m \\
     \midrule
     \textbf{Hopper \& Walker2d} \\
     \SAC{}-\CExpansion{}  & 20m & 1h20m  & 2h30m  & 5h30m  & 10h30m  & 20h20m  & 30h20m \\
     \SAC{}-\AExpansion{}  & 20m & 9h 40m & 35h    & 55h    & 114h    & 167h    & 278h \\
     \RETRACE{} & 20m & 20m    & 22m    & 23m    & 27m     & 30m     &  40m   \\
     \midrule
     \textbf{HalfCheetah} \\
     \SAC{}-\CExpansion{}  & 40m & 3h15m & 5h 40m & 13h  & 25h  & 49h & 77h \\
     \SAC{}-\AExpansion{}  & 40m & 30h   & 62h    & 100h & 168h &  -  &  -  \\
     \RETRACE{} & 40m & 41m   & 45m    &  50m &  52m &  1h & 1h30m\\
"""
#: The table's row groups and rows: its env groups, and its methods as our expansions.
_GROUPS = {"InvertedPendulum": ("inverted_pendulum",), r"Hopper \& Walker2d": ("hopper", "walker2d"),
           "HalfCheetah": ("halfcheetah",)}
_ROWS = {r"\SAC{}-\CExpansion{}": "critic", r"\SAC{}-\AExpansion{}": "actor", r"\RETRACE{}": "retrace"}
#: The env whose rows stand for an env the table lacks (one env in parallel, as Cartpole and MinAtar).
_STAND_IN = "inverted_pendulum"


def _duration_s(cell: str) -> float | None:
    """'1h20m', '9h 40m', '6m', '3h' -> seconds; '-' -> None."""
    cell = cell.strip()
    if cell == "-":
        return None
    m = re.fullmatch(r"(?:(\d+)h)?\s*(?:(\d+)m)?", cell)
    if not m or not cell:
        raise ValueError(f"tab:computation_times: cannot read the duration {cell!r}")
    return 3600.0 * int(m.group(1) or 0) + 60.0 * int(m.group(2) or 0)


def paper_times(text: str = PAPER_TABLE) -> dict[tuple[str, str, int], float]:
    """``{(env, expansion, H): A100 seconds}`` of the table's rows (``none`` at H = 0: its
    baseline column, the same for every row of a group); a cell ``-`` is left out."""
    times, horizons, envs = {}, None, None
    for line in text.strip().splitlines():
        cells = [c.strip() for c in re.split(r"(?<!\\)&", line.strip().rstrip("\\").strip())]
        if cells[0].startswith(r"\midrule"):
            continue
        if cells[0] == r"\textbf{H}":
            horizons = [int(re.sub(r"\D", "", c)) for c in cells[1:]]
            continue
        group = re.fullmatch(r"\\textbf\{(.*)\}", cells[0])
        if group and len(cells) == 1:
            envs = _GROUPS[group.group(1)]
            continue
        expansion = _ROWS[cells[0]]
        for h, cell in zip(horizons, cells[1:]):
            seconds = _duration_s(cell)
            for env in envs:
                if seconds is not None:
                    times[(env, "none" if h == 0 else expansion, h)] = seconds
    return times


_PAPER_TIMES: dict | None = None
_FLOPS = None


def _flop_count(config: Config) -> float | None:
    """FLOPs of one update of ``config`` from the committed table (none traced here: an estimate
    must be quick), or None."""
    global _FLOPS
    if _FLOPS is None:
        from dimreturn.campaign.flops import FlopTable

        _FLOPS = FlopTable.load()
    count = _FLOPS.counts.get(config.key)
    return None if count is None or not _FLOPS.current else float(count.flops)


def _work(config: Config) -> float | None:
    """FLOPs of the run's updates: one update's x updates (collected transitions after the warm-up
    x updates per transition) x seeds; None without a FLOP count."""
    flops = _flop_count(config)
    if flops is None:
        return None
    agent = config.dqn if config.discrete else config.continuous
    return flops * (config.total_steps - config.min_replay) * agent.updates_per_step * config.seeds


def paper_cell(config: Config) -> Config:
    """The run of tab:computation_times that stands for ``config``: SAC at the paper budget with
    oracle dynamics, on ``config``'s env (InvertedPendulum for an env the table lacks), its
    expansion (critic for DQN's), at the table's horizon nearest ``config``'s that has a time."""
    global _PAPER_TIMES
    _PAPER_TIMES = _PAPER_TIMES or paper_times()
    env = config.env if any(k[0] == config.env for k in _PAPER_TIMES) else _STAND_IN
    expansion = config.expansion if config.horizon > 0 else "none"
    horizons = [h for (e, x, h) in _PAPER_TIMES if e == env and x == expansion]
    horizon = min(horizons, key=lambda h: (abs(h - config.horizon), h))
    model = "oracle" if expansion in ("critic", "actor") else None
    return Config(env, agent="sac", expansion=expansion, model=model, horizon=horizon, budget="paper")


def paper_estimate(config: Config):
    """``config``'s A100 seconds from tab:computation_times (:func:`paper_cell`): the cell's time,
    as it is where ``config`` is that run, else scaled by :func:`_work` (FLOPs of one update x
    updates x seeds) of ``config`` over the cell's; None where a FLOP count is missing. Source
    ``paper`` or ``paper x FLOPs``; the time is all run (the table does not split off compiling)."""
    from dimreturn.campaign.costs import Estimate

    cell = paper_cell(config)
    seconds = _PAPER_TIMES[(cell.env, cell.expansion, cell.horizon)]
    if cell.key == config.key:
        return Estimate(0.0, seconds, "paper")
    work, cell_work = _work(config), _work(cell)
    if work is None or cell_work is None:
        return None
    return Estimate(0.0, seconds * work / cell_work, "paper x FLOPs")


# ----- estimates on a device ----------------------------------------------------------------------
def estimator(device: Device, table=None) -> Callable:
    """An :data:`~dimreturn.campaign.plan.Estimator` for runs on ``device``: the probes of ``table``
    (default: the committed ``costs.json``, or ``$DIMRETURN_COSTS``) made on that device, less what a
    run's checkpoint holds (:func:`dimreturn.campaign.costs.default_estimate`); on an accelerator, where
    they give none, :func:`paper_estimate`. On a CPU the paper's A100 times are no estimate of a
    run's time, so the planner does not use them there."""
    from dimreturn.campaign.costs import CostTable, default_estimate

    probes = (table or CostTable.load()).for_device(device.label)

    def estimate(config: Config):
        measured = default_estimate(config, probes)
        if measured is not None or not device.accelerator:
            return measured
        return paper_estimate(config)

    return estimate


def cost_line(device: Device, missing: Sequence[Config], estimate: Callable | None = None) -> str:
    """The missing runs' device-hours on ``device`` in one line, by source: measured (this device's
    probes, or a line through them), from the paper's A100 table, or that table scaled by FLOPs.
    ``estimate``: an :data:`~dimreturn.campaign.plan.Estimator` (default :func:`estimator`); the paper's
    table fills in where it has none."""
    estimate = estimate or estimator(device)
    by_source: dict[str, float] = {}
    unknown = 0
    for config in missing:
        e = estimate(config) or paper_estimate(config)
        if e is None:
            unknown += 1
            continue
        source = e.source if e.source.startswith("paper") else "measured"
        by_source[source] = by_source.get(source, 0.0) + e.total_s / 3600
    words = {"measured": f"measured on {device.label}", "paper": "A100 hours of the paper's tab:computation_times",
             "paper x FLOPs": "that table scaled by FLOPs per update"}
    parts = [f"{hours:,.1f} {words[source]}" for source, hours in sorted(by_source.items(), key=lambda kv: kv[0])]
    total = sum(by_source.values())
    text = (f"{len(missing)} missing run{'' if len(missing) == 1 else 's'}, estimated {total:,.1f} device-hours"
            + (f" ({'; '.join(parts)})" if parts else ""))
    return text + (f"; {unknown} without an estimate" if unknown else "")


def refusal(command: str, device: Device, line: str) -> str:
    """The one line with which ``command`` refuses the paper budget on a CPU."""
    return (f"dimreturn {command}: refused: budget paper on {device}: {line} (a CPU takes far longer than an "
            f"A100); the paper budget is for a GPU (make book BUDGET=paper DEVICE=cuda) or a cluster; pass --yes "
            f"to start it on this CPU anyway")
