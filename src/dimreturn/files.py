"""Writing files so that a reader never sees half of one, and a crash loses at most the file
being written: the one way records, checkpoints and the measured tables reach the disk; and
where the measured tables live."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, IO


def fsync_dir(path: Path) -> None:
    """Make a rename inside ``path`` durable."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_synced(path: Path, write: Callable[[IO[bytes]], object]) -> None:
    """Write a file through ``write(fileobj)`` and fsync it."""
    with open(path, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())


def write_atomic(path: str | os.PathLike, data: bytes | Callable[[IO[bytes]], object]) -> Path:
    """Replace ``path`` with ``data`` at once: written and synced beside it (as
    ``.<name>.<pid>.tmp``), then renamed over it; the temporary file never outlives the call.
    ``data``: the bytes, or ``write(fileobj)`` that writes them (an array archive, say)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write_synced(tmp, data if callable(data) else lambda f: f.write(data))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    fsync_dir(path.parent)
    return path


def measured_table(name: str, variable: str) -> Path:
    """``$variable`` if set, else the measured table ``name`` shipped inside the package
    (``dimreturn/measured/``, declared package data: the same path in a checkout, an editable
    install and an installed wheel). ``python -m dimreturn.cli costs measure`` and
    ``python -m dimreturn.cli flops --write`` write there, so a checkout commits what they measured."""
    if os.environ.get(variable):
        return Path(os.environ[variable])
    return Path(__file__).resolve().parent / "measured" / name
