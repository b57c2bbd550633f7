"""Does a committed record reproduce on this machine? Bitwise, and statistically.

    JAX_PLATFORMS=cpu .venv/bin/python benchmarks/reproduce.py 85478ee580d861eb d7165f1568aae7d5 \
        --isa none AVX2 > book/measured/reproduce.md

Re-runs each committed record (``results/<key>``) once per instruction-set setting, each in a
fresh process with its own empty JAX cache and store: ``none`` leaves XLA:CPU to compile for this
host; any other value is passed as ``XLA_FLAGS=--xla_cpu_max_isa=<value>`` (the highest
instruction set XLA may emit, which fixes the vector width of its reductions). For each re-run:
whether every metric column is bit-identical to the committed record; else the first logged
row that differs and the largest relative difference there; and whether the re-run's
end-of-training score (each seed's mean eval return over the last 10 % of checkpoints, IQM
over seeds) lies inside the committed record's 95 % interval, and the interval of the
difference covers 0 (``dimreturn.analysis.intervals``). Prints markdown.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]


def rerun(key: str, isa: str, where: Path) -> tuple[pd.DataFrame, float]:
    from dimreturn.config import Config

    config = Config.from_dict(json.loads((ROOT / "results" / key / "config.json").read_text()))
    assert config.key == key, f"results/{key} holds config {config.key}"
    env = {**os.environ, "DIMRETURN_JAX_CACHE": str(where / "jaxcache"), "DIMRETURN_CHECKPOINTS": str(where / "ckpt"),
           "JAX_PLATFORMS": "cpu"}
    if isa != "none":
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_cpu_max_isa={isa}").strip()
    code = ("import sys, json; from dimreturn.config import Config; from dimreturn.rl.train import run; "
            "from dimreturn.campaign.store import Store; c = Config.from_dict(json.loads(sys.argv[1])); "
            "Store(sys.argv[2]).save(run(c))")
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code, config.to_json(), str(where / "store")], check=True, env=env)
    return pd.read_parquet(where / "store" / key / "metrics.parquet"), time.perf_counter() - t0


def end_score(metrics: pd.DataFrame) -> np.ndarray:
    from dimreturn.analysis.aggregate import end_scores

    curves = metrics.pivot_table(index="seed", columns="step", values="eval_return").to_numpy()
    return end_scores(curves)


def compare(committed: pd.DataFrame, new: pd.DataFrame) -> dict:
    from dimreturn.analysis import intervals

    columns = [c for c in committed.columns if c in new.columns and np.issubdtype(committed[c].dtype, np.number)]
    a, b = committed[columns].to_numpy(float), new[columns].to_numpy(float)
    same = bool(a.shape == b.shape and np.array_equal(a, b, equal_nan=True))
    first, rel = None, 0.0
    if not same:
        differs = ~((a == b) | (np.isnan(a) & np.isnan(b)))
        row = int(np.flatnonzero(differs.any(axis=1))[0])
        first = int(committed.iloc[row]["step"])
        with np.errstate(invalid="ignore", divide="ignore"):
            rel = float(np.nanmax(np.abs(a[row] - b[row]) / np.maximum(np.abs(a[row]), 1e-30)))
    old, fresh = end_score(committed), end_score(new)
    band = intervals.iqm_interval(old)
    diff = intervals.difference(fresh, old)
    return dict(bitwise=same, columns_differ=int(sum(not np.array_equal(a[:, j], b[:, j], equal_nan=True)
                                                      for j in range(len(columns)))) if not same else 0,
                columns=len(columns), first_step=first, first_rel=rel, committed=band, rerun=float(intervals.iqm_interval(fresh).estimate),
                inside=band.covers(intervals.iqm_interval(fresh).estimate), difference=diff)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("keys", nargs="+", help="committed record keys (results/<key>)")
    parser.add_argument("--isa", nargs="+", default=["none", "AVX2"],
                        help="'none' (this host's) or values of --xla_cpu_max_isa (SSE4_2, AVX, AVX2, AVX512, ...)")
    args = parser.parse_args(argv)
    from dimreturn import machine

    here = machine.cpu_model()
    print(f"<!-- benchmarks/reproduce.py {' '.join(argv or sys.argv[1:])}; this host: {here}, "
          f"{platform.machine()}, {time.strftime('%Y-%m-%d')} -->")
    print("| record | committed on | instruction set here | bit-identical | first differing step (largest relative "
          "difference there) | end score: committed (95 % CI) | re-run | inside | difference (95 % CI) | run (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for key in args.keys:
        committed = pd.read_parquet(ROOT / "results" / key / "metrics.parquet")
        prov = json.loads((ROOT / "results" / key / "provenance.json").read_text())
        method = f"{prov.get('method')} {json.loads((ROOT / 'results' / key / 'config.json').read_text())['env']}"
        for isa in args.isa:
            with tempfile.TemporaryDirectory() as tmp:
                new, seconds = rerun(key, isa, Path(tmp))
            c = compare(committed, new)
            b, d = c["committed"], c["difference"]
            differs = "" if c["bitwise"] else (f"{c['columns_differ']} of {c['columns']} columns; step "
                                               f"{c['first_step']} ({c['first_rel']:.1e})")
            print(f"| {key} ({method}) | {prov.get('cpu')} | {isa} | {'yes' if c['bitwise'] else 'no'} | {differs} | "
                  f"{b.estimate:.1f} ({b.lo:.1f} to {b.hi:.1f}) | {c['rerun']:.1f} | {'yes' if c['inside'] else 'no'} | "
                  f"{d.estimate:.1f} ({d.lo:.1f} to {d.hi:.1f}) | {seconds:.0f} |", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
