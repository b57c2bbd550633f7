"""Checkpoints of a training run, so that a killed run resumes where it stood.

A run (:meth:`dimreturn.rl.train.Train.execute`) saves its whole state at a log-interval boundary,
at least every ``every_s`` seconds of compute: the :class:`~dimreturn.rl.train.RunnerState` of all
seeds (agent and optimiser, replay, normaliser, env state, PRNG keys, step, divergence fields),
the metrics of the intervals so far and its timings. Rerunning the same config with the same
code resumes from there, and since the state is restored bit for bit and the program is the same,
the record is the one an uninterrupted run would have produced. What is lost to a kill is the
compute since the last checkpoint.

One checkpoint per run, one file: ``<root>/<config key>/checkpoint.npz`` (``<key>-offset<n>``
for seeds counted from ``seed_offset = n``). The root is ``$DIMRETURN_CHECKPOINTS``, else
``$XDG_CACHE_HOME/dimreturn/checkpoints`` (``~/.cache/...``, as the compilation cache):
outside the results store and the checkout, so that a fresh checkout on the same machine, and a
requeued cluster task on another node of a cluster whose home directory is shared, finds it.
On a cluster whose home is not shared across nodes (or is too small: a checkpoint holds the
filled part of the replay) set ``DIMRETURN_CHECKPOINTS`` to a shared filesystem; ``off``
turns checkpointing off. ``$DIMRETURN_CHECKPOINT_EVERY_S`` overrides the default interval.

The file is a NumPy ``.npz``: the leaves of the flattened state (``state/<i>``), the metric
history stacked over intervals (``history/<name>``, ``[intervals, seeds]``) and ``meta``, a small
JSON text (fingerprint, interval, step, timings, attempts). The tree structure is not stored: it
comes from the live template, the shapes of ``start``'s output for this config, which also
checks every leaf's shape and dtype. A replay is stored up to its filled rows: it is
preallocated at ``max_replay`` rows but written from row 0 on, one row at a time, so the rows
past the largest ``size`` are the zeros it was created with and are put back as such.

Written atomically: into a temporary sibling file, fsynced, then renamed over the previous one,
so a kill during the write leaves the previous checkpoint whole. A checkpoint belongs to one
config and one code (:func:`fingerprint`: the config key, the seed offset, a hash of this
package's sources, the jax and jaxlib versions); any other one is removed with a warning and
the run starts afresh. :func:`dimreturn.campaign.sweep.run_and_store` removes a run's checkpoint once
its record is stored. Two processes running the same config at once (two sweeps into two
stores) would share its checkpoint: each file is whole and the last rename wins, but the first
to store its record removes the checkpoint under the other.

Why not orbax (orbax-checkpoint is in the lock, through brax and flax): the state is one pytree of
arrays restored into the same program, which ``numpy.savez`` and one rename cover; what
orbax adds (asynchronous and sharded multi-host saves, step directories, its own commit
protocol over several files) does not apply here, while the trimmed replay and the
fingerprint would need code of ours either way.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import time
import warnings
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from dimreturn import machine
from dimreturn.config import Config
from dimreturn.files import write_atomic

#: Environment variable naming the checkpoint root; "off" turns checkpointing off.
ROOT_ENV = "DIMRETURN_CHECKPOINTS"
#: Environment variable overriding :data:`EVERY_S`.
EVERY_ENV = "DIMRETURN_CHECKPOINT_EVERY_S"
#: Tests only: seconds to sleep between writing the temporary file and renaming it into place.
PAUSE_ENV = "DIMRETURN_CHECKPOINT_PAUSE_S"
#: Default seconds of compute between checkpoints.
EVERY_S = 600.0
FILE = "checkpoint.npz"
#: Bumped when the file's layout changes; part of the fingerprint.
FORMAT = 1


def default_root() -> Path | None:
    """``$DIMRETURN_CHECKPOINTS`` ("off": None), else ``$XDG_CACHE_HOME/dimreturn/checkpoints``."""
    chosen = os.environ.get(ROOT_ENV)
    if chosen:
        return None if chosen.lower() == "off" else Path(chosen).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "dimreturn" / "checkpoints"


def directory(config: Config, seed_offset: int = 0, root: str | os.PathLike | None = None) -> Path | None:
    """The run's checkpoint directory under ``root`` (default :func:`default_root`; None if off)."""
    base = Path(root).expanduser() if root is not None else default_root()
    if base is None:
        return None
    return base / (config.key if seed_offset == 0 else f"{config.key}-offset{seed_offset}")


#: Subpackages no training process runs (the statistics, figures and the book's notebook runtime
#: and build): a change there leaves every checkpoint resumable.
NOT_TRAINING = ("analysis", "book")


@functools.lru_cache(maxsize=None)
def source_digest() -> str:
    """sha256 over the package's ``.py`` files that training runs (relative path and contents, in
    path order; :data:`NOT_TRAINING` left out)."""
    package = Path(__file__).resolve().parents[1]  # the package, not only this floor
    digest = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        if path.relative_to(package).parts[0] in NOT_TRAINING:
            continue
        digest.update(path.relative_to(package).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


def code_fingerprint() -> dict[str, Any]:
    """The code part of a :func:`fingerprint`: the file layout, the training sources, jax and jaxlib."""
    return dict(format=FORMAT, source=source_digest(), jax=metadata.version("jax"), jaxlib=metadata.version("jaxlib"))


def fingerprint(config: Config, seed_offset: int = 0) -> dict[str, Any]:
    """What a checkpoint must match to be resumed: the run (config and seeds) and the code."""
    return dict(key=config.key, seed_offset=seed_offset, **code_fingerprint())


def progress(config: Config, seed_offset: int = 0, root: str | os.PathLike | None = None) -> float:
    """The fraction of ``config``'s log intervals (``num_evals``) its checkpoint holds, read from
    the file's metadata only: 0 without a checkpoint, or with one that this code would not resume
    (another run's or code's fingerprint, or a file that does not read back)."""
    where = directory(config, seed_offset, root)
    path = where / FILE if where is not None else None
    if path is None or not path.is_file():
        return 0.0
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
    except Exception:  # damaged or half-written elsewhere: load() would discard it
        return 0.0
    if meta.get("fingerprint") != fingerprint(config, seed_offset):
        return 0.0
    return min(1.0, int(meta["interval"]) / config.num_evals)


def listing(root: str | os.PathLike | None = None) -> list[dict[str, Any]]:
    """Every checkpoint under ``root`` (default :func:`default_root`), from the files' metadata
    only: its directory name (the config key, ``-offset<n>`` for a seed offset), interval and
    step reached, the run time summed over its attempts, when it was saved, the machine of each
    attempt (:func:`dimreturn.machine.summary`: the last one's commit is a checkout that resumes
    it), and what differs from this code's fingerprint for its key ([] : this code resumes it).
    A file that does not read back is listed with its ``error``."""
    base = Path(root).expanduser() if root is not None else default_root()
    rows = []
    for path in sorted(base.glob(f"*/{FILE}")) if base is not None and base.is_dir() else []:
        row: dict[str, Any] = dict(name=path.parent.name, path=str(path), bytes=path.stat().st_size)
        try:
            with np.load(path, allow_pickle=False) as f:
                meta = json.loads(str(f["meta"]))
        except Exception as error:  # damaged: a run would discard it
            rows.append({**row, "error": f"{type(error).__name__}: {error}"})
            continue
        theirs = meta["fingerprint"]
        ours = dict(theirs, **code_fingerprint())
        rows.append({**row, **{k: meta.get(k) for k in ("interval", "step", "run_s", "saved", "attempts", "attempts_on")},
                     "key": theirs.get("key"), "differs": sorted(k for k in ours if ours[k] != theirs.get(k))})
    return rows


def remove(config: Config, seed_offset: int = 0, root: str | os.PathLike | None = None) -> None:
    """Delete the run's checkpoint, if any (its record is stored: nothing left to resume)."""
    where = directory(config, seed_offset, root)
    if where is not None:
        Checkpoint(where, {}).remove()


@dataclass
class Saved:
    """A checkpoint read back: the state (NumPy leaves), the metrics of each interval so far
    (``{name: [seeds]}``), the first attempt's compile time, the run time summed over the
    attempts up to the save, the number of those attempts and the machine each ran on."""

    state: Any
    history: list[dict[str, np.ndarray]]
    compile_s: float
    run_s: float
    attempts: int
    #: The machine of each attempt up to the save (:func:`dimreturn.machine.summary`).
    attempts_on: list[dict[str, Any]]


def _is_replay(x: Any) -> bool:
    from dimreturn.rl import replay as rb

    return isinstance(x, rb.Replay)


def _trimmed(replay):
    """A replay (leading seed axis) without the rows no seed has written: ``data[:, :max(size)]``."""
    return replay.replace(data=replay.data[:, :int(np.max(replay.size))])


def _padded(replay, like):
    """A trimmed replay back at the capacity of ``like`` (its template), the rest zeros."""
    data = np.zeros(like.data.shape, like.data.dtype)
    data[:, :replay.data.shape[1]] = replay.data
    return replay.replace(data=data)


def _restored(template: Any, leaves: list[np.ndarray]) -> Any:
    """The saved leaves as the template's tree, replays padded back, every leaf's shape and dtype checked."""
    import jax

    specs, treedef = jax.tree_util.tree_flatten(template)
    if len(leaves) != len(specs):
        raise ValueError(f"{len(leaves)} arrays for a state of {len(specs)}")
    state = jax.tree_util.tree_map(lambda x, like: _padded(x, like) if _is_replay(x) else x,
                                   jax.tree_util.tree_unflatten(treedef, leaves), template, is_leaf=_is_replay)
    for i, (x, spec) in enumerate(zip(jax.tree_util.tree_leaves(state), specs)):
        if x.shape != spec.shape or x.dtype != spec.dtype:
            raise ValueError(f"array {i} is {x.dtype}{list(x.shape)}, the run's is {spec.dtype}{list(spec.shape)}")
    return state


class Checkpoint:
    """The checkpoint of one run: its file, the fingerprint it must carry, how often to save."""

    def __init__(self, where: Path, fingerprint: dict[str, Any], every_s: float = EVERY_S):
        self.where = Path(where)
        self.path = self.where / FILE
        self.fingerprint = fingerprint
        self.every_s = every_s
        self._last = time.perf_counter()
        self._earlier: list[dict[str, Any]] = []  # the machines of the attempts before this one

    @classmethod
    def of(cls, config: Config, seed_offset: int = 0, checkpoints: bool | str | os.PathLike = True,
           every_s: float | None = None) -> "Checkpoint | None":
        """The checkpoint of ``config``'s run, or None without checkpoints. ``checkpoints``: True
        for :func:`default_root`, a directory for another root, False for none. ``every_s``:
        default ``$DIMRETURN_CHECKPOINT_EVERY_S``, else :data:`EVERY_S`; 0 saves every interval."""
        if checkpoints is False or checkpoints is None:
            return None
        where = directory(config, seed_offset, None if checkpoints is True else checkpoints)
        if where is None:
            return None
        if every_s is None:
            every_s = float(os.environ.get(EVERY_ENV) or EVERY_S)
        return cls(where, fingerprint(config, seed_offset), every_s)

    def due(self) -> bool:
        """Whether ``every_s`` seconds have passed since the last save (or the load)."""
        return time.perf_counter() - self._last >= self.every_s

    def save(self, state: Any, history: list[dict[str, Any]], compile_s: float, run_s: float,
             attempts: int) -> None:
        """Write the state (on the device or not) and the metrics so far, atomically."""
        import jax

        host = jax.tree_util.tree_map(lambda x: _trimmed(x) if _is_replay(x) else x,
                                      jax.device_get(state), is_leaf=_is_replay)
        leaves = jax.tree_util.tree_leaves(host)
        arrays = {f"state/{i}": np.asarray(x) for i, x in enumerate(leaves)}
        arrays.update({f"history/{name}": np.stack([m[name] for m in history]) for name in history[0]})
        meta = dict(fingerprint=self.fingerprint, interval=len(history), step=int(np.max(history[-1]["step"])),
                    compile_s=compile_s, run_s=run_s, attempts=attempts, attempts_on=self.attempts_on(),
                    saved=time.strftime("%Y-%m-%dT%H:%M:%S+00:00", time.gmtime()))
        arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))

        def write(f):
            np.savez(f, **arrays)
            if os.environ.get(PAUSE_ENV):  # a test's window between the write and the rename
                time.sleep(float(os.environ[PAUSE_ENV]))

        try:
            write_atomic(self.path, write)
        except OSError as error:  # a full or failing disk: the run goes on, resumable from the last checkpoint
            warnings.warn(f"checkpoint {self.path} not written ({error}); the run goes on", stacklevel=2)
        self._last = time.perf_counter()

    def load(self, template: Any) -> Saved | None:
        """The saved run if there is one with this fingerprint, its state shaped like
        ``template`` (a pytree of ``ShapeDtypeStruct``: the output of ``start``); else None.
        A checkpoint of another config or code, or one that does not read back, is removed."""
        self._last = time.perf_counter()
        if not self.path.is_file():
            return None
        try:
            with np.load(self.path, allow_pickle=False) as f:
                meta = json.loads(str(f["meta"]))
                theirs = meta["fingerprint"]
                if theirs != self.fingerprint:
                    differ = sorted(k for k in theirs.keys() | self.fingerprint.keys()
                                    if theirs.get(k) != self.fingerprint.get(k))
                    return self._discard(f"it was written by another run or code (differs in {', '.join(differ)})")
                count = sum(k.startswith("state/") for k in f.files)
                state = _restored(template, [f[f"state/{i}"] for i in range(count)])
                stacked = {k.removeprefix("history/"): f[k] for k in f.files if k.startswith("history/")}
        except Exception as error:  # a file damaged outside our atomic writes, or layouts that differ
            return self._discard(f"it does not read back ({type(error).__name__}: {error})")
        history = [{k: v[i] for k, v in stacked.items()} for i in range(meta["interval"])]
        self._earlier = list(meta["attempts_on"])
        here = machine.summary()
        if not machine.same_arithmetic(self._earlier[-1], here):
            warnings.warn(f"checkpoint {self.path} was written on {self._earlier[-1].get('cpu', 'an unrecorded machine')} "
                          f"and resumes on {here['cpu']}: the record will not be bit-identical to an uninterrupted "
                          f"run on either (its provenance lists the machine of each attempt)", stacklevel=2)
        return Saved(state, history, meta["compile_s"], meta["run_s"], meta["attempts"], self.attempts_on())

    def attempts_on(self) -> list[dict[str, Any]]:
        """The machine of every attempt so far, this one last (:func:`dimreturn.machine.summary`)."""
        return [*self._earlier, machine.summary()]

    def _discard(self, why: str) -> None:
        warnings.warn(f"checkpoint {self.path} not resumed, removed: {why}; the run starts afresh", stacklevel=3)
        self.remove()
        return None

    def remove(self) -> None:
        """Delete the checkpoint and its directory (a temporary file a killed save left too)."""
        if not self.where.is_dir():
            return
        for path in self.where.iterdir():
            if path.name == FILE or path.name.startswith(f".{FILE}."):
                path.unlink(missing_ok=True)
        try:
            self.where.rmdir()
        except OSError:  # not empty: someone else's files, left alone
            pass
