"""Where a result came from: code version, packages, machine.

:func:`collect` is called in the process that ran the training (a local worker, a SLURM task),
so the device and versions are those of the run, not of the process that launched the sweep.
The results store writes it into each record's ``provenance.json``.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import platform
import socket
import subprocess
import sys
import threading
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, Iterator, Mapping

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


#: XLA:CPU's instruction-set levels (the values of its ``--xla_cpu_max_isa`` flag), lowest
#: first, each with the /proc/cpuinfo flag that says a CPU has it. XLA compiles for the highest
#: level the host has unless that flag caps it, and the level changes how floating-point
#: reductions are vectorised: runs agree bit for bit only on hosts of the same level.
ISA_LEVELS = (("SSE4_2", "sse4_2"), ("AVX", "avx"), ("AVX2", "avx2"), ("AVX512", "avx512f"),
              ("AVX512_VNNI", "avx512_vnni"), ("AVX512_BF16", "avx512_bf16"), ("AMX", "amx_bf16"),
              ("AMX_FP16", "amx_fp16"))
#: Prefixes of the /proc/cpuinfo flags that are SIMD extensions (listed in full in a record).
SIMD_PREFIXES = ("sse", "ssse", "avx", "fma", "f16c", "amx", "vaes", "vpclmul", "gfni")


def cpu_flags() -> list[str]:
    """The CPU's feature flags (the first processor of /proc/cpuinfo), sorted; [] off Linux."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return sorted(set(line.split(":", 1)[1].split()))
    except OSError:
        pass
    return []


def cpu_features() -> dict[str, Any]:
    """What the CPU offers XLA: the highest :data:`ISA_LEVELS` level it has (each below it too),
    its SIMD flags, and a hash of the whole flag list (equal hashes: the same feature set)."""
    flags = cpu_flags()
    level = None
    for name, flag in ISA_LEVELS:
        if flag not in flags:
            break
        level = name
    return dict(isa=level, simd=[f for f in flags if f.startswith(SIMD_PREFIXES)],
                flags_sha256=hashlib.sha256(" ".join(flags).encode()).hexdigest()[:16] if flags else None,
                flags_count=len(flags))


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
