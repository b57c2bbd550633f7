"""JAX's persistent compilation cache, on for every sweep.

A training run is one big XLA program whose compilation takes seconds to minutes; a rerun of
the same config (a resumed sweep, the book rebuilt, a requeued cluster task) compiles the same
program again. With the cache on, the compiled executable is read back from disk instead.
JAX's defaults skip programs that compile in under a second; we cache everything, since small
programs (evaluation, model pretraining) add up over a grid.
"""

from __future__ import annotations

import os
from pathlib import Path

#: XLA compiler options without the backend's optimisation passes: for programs whose compile
#: time matters more than their run time (smoke runs, one-off helpers).
UNOPTIMIZED = {"xla_backend_optimization_level": 0}
#: The first optimisation level: for smoke programs that must still run fast (back-propagation
#: through the simulator), at less compile time than the default level.
LIGHTLY_OPTIMIZED = {"xla_backend_optimization_level": 1}
#: XLA:CPU's element-wise emitters in place of its fusion emitters, for programs whose numbers
#: mean nothing (the smoke budget, tests of logic): about half the compile's CPU time at the same
#: run time (``benchmarks/compile_options.py``). Their rounding may differ in the last bits, so
#: nothing whose values are kept (a record at another budget, a constant baked into one) uses them.
WITHOUT_FUSION_EMITTERS = {"xla_cpu_use_fusion_emitters": False}


def xla_flags(*options: dict) -> list[str]:
    """The command-line form of compiler options (``--name=value``, booleans lower-cased), for
    ``XLA_FLAGS``: the way to give every program of a process the options a run gives its own."""
    return [f"--{k}={str(v).lower() if isinstance(v, bool) else v}" for o in options for k, v in o.items()]


#: Environment variable naming the cache directory; "off" disables the cache.
CACHE_ENV = "DIMRETURN_JAX_CACHE"


def default_cache_dir() -> Path | None:
    """``$DIMRETURN_JAX_CACHE`` if set ("off": None), else ``$XDG_CACHE_HOME/dimreturn/jax``.

    One cache per user rather than per results directory: compiled programs do not depend on
    where results go, and JAX keys entries by program, jax version and device.
    """
    chosen = os.environ.get(CACHE_ENV)
    if chosen:
        return None if chosen.lower() == "off" else Path(chosen).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "dimreturn" / "jax"


def enable_compilation_cache(directory: str | os.PathLike | None = None) -> Path | None:
    """Turn the persistent cache on at ``directory`` (default :func:`default_cache_dir`).

    Safe to call repeatedly and after JAX has compiled something: JAX decides once per process
    whether a cache is in use, so a changed directory resets that decision. Returns the
    directory, or None when disabled through ``$DIMRETURN_JAX_CACHE=off``.
    """
    path = Path(directory).expanduser() if directory is not None else default_cache_dir()
    if path is None:
        return None
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)  # -1: no size floor
    if jax.config.jax_compilation_cache_dir != str(path):
        jax.config.update("jax_compilation_cache_dir", str(path))
        compilation_cache.reset_cache()
    return path
