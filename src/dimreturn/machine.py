"""Where a process runs: the checkout its package comes from, the host, and what the CPU offers
XLA. The bottom floor, so that a training run's checkpoints can name the machine of each attempt
(:mod:`dimreturn.rl.checkpoint`) and a record's provenance the same way
(:mod:`dimreturn.campaign.provenance`)."""

from __future__ import annotations

import functools
import hashlib
import platform
import socket
import subprocess
from pathlib import Path
from typing import Any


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


def summary() -> dict[str, Any]:
    """This process's machine in a few fields: the host, the CPU model, its XLA instruction-set
    level and flag hash (:func:`cpu_features`: equal hashes, the same feature set), and the commit
    of the checkout. Two attempts of a run on machines whose CPU fields differ compute its float32
    arithmetic differently (``book/provenance.md``)."""
    features = cpu_features()
    return dict(host=socket.gethostname(), cpu=cpu_model(), isa=features["isa"],
                flags_sha256=features["flags_sha256"], commit=git_state()["commit"])


def same_arithmetic(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two :func:`summary` dicts name CPUs that compile a program to the same arithmetic
    as far as this can tell: the same model and feature flags."""
    return (a.get("cpu"), a.get("flags_sha256")) == (b.get("cpu"), b.get("flags_sha256"))
