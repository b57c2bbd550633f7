import os
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
sys.path.insert(0, os.path.dirname(__file__))  # tests/toy.py


def pytest_configure(config):
    # `make unit` deselects these: every notebook executed at the smoke budget, the book built and browsed.
    config.addinivalue_line("markers", "book: executes the book's notebooks and builds it (slow)")
