"""The results store: one directory per run, keyed by the hash of its config.

::

    root/<key>/config.json        the canonical config (Config.to_dict)
    root/<key>/metrics.parquet    tidy curves: seed, step, one column per metric
    root/<key>/provenance.json    key, schema version, budget, timings, attempts (processes
                                  the run took, see dimreturn.rl.checkpoint, and for a resumed
                                  run the machine of each in attempts_on), seed fates, code
                                  version, packages, device, CPU instruction set and XLA
                                  settings (see dimreturn.campaign.provenance), the
                                  load average as the run started (sweep.run_and_store)
    root/<key>/extras.npz         optional: arrays the run returned in RunResult.extras
    root/.tmp/                    records being written
    root/.corrupt/<key>-<time>/   records that failed validation, moved aside (never deleted)
    root/failures/<key>-<time>.log  tracebacks of runs that raised

A record is written whole into ``.tmp`` (every file and the directory fsynced) and then renamed
into place, so a reader, a killed sweep or a second writer never sees half a record. A record
that does not validate (its key does not match its config, an old schema, a file missing or
unreadable, curves that make no sense) is reported, moved aside and treated as missing, so the
sweep runs it again. Processes of one machine that need the same config train and store it
under its key's lock (:meth:`Store.lock`), so it is trained and written once.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import re
import shutil
import tempfile
import time
import traceback
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, NamedTuple

import numpy as np
import pandas as pd

from dimreturn.config import SCHEMA_VERSION, Config
from dimreturn.files import fsync_dir, write_atomic, write_synced
from dimreturn.rl.records import RunResult, SeedFate

CONFIG_FILE, METRICS_FILE, PROVENANCE_FILE, EXTRAS_FILE = (
    "config.json", "metrics.parquet", "provenance.json", "extras.npz")
REQUIRED_FILES = (CONFIG_FILE, METRICS_FILE, PROVENANCE_FILE)
#: The config fields that identify a curve in :meth:`Store.load_grid`'s table.
ID_COLUMNS = ("key", "method", "env", "agent", "expansion", "model", "horizon", "particles", "gamma", "budget")
_KEY = re.compile(r"^[0-9a-f]{16}$")
#: Staging entries older than this are leftovers of killed writes (a record is written in seconds).
STALE_STAGING_S = 3600.0


class StoreNotWritable(ValueError):
    """The results store's location cannot hold records (a file, a read-only folder)."""


class CorruptRecordWarning(UserWarning):
    """A stored record failed validation; it was moved aside and will be rerun."""


@dataclass(frozen=True)
class Quarantined:
    key: str
    moved_to: Path
    problems: tuple[str, ...]


class Loaded(NamedTuple):
    """:meth:`Store.load_grid`'s answer: the tidy curves and the configs not (validly) stored."""

    curves: pd.DataFrame
    missing: list[Config]


def _stamp() -> str:
    return time.strftime("%Y%m%dT%H%M%S", time.gmtime()) + f"-{os.getpid()}-{time.monotonic_ns() % 10**9:09d}"


def _json_bytes(obj: Any) -> bytes:
    return (json.dumps(obj, indent=1, sort_keys=True, default=str) + "\n").encode()


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, np.ndarray]:
    flat = {}
    for name, value in tree.items():
        path = f"{prefix}{name}"
        if "/" in str(name):
            raise ValueError(f"extras key {path!r}: '/' separates nesting levels, it cannot be in a name")
        if isinstance(value, Mapping):
            flat.update(_flatten(value, path + "/"))
        else:
            array = np.asarray(value)
            if array.dtype == object:
                raise TypeError(f"extras[{path!r}] is not an array or a number (got {type(value).__name__})")
            flat[path] = array
    return flat


def _unflatten(flat: Mapping[str, np.ndarray]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for path, value in flat.items():
        *parents, leaf = path.split("/")
        node = tree
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return tree


class Store:
    """A directory of run records, one per :attr:`Config.key`. Safe for concurrent writers.

    ``read_only``: what a dry run reads through; an invalid record is reported (a
    :class:`CorruptRecordWarning`) and counted as missing, but left where it is, and writing
    raises."""

    def __init__(self, root: str | os.PathLike, *, read_only: bool = False):
        self.root = Path(root)  # created by the first write; reading a missing store finds nothing
        self.read_only = read_only
        #: Records this object found invalid and moved aside (read-only: would move aside), in order.
        self.quarantined: list[Quarantined] = []

    def path(self, config: Config) -> Path:
        return self.root / config.key

    def keys(self) -> list[str]:
        """Keys of the record directories present (valid or not)."""
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if _KEY.match(p.name) and p.is_dir())

    # ----- reading -------------------------------------------------------------------------
    def problems(self, key: str) -> list[str]:
        """Why the record under ``key`` is not a complete, current record; [] if it is.

        Reads every file; moves nothing (:meth:`has` and :meth:`load` act on the answer).
        """
        return self._read(key)[0]

    def has(self, config: Config) -> bool:
        """Whether a complete, valid record of ``config`` is stored. An invalid one is moved aside."""
        return self._checked(config.key) is not None

    def load(self, config: Config) -> RunResult | None:
        """The stored run of ``config``, or None if there is no valid record (an invalid one is moved aside)."""
        record = self._checked(config.key)
        if record is None:
            return None
        prov = record["provenance"]
        return RunResult(config=record["config"], metrics=record["metrics"],
                         seeds=[SeedFate(**s) for s in prov["seeds"]],
                         compile_s=prov["compile_s"], run_s=prov["run_s"], extras=record["extras"],
                         attempts=prov.get("attempts", 1), attempts_on=prov.get("attempts_on"))

    def provenance(self, config: Config) -> dict[str, Any]:
        """The record's provenance.json (read as is; call :meth:`has` first to validate)."""
        return json.loads((self.path(config) / PROVENANCE_FILE).read_text())

    def load_grid(self, grid, budget: str, **overrides) -> Loaded:
        """All stored curves of a grid at a budget as one tidy table, and the configs missing.

        Columns: :data:`ID_COLUMNS`, then ``seed``, ``step`` and the metric columns.
        ``grid`` is a :class:`~dimreturn.campaign.grids.Grid` or its name; ``overrides`` as for
        :meth:`~dimreturn.campaign.grids.Grid.resolve`.
        """
        from dimreturn.campaign.grids import get_grid

        tables, missing = [], []
        for config in get_grid(grid).resolve(budget, **overrides).configs:
            result = self.load(config)
            if result is None:
                missing.append(config)
                continue
            ids = {name: getattr(config, name) for name in ID_COLUMNS}
            tables.append(result.metrics.assign(**ids))
        if not tables:
            return Loaded(pd.DataFrame(columns=[*ID_COLUMNS, "seed", "step"]), missing)
        curves = pd.concat(tables, ignore_index=True)
        metrics = [c for c in curves.columns if c not in ID_COLUMNS and c not in ("seed", "step")]
        return Loaded(curves[[*ID_COLUMNS, "seed", "step", *metrics]], missing)

    # ----- writing -------------------------------------------------------------------------
    @contextlib.contextmanager
    def lock(self, config: Config) -> Iterator[None]:
        """An exclusive lock on ``config``'s key in this store, across the processes of this
        machine: held while the run is trained and stored (:func:`dimreturn.campaign.sweep.run_and_store`),
        so that a second process needing the same config -- notebooks executed side by side, two
        sweeps of one store -- waits, then finds the record. The lock files live in the temporary
        directory, not in the store, which may be committed."""
        with open(self._lock_file(config), "w") as handle:
            fcntl.flock(handle, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def busy(self, config: Config) -> bool:
        """Whether another process holds ``config``'s lock now (:meth:`lock`), i.e. is training
        it: a sweep starts what no one else is training first (:class:`dimreturn.campaign.plan.Queue`)."""
        with open(self._lock_file(config), "w") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            fcntl.flock(handle, fcntl.LOCK_UN)
            return False

    def _lock_file(self, config: Config) -> Path:
        store_id = hashlib.sha256(str(self.root.resolve()).encode()).hexdigest()[:16]
        folder = Path(tempfile.gettempdir()) / "dimreturn-locks" / store_id
        folder.mkdir(parents=True, exist_ok=True)
        return folder / f"{config.key}.lock"

    def check_writable(self) -> None:
        """Raise :class:`StoreNotWritable` unless records can be written under the root (created
        if missing), so that a bad location fails before any training; then remove the staging
        leftovers of writes killed long ago (fresh ones may be another writer's, kept). A
        read-only store (a dry run) asks the same and leaves everything as it was: the nearest
        existing folder of the root must take a folder (one is made and removed at once; the
        permission bits do not tell, for root or a read-only mount), and nothing is created or
        cleaned up."""
        root = self.root
        if root.exists() and not root.is_dir():
            raise StoreNotWritable(f"{root} is a file, not a directory")
        if self.read_only:
            existing = next(p for p in (root, *root.parents) if p.exists())
            try:
                if not existing.is_dir():
                    raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR))
                os.rmdir(tempfile.mkdtemp(prefix=".writable-", dir=existing))
            except OSError as error:
                raise StoreNotWritable(f"{root} is not a writable directory ({error.strerror or error})") from None
            return
        try:
            (root / ".tmp").mkdir(parents=True, exist_ok=True)
            for folder in (root, root / ".tmp"):  # a record is staged in one and renamed into the other
                os.rmdir(tempfile.mkdtemp(prefix=".writable-", dir=folder))
        except OSError as error:
            raise StoreNotWritable(f"{root} is not a writable directory ({error.strerror or error})") from None
        now = time.time()
        for entry in (root / ".tmp").iterdir():
            try:
                if now - entry.lstat().st_mtime > STALE_STAGING_S:
                    shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()
            except OSError:
                pass  # removed meanwhile, or not ours to remove: a leftover costs only space

    def save(self, result: RunResult, provenance: Mapping[str, Any] | None = None) -> Path:
        """Store a run atomically and return its directory.

        If a valid record of the same key already exists (a second writer finished first, a
        requeued task) that one is kept and this result is discarded.
        """
        config = result.config
        key = config.key
        if self.read_only:
            raise StoreNotWritable(f"{self.root} was opened read-only (a dry run): run {key} is not stored")
        problems = _metrics_problems(result.metrics, config)
        if problems:
            raise ValueError(f"refusing to store run {key} ({config.method}, {config.env}): {'; '.join(problems)}")
        extras = _flatten(result.extras) if result.extras else {}
        prov = dict(provenance or {})
        prov.update(key=key, schema_version=SCHEMA_VERSION, budget=config.budget, method=config.method,
                    compile_s=float(result.compile_s), run_s=float(result.run_s), attempts=int(result.attempts),
                    seeds=[s.to_dict() for s in result.seeds], extras=sorted(extras))
        if result.attempts_on:  # resumed from a checkpoint: where each attempt ran (the rest is the last's)
            prov["attempts_on"] = result.attempts_on
        prov.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%S+00:00", time.gmtime()))

        staging = self.root / ".tmp"
        staging.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f"{key}-", dir=staging))
        try:
            write_synced(tmp / CONFIG_FILE, lambda f: f.write(_json_bytes(config.to_dict())))
            write_synced(tmp / METRICS_FILE, lambda f: result.metrics.to_parquet(f, index=False))
            if extras:
                write_synced(tmp / EXTRAS_FILE, lambda f: np.savez(f, **extras))
            write_synced(tmp / PROVENANCE_FILE, lambda f: f.write(_json_bytes(prov)))
            os.chmod(tmp, 0o755)
            fsync_dir(tmp)
            final = self.root / key
            for _ in range(3):
                try:
                    os.rename(tmp, final)
                    fsync_dir(self.root)
                    return final
                except OSError as e:
                    if e.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                        raise
                if self._checked(key) is not None:  # someone else's complete record: keep it
                    shutil.rmtree(tmp)
                    return final
            raise RuntimeError(f"could not place record {key}: {final} keeps reappearing invalid")
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    def record_failure(self, config: Config, error: BaseException | str) -> Path | None:
        """Keep a failed run's config and traceback in ``failures/``; return the log's path, or
        None where the store cannot be written or is read-only (the failure is then only reported, never raised:
        it must not hide the run's own error)."""
        if self.read_only:
            return None
        text = error if isinstance(error, str) else "".join(
            traceback.format_exception(type(error), error, error.__traceback__))
        folder = self.root / "failures"
        log = folder / f"{config.key}-{_stamp()}.log"
        body = f"run {config.key} ({config.method}, {config.env}, H={config.horizon})\n{config.to_json()}\n\n{text}"
        try:
            write_atomic(log, body.encode())
        except OSError:
            return None
        return log

    # ----- internals -----------------------------------------------------------------------
    def _read(self, key: str) -> tuple[list[str], dict[str, Any]]:
        """(problems, parts): every file of the record read and checked; parts only if no problems."""
        where = self.root / key
        if not where.is_dir():
            return ["no record"], {}
        missing = [f for f in REQUIRED_FILES if not (where / f).is_file()]
        if missing:
            return [f"missing {', '.join(missing)}"], {}
        try:
            config = Config.from_dict(json.loads((where / CONFIG_FILE).read_text()))
        except (OSError, ValueError, TypeError) as e:
            return [f"{CONFIG_FILE} unreadable or invalid: {e}"], {}
        problems = []
        if config.key != key:
            problems.append(f"{CONFIG_FILE} hashes to key {config.key}, not to its directory name {key}")
        try:
            prov = json.loads((where / PROVENANCE_FILE).read_text())
        except (OSError, ValueError) as e:
            return problems + [f"{PROVENANCE_FILE} unreadable: {e}"], {}
        if prov.get("schema_version") != SCHEMA_VERSION:
            problems.append(f"schema version {prov.get('schema_version')!r}, current is {SCHEMA_VERSION}")
        if prov.get("key") != key:
            problems.append(f"{PROVENANCE_FILE} names key {prov.get('key')!r}")
        fates = prov.get("seeds") or []
        if len(fates) != config.seeds:
            problems.append(f"{PROVENANCE_FILE} has {len(fates)} seed fates for {config.seeds} seeds")
        try:
            metrics = pd.read_parquet(where / METRICS_FILE)
        except Exception as e:  # pyarrow raises several types for a damaged file
            return problems + [f"{METRICS_FILE} unreadable: {type(e).__name__}: {e}"], {}
        problems += _metrics_problems(metrics, config)
        extras: dict[str, Any] = {}
        if prov.get("extras"):
            try:
                with np.load(where / EXTRAS_FILE, allow_pickle=False) as f:
                    extras = {k: f[k] for k in f.files}
            except Exception as e:
                problems.append(f"{EXTRAS_FILE} unreadable: {type(e).__name__}: {e}")
            if extras and sorted(extras) != sorted(prov["extras"]):
                problems.append(f"{EXTRAS_FILE} holds {sorted(extras)}, provenance lists {prov['extras']}")
        if problems:
            return problems, {}
        return [], dict(config=config, provenance=prov, metrics=metrics, extras=_unflatten(extras))

    def _checked(self, key: str) -> dict[str, Any] | None:
        """The record's parts if it is valid; else None, after moving an invalid record aside."""
        problems, record = self._read(key)
        if not problems:
            return record
        if problems != ["no record"]:
            self._quarantine(key, problems)
        return None

    def _quarantine(self, key: str, problems: Iterable[str]) -> None:
        problems = tuple(problems)
        if self.read_only:  # reported, not moved: the real run moves it aside and reruns it
            self.quarantined.append(Quarantined(key, self.root / key, problems))
            warnings.warn(CorruptRecordWarning(
                f"record {key} is invalid ({'; '.join(problems)}); left in place (read-only), "
                f"a real run moves it to {self.root / '.corrupt'} and reruns it"), stacklevel=3)
            return
        aside = self.root / ".corrupt"
        aside.mkdir(exist_ok=True)
        target = aside / f"{key}-{_stamp()}"
        try:
            os.rename(self.root / key, target)
        except FileNotFoundError:  # another process moved it first
            return
        self.quarantined.append(Quarantined(key, target, problems))
        warnings.warn(CorruptRecordWarning(
            f"record {key} is invalid ({'; '.join(problems)}); moved to {target}, it will be rerun"), stacklevel=3)


def _metrics_problems(metrics: pd.DataFrame, config: Config) -> list[str]:
    """What is wrong with a metric table for ``config``: the columns and values records.py promises."""
    if not isinstance(metrics, pd.DataFrame):
        return [f"metrics is a {type(metrics).__name__}, not a DataFrame"]
    missing = [c for c in ("seed", "step", "eval_return") if c not in metrics.columns]
    if missing:
        return [f"metrics lack columns {missing}"]
    problems = []
    for col in ("seed", "step"):
        if not pd.api.types.is_integer_dtype(metrics[col]):
            problems.append(f"metrics column {col!r} is {metrics[col].dtype}, not integer")
    if problems:
        return problems
    if len(metrics) and not metrics["seed"].between(0, config.seeds - 1).all():
        problems.append(f"metrics seeds {sorted(set(metrics['seed']))} outside 0..{config.seeds - 1}")
    if len(metrics) and (metrics["step"] < 0).any():
        problems.append("metrics have negative steps")
    if metrics.duplicated(["seed", "step"]).any():
        problems.append("metrics repeat (seed, step) rows")
    bad = [c for c in metrics.columns if c not in ("seed", "step") and not pd.api.types.is_numeric_dtype(metrics[c])]
    if bad:
        problems.append(f"metrics columns {bad} are not numeric")
    return problems
