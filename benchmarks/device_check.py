"""The steps of ``benchmarks/device_check.sh`` (one NVIDIA GPU, under 9 minutes), each writing into OUT.

    python benchmarks/device_check.py plan   --out OUT --seconds S   # the dry run: what would run, and its estimate
    python benchmarks/device_check.py device --out OUT               # the device JAX uses; exit 3 if not a GPU
    python benchmarks/device_check.py probes --out OUT               # cost probes (dimreturn.campaign.costs.measure)
    python benchmarks/device_check.py ratios --out OUT               # their per-step ratios against the paper's

The probes are those of :data:`PROBES`, paper budget, in that order (the paper's headline ratios
first: Hopper, CE-oracle H=5 about 16.5x H=0, Retrace H=5 about 1.15x), each in its own process
(:func:`dimreturn.campaign.costs.measure_missing`), into ``OUT/costs.json``: a cost table of this GPU, which
the sweep that follows plans with (``DIMRETURN_COSTS``). Killed (the script's time limit), what
was probed is kept.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

from dimreturn.config import Config, describe

#: Envs of the probes, and the vectorised env steps of a timed segment (Hopper's 128 envs make
#: each step 128 updates: 8 of them are about 1,000 updates).
PROBE_ENVS = {"hopper": 8, "inverted_pendulum": None}
HORIZONS = (1, 3, 5)
GRID, SWEEP_ENV = "sac_main", "inverted_pendulum"


def _config(env: str, expansion: str, horizon: int) -> Config:
    model = "oracle" if expansion == "critic" else None
    return Config(env, agent="sac", expansion=expansion if horizon else "none", model=model if horizon else None,
                  horizon=horizon, budget="paper")


def probes() -> list[Config]:
    """H = 0, CE-oracle and Retrace at H = 5 of each env first, then H = 1 and 3."""
    first = [_config(env, x, h) for env in PROBE_ENVS for x, h in (("none", 0), ("critic", 5), ("retrace", 5))]
    rest = [_config(env, x, h) for env in PROBE_ENVS for h in HORIZONS[:-1] for x in ("critic", "retrace")]
    return first + rest


def plan(out: Path, seconds: float, install_s: float = 120.0, probes_s: float = 300.0,
         wheels: Path | None = None) -> int:
    """The dry run: nothing installed, no device opened, nothing written."""
    from dimreturn.campaign import device as dev
    from dimreturn.campaign.sweep import dry_run

    print(f"device check into {out}, {seconds:.0f} s in all")
    if wheels is None:
        print(f"1. install: make venv DEVICE=cuda  (.venv-cuda from environment-cuda.lock; about {install_s:.0f} s)")
    else:
        found = sorted(p.name for p in wheels.glob("*.whl"))
        print(f"1. install: the image's python3 and its JAX, with the {len(found)} wheels of {wheels} beside it "
              f"(pip --target, first on PYTHONPATH): {', '.join(found)}")
    print("2. device: what JAX finds (stop unless it is a GPU)")
    print(f"3. cost probes, paper budget, at most {probes_s:.0f} s, into {out / 'costs.json'}:")
    for c in probes():
        steps = PROBE_ENVS[c.env]
        print(f"   {describe(c)}" + (f"  (segments of {steps} env steps)" if steps else ""))
    print(f"4. ratios: {out / 'ratios.md'} (each probe's seconds per env step over H = 0's, beside the paper's)")
    left = seconds - install_s - probes_s
    gpu = dev.Device("gpu", "GPU")  # whichever it is: no probe of it yet, so the paper's A100 times
    print(f"5. missing paper-budget runs of {GRID} on {SWEEP_ENV} that fit the {left:.0f} s left, into "
          f"{out / 'results'} (estimates from the paper's A100 table until step 3 has probed the GPU):")
    now = time.time()
    print(dry_run(GRID, "paper", out / "results", jobs=1, deadline=now + left, estimate=dev.estimator(gpu), now=now,
                  envs=[SWEEP_ENV]))
    return 0


def device(out: Path) -> int:
    from dimreturn.campaign.device import local_device

    found = local_device()
    print(f"device: {found}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "device.txt").write_text(f"{found}\n")
    if found.platform != "gpu":
        print("device_check: JAX finds no GPU (is the NVIDIA driver there? JAX_PLATFORMS unset?); stopping",
              file=sys.stderr)
        return 3
    return 0


def run_probes(out: Path) -> int:
    from dimreturn.campaign import costs

    out.mkdir(parents=True, exist_ok=True)
    table = out / "costs.json"
    for config in probes():  # one at a time, each with its own segment length
        worker = functools.partial(costs.probe_worker, steps=PROBE_ENVS[config.env])
        costs.measure_missing("paper", table, worker=worker, configs=[config])
    return 0


def ratios(out: Path) -> int:
    """``ratios.md`` and ``ratios.json``: per env and method, seconds per env step (all its updates)
    at each H over H = 0's, with the paper's whole-run ratios (tab:computation_times) beside them."""
    from dimreturn.campaign.costs import CostTable
    from dimreturn.campaign.device import paper_times

    table = CostTable.load(out / "costs.json")
    paper = paper_times()
    step = {(p.cfg.env, p.cfg.expansion, p.cfg.horizon): p.cost("step") for p in table.probes.values()}
    device = sorted({p.device for p in table.probes.values()})
    rows, lines = [], [f"Probes on {', '.join(device) or 'nothing'} (paper budget, `benchmarks/device_check.sh`): "
                       "seconds per vectorised env step with its updates, over H = 0's; the paper's ratio is its "
                       "whole-run time over H = 0's on an A100 (tab:computation_times).", "",
                       "| env | method | H | ms per env step | over H = 0 | paper's ratio |", "|---|---|---|---|---|---|"]
    for env in PROBE_ENVS:
        base = step.get((env, "none", 0))
        for expansion in ("critic", "retrace"):
            for h in (0, *HORIZONS):
                s = step.get((env, "none" if h == 0 else expansion, h))
                ours = s / base if s is not None and base else None
                theirs = paper[(env, "none" if h == 0 else expansion, h)] / paper[(env, "none", 0)]
                rows.append(dict(env=env, expansion=expansion, horizon=h, step_s=s, ratio=ours, paper_ratio=theirs))
                lines.append(f"| {env} | {'CE-oracle' if expansion == 'critic' else 'Retrace'} | {h} | "
                             f"{'not probed' if s is None else f'{1e3 * s:.1f}'} | "
                             f"{'' if ours is None else f'{ours:.2f}x'} | {theirs:.2f}x |")
    (out / "ratios.json").write_text(json.dumps(rows, indent=1) + "\n")
    (out / "ratios.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("step", choices=("plan", "device", "probes", "ratios"))
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--seconds", type=float, default=540.0, help="plan: the whole check's time")
    p.add_argument("--wheels", type=Path, default=None, help="plan: the wheel folder of device_check.sh --wheels")
    args = p.parse_args(argv)
    if args.step == "plan":
        return plan(args.out, args.seconds, wheels=args.wheels)
    return {"device": device, "probes": run_probes, "ratios": ratios}[args.step](args.out)


if __name__ == "__main__":
    sys.exit(main())
