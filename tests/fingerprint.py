"""Fingerprints of every smoke run: the tool that proves a change "bit-identical at smoke".

Trains each config of every grid at the smoke budget (26 runs, a few minutes on two cores) and
the appendix-A identity on one of them, and writes, per run, a SHA-256 of its metric table (every
column, every value, in order) and its seeds' fates. Run it before and after a change on the same
machine and compare; equal files mean no smoke metric moved (the persistent compilation cache is on, so
programs the change left alone are not compiled again)::

    .venv/bin/python tests/fingerprint.py before.json    # on the old code
    .venv/bin/python tests/fingerprint.py after.json     # on the new code
    .venv/bin/python tests/fingerprint.py --compare before.json after.json

``--envs hopper walker2d`` adds the locomotion tasks' model-free smoke runs, and a compared run
that differs names its columns (a change meant for the learned model moves only the ensemble's).

Bit-identity holds on one machine and one set of packages (XLA's CPU code differs between
processors), so both files must come from the same machine.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd


def digest(table: pd.DataFrame) -> str:
    """SHA-256 over the column names, dtypes and raw bytes of ``table`` (NaN compares equal).

    A column of Python objects (text) is hashed by its values' text, not by its raw bytes (the
    objects' addresses, which differ from process to process)."""
    h = hashlib.sha256()
    for col in table.columns:
        values = np.ascontiguousarray(table[col].to_numpy())
        h.update(f"{col}:{values.dtype}:{values.shape}".encode())
        h.update("\0".join(map(str, values)).encode() if values.dtype == object else values.tobytes())
    return h.hexdigest()


def locomotion_configs(envs) -> list:
    """Per env of ``envs`` (the locomotion tasks, which no smoke grid has), at the smoke budget:
    plain SAC with the smoke probes (oracle and ensemble) and SAC-Retrace at H = 1, the
    model-free kinds of the campaign's records."""
    from dimreturn.config import Config, Probes

    return [c for env in envs for c in (Config(env, budget="smoke", probes=Probes.for_budget("smoke")),
                                        Config(env, budget="smoke", expansion="retrace", horizon=1))]


def fingerprints(envs=()) -> dict[str, dict]:
    from tqdm.auto import tqdm

    from dimreturn.analysis import appendix_a
    from dimreturn.compile_cache import enable_compilation_cache
    from dimreturn.campaign.costs import budget_configs
    from dimreturn.rl.train import Train

    enable_compilation_cache()  # an unchanged program is read back instead of compiled again

    configs = sorted(budget_configs("smoke"), key=lambda c: c.key) + locomotion_configs(envs)
    out = {}
    for config in tqdm(configs, desc="smoke runs"):
        result = Train(config).run(progress=False)
        out[config.key] = {"run": f"{config.method} {config.env} H={config.horizon} P={config.particles} "
                                  f"gamma={config.gamma}" + (" +probes" if config.probes else ""),
                           "metrics": digest(result.metrics),
                           "columns": {c: digest(result.metrics[[c]]) for c in result.metrics.columns},
                           "seeds": [[s.seed, s.status, s.terminated_at] for s in result.seeds]}
    identity_of = next(c for c in configs if c.agent == "sac" and c.method == "sac")
    table = appendix_a.on_policy_identity(identity_of, horizons=(1, 3), windows=16)
    out["appendix_a"] = {"run": f"on_policy_identity of {identity_of.key}", "metrics": digest(table)}
    return out


def compare(before: Path, after: Path) -> int:
    a, b = json.loads(before.read_text()), json.loads(after.read_text())
    shared = sorted(set(a) & set(b))
    moved = [k for k in shared if (a[k]["metrics"], a[k].get("seeds")) != (b[k]["metrics"], b[k].get("seeds"))]
    for k in moved:  # the columns that moved, where both files have them per column
        ca, cb = a[k].get("columns"), b[k].get("columns")
        columns = sorted(c for c in set(ca) | set(cb) if ca.get(c) != cb.get(c)) if ca and cb else []
        print(f"differs: {k} ({a[k]['run']})" + (f": columns {', '.join(columns)}" if columns else ""))
    for name, only in (("before", set(a) - set(b)), ("after", set(b) - set(a))):
        for k in sorted(only):  # a config added or removed (its key changed): nothing to compare
            print(f"only {name}: {k} ({(a if name == 'before' else b)[k]['run']})")
    print(f"{len(shared) - len(moved)} of the {len(shared)} runs in both identical")
    return 1 if moved else 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("paths", nargs="+", type=Path, help="OUT.json, or BEFORE.json AFTER.json with --compare")
    parser.add_argument("--compare", action="store_true")
    parser.add_argument("--envs", nargs="*", default=[], metavar="ENV",
                        help="also the locomotion tasks' model-free smoke runs (e.g. hopper walker2d): "
                             "a few minutes of compile each")
    args = parser.parse_args(argv)
    if args.compare:
        if len(args.paths) != 2:
            parser.error("--compare takes two files: BEFORE.json AFTER.json")
        return compare(*args.paths)
    if len(args.paths) != 1:
        parser.error("give one output file")
    args.paths[0].write_text(json.dumps(fingerprints(args.envs), indent=1, sort_keys=True) + "\n")
    print(f"wrote {args.paths[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
