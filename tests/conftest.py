import os
import sys
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
sys.path.insert(0, os.path.dirname(__file__))  # tests/toy.py

# The sweeps the tests run (the book's notebooks among them) compile into a JAX cache of this
# test session only, shared by the xdist workers and the notebooks' kernels (they inherit the
# environment): the suite takes as long here as on a clean machine, whatever ~/.cache holds.
_SESSION = os.environ.get("PYTEST_XDIST_TESTRUNUID") or str(os.getpid())
os.environ.setdefault("DIMRETURN_JAX_CACHE", os.path.join(tempfile.gettempdir(), "dimreturn-test-jax", _SESSION))


def pytest_configure(config):
    # `make unit` deselects these: every notebook executed at the smoke budget, the book built and browsed.
    config.addinivalue_line("markers", "book: executes the book's notebooks and builds it (slow)")
