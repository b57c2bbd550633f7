"""Where a result came from: code version, packages, machine.

:func:`collect` is called in the process that ran the training (a local worker, a SLURM task),
so the device and versions are those of the run, not of the process that launched the sweep.
The results store writes it into each record's ``provenance.json``.
"""

from __future__ import annotations

import functools
import os
import platform
import socket
import subprocess
import sys
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

#: Packages whose versions decide a result.
PACKAGES = ("dimreturn", "jax", "jaxlib", "brax", "gymnax", "flax", "optax", "numpy", "mujoco")


@functools.lru_cache(maxsize=None)
def git_state(directory: str | None = None) -> dict[str, Any]:
    """The commit of the checkout holding this package, and whether tracked files differ from it.

    Untracked files (a results directory, say) do not make a checkout dirty. Outside a git
    checkout (an installed wheel) both are ``None``.
    """
    where = directory or str(Path(__file__).resolve().parent)

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", where, *args], capture_output=True, text=True, timeout=20)
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "--verify", "-q", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no")
    if status is None:
        return dict(commit=None, dirty=None)
    return dict(commit=commit, dirty=bool(status) or commit is None)


def package_versions() -> dict[str, str | None]:
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def devices() -> dict[str, Any]:
    """JAX's backend and devices, if this process imported JAX (a run always does); else None.

    Importing JAX here just to describe it would cost seconds and could claim an accelerator.
    """
    jax = sys.modules.get("jax")
    if jax is None:
        return dict(platform=None, devices=None)
    return dict(platform=jax.default_backend(),
                devices=[f"{d.platform}:{getattr(d, 'device_kind', '')}" for d in jax.devices()])


def collect() -> dict[str, Any]:
    """Everything :mod:`dimreturn.store` records about the environment of a run."""
    return dict(
        created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        git=git_state(),
        packages=package_versions(),
        python=platform.python_version(),
        host=socket.gethostname(),
        os=platform.platform(),
        cpu=cpu_model(),
        cpu_count=os.cpu_count(),
        **devices(),
        slurm_job=slurm_job(),
    )


def slurm_job() -> str | None:
    """The SLURM job of this process: ``<array job>_<task>`` for a job array task, else the job id."""
    env = os.environ
    if env.get("SLURM_ARRAY_JOB_ID") and env.get("SLURM_ARRAY_TASK_ID"):
        return f"{env['SLURM_ARRAY_JOB_ID']}_{env['SLURM_ARRAY_TASK_ID']}"
    return env.get("SLURM_JOB_ID")
