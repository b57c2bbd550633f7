import os
import sys
import tempfile

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
sys.path.insert(0, os.path.dirname(__file__))  # tests/toy.py

# The programs the tests compile for themselves (a rollout, a target, a gradient checked against
# finite differences) are compiled as the smoke budget compiles its runs: without XLA's backend
# optimisation passes and with XLA:CPU's element-wise emitters (dimreturn.compile_cache), so in
# about half the compile time; what the tests assert is the programs' meaning, which no compiler
# option changes. The smoke runs themselves are unaffected: Config.compiler_options sets both
# options explicitly, so a smoke run compiles here as anywhere. Set before JAX starts its backend;
# the notebooks' kernels and the sweeps' workers inherit it. Measured on 11 files of unit tests,
# side by side: 898 CPU s without, 750 with (README Timings has the suite's figure).
from dimreturn.compile_cache import UNOPTIMIZED, WITHOUT_FUSION_EMITTERS, xla_flags  # noqa: E402 (imports no JAX)

os.environ["XLA_FLAGS"] = " ".join(
    filter(None, [os.environ.get("XLA_FLAGS"), *xla_flags(UNOPTIMIZED, WITHOUT_FUSION_EMITTERS)]))

# Every program the tests compile (the book's notebooks among them) goes into a JAX cache of
# this test session only, shared by the xdist workers and the notebooks' kernels (they inherit
# the environment): a smoke run a unit test compiled is read back when a notebook trains the same
# config, and the suite takes as long here as on a clean machine, whatever ~/.cache holds.
_SESSION = os.environ.get("PYTEST_XDIST_TESTRUNUID") or str(os.getpid())
os.environ.setdefault("DIMRETURN_JAX_CACHE", os.path.join(tempfile.gettempdir(), "dimreturn-test-jax", _SESSION))
# Runs the tests train through the sweep checkpoint (dimreturn.rl.checkpoint) into this session's
# folder, never into the user's ~/.cache, where a real run of the same config may be resuming.
os.environ.setdefault("DIMRETURN_CHECKPOINTS", os.path.join(tempfile.gettempdir(), "dimreturn-test-checkpoints",
                                                            _SESSION))


@pytest.fixture(autouse=True, scope="session")
def _session_compilation_cache():
    from dimreturn.compile_cache import enable_compilation_cache

    enable_compilation_cache()


def pytest_configure(config):
    # `make unit` deselects these: every notebook executed at the smoke budget, the book built and browsed.
    config.addinivalue_line("markers", "book: executes the book's notebooks and builds it (slow)")
