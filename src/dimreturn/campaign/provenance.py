"""Where a result came from: code version, packages, machine.

:func:`collect` is called in the process that ran the training (a local worker, a SLURM task),
so the device and versions are those of the run, not of the process that launched the sweep.
The results store writes it into each record's ``provenance.json``.
"""

from __future__ import annotations

import contextlib
import os
import platform
import socket
import sys
import threading
from datetime import datetime, timezone
from importlib import metadata
from typing import Any, Iterator, Mapping

from dimreturn.machine import cpu_features, cpu_model, git_state

#: Packages whose versions decide a result.
PACKAGES = ("dimreturn", "jax", "jaxlib", "brax", "gymnax", "flax", "optax", "numpy", "mujoco")


def package_versions() -> dict[str, str | None]:
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


#: jax's configuration values that change what a program compiles to or computes.
JAX_CONFIG = ("jax_enable_x64", "jax_default_matmul_precision", "jax_default_prng_impl",
              "jax_threefry_partitionable", "jax_platforms")


def xla_state(compiler_options: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """XLA's settings for this process: ``XLA_FLAGS`` (e.g. ``--xla_cpu_max_isa=AVX2``), the
    other ``XLA_*``/``JAX_*`` environment variables, jax's :data:`JAX_CONFIG` values and the
    backend's platform version (if this process imported JAX), jaxlib's build (its git commit),
    and ``compiler_options``, the options the run's programs were compiled with."""
    env = {k: v for k, v in sorted(os.environ.items()) if k.startswith(("XLA_", "JAX_")) and k != "XLA_FLAGS"}
    state: dict[str, Any] = dict(flags=os.environ.get("XLA_FLAGS"), env=env, jax_config=None, platform_version=None,
                                 compiler_options=dict(compiler_options) if compiler_options is not None else None,
                                 jaxlib_git=None)
    jax = sys.modules.get("jax")
    if jax is not None:
        state["jax_config"] = {name: _jsonable(getattr(jax.config, name, None)) for name in JAX_CONFIG}
        try:
            from jax.extend.backend import get_backend

            state["platform_version"] = get_backend().platform_version
        except Exception:  # no backend (yet): the record says so
            pass
        version = sys.modules.get("jaxlib.version")
        state["jaxlib_git"] = getattr(version, "_git_hash", None)
    return state


def _jsonable(value: Any) -> Any:
    return value if value is None or isinstance(value, (bool, int, float, str)) else str(value)


def devices() -> dict[str, Any]:
    """JAX's backend and devices, if this process imported JAX (a run always does); else None.

    Importing JAX here just to describe it would cost seconds and could claim an accelerator.
    """
    jax = sys.modules.get("jax")
    if jax is None:
        return dict(platform=None, devices=None)
    return dict(platform=jax.default_backend(),
                devices=[f"{d.platform}:{getattr(d, 'device_kind', '')}" for d in jax.devices()])


def collect(compiler_options: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Everything :mod:`dimreturn.campaign.store` records about the environment of a run: what
    reproducing it bit for bit needs (code, packages, CPU instruction set, XLA's settings,
    ``compiler_options`` as in :func:`xla_state`) and where it ran."""
    return dict(
        created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        git=git_state(),
        packages=package_versions(),
        python=platform.python_version(),
        host=socket.gethostname(),
        os=platform.platform(),
        cpu=cpu_model(),
        cpu_features=cpu_features(),
        cpu_count=os.cpu_count(),
        xla=xla_state(compiler_options),
        **devices(),
        slurm_job=slurm_job(),
    )


def slurm_job() -> str | None:
    """The SLURM job of this process: ``<array job>_<task>`` for a job array task, else the job id."""
    env = os.environ
    if env.get("SLURM_ARRAY_JOB_ID") and env.get("SLURM_ARRAY_TASK_ID"):
        return f"{env['SLURM_ARRAY_JOB_ID']}_{env['SLURM_ARRAY_TASK_ID']}"
    return env.get("SLURM_JOB_ID")


@contextlib.contextmanager
def load_during(every_s: float = 30.0) -> Iterator[dict[str, float]]:
    """Within: the machine's 1-minute load average as the block starts (``load_before``); once it
    has ended, also its mean over the block, sampled every ``every_s`` seconds and at both ends
    (``load_mean``). For the cost report: a run that started on a quiet machine and was crowded
    later shows it in the mean only."""
    load = {"load_before": os.getloadavg()[0]}
    samples = [load["load_before"]]
    stop = threading.Event()

    def sample() -> None:
        while not stop.wait(every_s):
            samples.append(os.getloadavg()[0])

    sampler = threading.Thread(target=sample, name="dimreturn-load", daemon=True)
    sampler.start()
    try:
        yield load
    finally:
        stop.set()
        sampler.join()
        samples.append(os.getloadavg()[0])
        load["load_mean"] = sum(samples) / len(samples)
