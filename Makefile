# dimreturn: two commands, `make book` and `make test`, each creating .venv from the lock if missing.
# DEVICE=cuda (NVIDIA GPUs): .venv-cuda from environment-cuda.lock (the same pins plus JAX's CUDA 12
# plugin and the CUDA libraries as wheels; the machine needs only the NVIDIA driver), JAX not forced
# onto the CPU, and the GPU's memory allocated as needed, so that --jobs processes can share it.
SHELL := /bin/bash
PYTHON ?= python3
DEVICE ?= cpu
ifeq ($(DEVICE),cpu)
LOCK := environment.lock
VENV := .venv
export JAX_PLATFORMS ?= cpu
else ifeq ($(DEVICE),cuda)
LOCK := environment-cuda.lock
VENV := .venv-cuda
export XLA_PYTHON_CLIENT_PREALLOCATE ?= false
else
$(error DEVICE=$(DEVICE) is not allowed; allowed: cpu (the default), cuda)
endif
BIN := $(VENV)/bin
BUDGET ?= quick
RESULTS ?= results
STAMP := $(VENV)/.installed-$(shell cat $(LOCK) installer.lock pyproject.toml | sha1sum | cut -c1-12)
export PYTHONHASHSEED := 0
export MPLBACKEND := Agg

.PHONY: venv book test unit lock clean-book

venv: $(STAMP)

# pip installs the pinned installer (installer.lock), which installs the pinned packages with their
# bytecode compiled (a process that imports jax and brax without it takes seconds more each time).
$(STAMP): $(LOCK) installer.lock pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --require-hashes --no-deps -r installer.lock
	$(BIN)/uv pip install --quiet --python $(BIN)/python --compile-bytecode --require-hashes --no-deps -r $(LOCK)
	$(BIN)/uv pip install --quiet --python $(BIN)/python --no-deps --no-build-isolation -e .
	@rm -f $(VENV)/.installed-*; touch $@

# Execute every notebook at BUDGET with papermill (the results store makes this incremental), then render.
book: $(STAMP)
	$(BIN)/python -m dimreturn.book --budget $(BUDGET) --results $(RESULTS)

# The whole suite, three workers on the 2-core machine: unit tests, every notebook at the smoke
# budget (one shared results store), a checked build of the book and each page in headless
# Chromium. loadgroup keeps each half of the book on one worker (see tests/test_book.py); the third
# worker runs unit tests while the other two wait (on a subprocess, a kernel, a lock held by the
# other half), which two workers left idle: with it the two cores were busy 97 % of the suite's
# time (README Timings). The 25 slowest tests are listed at the end, for keeping the suite under
# its 20-minute target.
test: $(STAMP)
	$(BIN)/python -m pytest -q -p no:cacheprovider -n 3 --dist loadgroup --durations=25 tests

unit: $(STAMP)
	$(BIN)/python -m pytest -q -p no:cacheprovider tests -m "not book"

# Regenerate both locks from pyproject.toml (needs network to the package registry): environment.lock,
# then environment-cuda.lock with the `cuda` extra, constrained to environment.lock's pins (so the
# two differ only by the CUDA packages), for Linux x86_64.
lock:
	@test -x .venv-lock/bin/uv || ($(PYTHON) -m venv .venv-lock && .venv-lock/bin/pip install --quiet --require-hashes --no-deps -r installer.lock)
	.venv-lock/bin/uv pip compile pyproject.toml --extra dev --python-version 3.11 --generate-hashes -o environment.lock
	.venv-lock/bin/uv pip compile pyproject.toml --extra dev --extra cuda --python-version 3.11 \
	  --python-platform x86_64-manylinux_2_28 --generate-hashes -c environment.lock -o environment-cuda.lock

clean-book:
	rm -rf _build
