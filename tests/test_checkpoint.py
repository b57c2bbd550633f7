"""Checkpoint and resume (dimreturn.rl.checkpoint): a run SIGKILLed at a random moment, or while
writing a checkpoint, and run again gives the record of an uninterrupted run, bit for bit; a
checkpoint of another run or code is not resumed; a stored record removes the checkpoint.

The killed runs are real smoke runs in subprocesses (``run_and_store``, as a sweep runs them),
checkpointing after every interval; they read the programs this module's reference runs compiled
from the session's compilation cache.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from dimreturn import machine
from dimreturn.rl import checkpoint, replay as rb
from dimreturn.rl.checkpoint import Checkpoint
from dimreturn.config import Config
from dimreturn.campaign.store import Store
from dimreturn.campaign.sweep import run_and_store
from programs import compiled_program

# More intervals than the smoke budget's two, so that a kill lands between checkpoints. The DQN
# run's replay (32 rows) wraps around; the SAC run's (512 rows) stays partly filled. The SAC run's
# intervals are the smoke budget's (32 env steps), so its two programs are those of the smoke SAC
# run of test_smoke_continuous and the book (one compile in the session's cache for all three).
SAC = Config("inverted_pendulum", budget="smoke", num_evals=8, total_steps=32 + 8 * 32)
DQN = Config("breakout", agent="dqn", budget="smoke", max_replay=32, num_evals=8, total_steps=32 + 8 * 16)

DRIVER = """
import json, sys
from dimreturn.config import Config
from dimreturn.campaign.sweep import run_and_store
outcome = run_and_store(Config.from_dict(json.loads(sys.argv[1])), sys.argv[2])
print(outcome.status, outcome.error)
"""


@pytest.fixture(scope="module")
def reference():
    """The uninterrupted run of a config, without checkpoints (each config run once)."""
    runs = {}

    def of(config: Config):
        if config.key not in runs:
            runs[config.key] = compiled_program(config)[1]()  # lowered as the book's kernels lower it
        return runs[config.key]

    return of


class Run:
    """``run_and_store`` of one config in a subprocess, checkpointing after every interval."""

    def __init__(self, config: Config, tmp_path: Path, **env: str):
        self.config, self.results = config, tmp_path / "results"
        self.checkpoints = tmp_path / "checkpoints"
        self.file = checkpoint.directory(config, root=self.checkpoints) / checkpoint.FILE
        self.log = tmp_path / "run.log"
        self.env = {**os.environ, checkpoint.ROOT_ENV: str(self.checkpoints), checkpoint.EVERY_ENV: "0", **env}
        self.process = None

    def start(self) -> "Run":
        with open(self.log, "a") as log:
            self.process = subprocess.Popen([sys.executable, "-c", DRIVER, self.config.to_json(), str(self.results)],
                                            env=self.env, stdout=log, stderr=subprocess.STDOUT)
        return self

    def wait_for(self, condition, timeout: float = 300.0) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            assert self.process.poll() is None, f"the run ended first:\n{self.log.read_text()}"
            assert time.monotonic() < deadline, "timed out"
            time.sleep(0.01)

    def kill(self) -> None:
        self.process.send_signal(signal.SIGKILL)
        assert self.process.wait() == -signal.SIGKILL, f"the run ended before the kill:\n{self.log.read_text()}"

    def finish(self):
        """Run to the end in a fresh process; the stored record."""
        self.env.pop(checkpoint.PAUSE_ENV, None)
        assert self.start().process.wait(timeout=600) == 0, self.log.read_text()
        return Store(self.results).load(self.config)

    def saved(self) -> dict:
        with np.load(self.file) as f:
            return json.loads(str(f["meta"]))


def assert_same_record(stored, ref) -> None:
    pd.testing.assert_frame_equal(stored.metrics, ref.metrics, check_exact=True)
    assert [s.to_dict() for s in stored.seeds] == [s.to_dict() for s in ref.seeds]


@pytest.mark.parametrize("config", [SAC, DQN], ids=["sac", "dqn"])
def test_a_run_killed_at_a_random_moment_resumes_bit_identical(tmp_path, reference, config):
    ref = reference(config)
    run = Run(config, tmp_path).start()
    run.wait_for(run.file.exists)
    # A random checkpoint from the second to the third before the end, then a random moment of the
    # interval after it (timed by the interval before it): the kill lands between checkpoints,
    # never after the run has stored its record.
    target = random.randint(min(max(run.saved()["interval"], 1) + 1, config.num_evals - 3), config.num_evals - 3)
    run.wait_for(lambda: run.saved()["interval"] >= target - 1)
    t = time.monotonic()
    run.wait_for(lambda: run.saved()["interval"] >= target)
    delay = random.uniform(0.0, time.monotonic() - t)
    time.sleep(delay)
    run.kill()
    saved = run.saved()
    assert 2 <= saved["interval"] < config.num_evals, (target, delay, saved)
    assert not Store(run.results).has(config)

    stored = run.finish()
    assert_same_record(stored, ref)
    assert stored.attempts == 2 and "not resumed" not in run.log.read_text()
    prov = Store(run.results).provenance(config)
    assert prov["attempts"] == 2  # both attempts on this machine:
    assert prov["attempts_on"] == stored.attempts_on == [machine.summary()] * 2
    assert not run.file.parent.exists()  # removed once the record was stored


def test_a_kill_while_a_checkpoint_is_written_leaves_the_previous_one(tmp_path, reference):
    ref = reference(SAC)
    run = Run(SAC, tmp_path, **{checkpoint.PAUSE_ENV: "2"}).start()
    pending = lambda: list(run.file.parent.glob(f".{checkpoint.FILE}.*.tmp"))  # noqa: E731
    run.wait_for(lambda: run.file.exists() and pending())  # the second save, between its write and rename
    time.sleep(0.5)
    run.kill()
    assert pending() and run.saved()["interval"] == 1

    stored = run.finish()
    assert_same_record(stored, ref)
    assert stored.attempts == 2 and "not resumed" not in run.log.read_text()


def _state(rows: int) -> dict:
    """A small stand-in for a RunnerState: two seeds, a replay of 8 rows with ``rows`` written."""
    example = {"obs": jnp.zeros((2, 3)), "done": jnp.zeros((2,), bool)}
    replay = rb.init(example, capacity=8)
    for t in range(rows):
        replay = rb.add(replay, {"obs": jnp.full((2, 3), t + 0.5), "done": jnp.ones((2,), bool)})
    seeds = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), replay)
    seeds = seeds.replace(data=seeds.data.at[1, :rows].add(1))  # seeds differ in what they wrote
    return {"replay": seeds, "key": jax.random.split(jax.random.PRNGKey(0), 2), "step": jnp.array([rows, rows])}


def test_a_checkpoint_reads_back_bit_for_bit_with_the_replay_trimmed(tmp_path):
    state = _state(rows=3)
    template = jax.eval_shape(lambda: state)
    history = [{"step": np.array([3, 3]), "eval_return": np.array([1.5, np.nan], np.float32)}]
    where = Checkpoint(tmp_path / "run", {"key": "a"})
    where.save(state, history, compile_s=2.0, run_s=3.0, attempts=1)
    with np.load(where.path) as f:
        stored = [f[k] for k in f.files if k.startswith("state/")]
    assert any(x.shape[1:] == (3, 2, 4) for x in stored)  # only the 3 written rows of [seeds, rows, envs, width]

    saved = where.load(template)
    for a, b in zip(jax.tree_util.tree_leaves(saved.state), jax.tree_util.tree_leaves(state)):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    np.testing.assert_array_equal(saved.history[0]["eval_return"], history[0]["eval_return"])
    assert (saved.compile_s, saved.run_s, saved.attempts) == (2.0, 3.0, 1)
    assert saved.attempts_on == [machine.summary()] * 2  # the saved attempt's machine, then this one's


def test_a_checkpoint_resumed_on_another_cpu_says_so_and_names_both_machines(tmp_path, monkeypatch):
    state = _state(rows=2)
    history = [{"step": np.array([2, 2])}]
    here = machine.summary()
    elsewhere = {**here, "cpu": "AMD EPYC", "flags_sha256": "0" * 16}
    monkeypatch.setattr(machine, "summary", lambda: elsewhere)
    Checkpoint(tmp_path / "run", {"key": "a"}).save(state, history, compile_s=1.0, run_s=1.0, attempts=1)
    monkeypatch.setattr(machine, "summary", lambda: here)
    resumed = Checkpoint(tmp_path / "run", {"key": "a"})
    with pytest.warns(UserWarning, match="written on AMD EPYC and resumes on .*not be bit-identical"):
        saved = resumed.load(jax.eval_shape(lambda: state))
    assert saved.attempts == 1 and saved.attempts_on == [elsewhere, here]
    # Saved again and resumed on this machine: every attempt stays listed, without a warning.
    resumed.save(saved.state, history, compile_s=1.0, run_s=2.0, attempts=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = Checkpoint(tmp_path / "run", {"key": "a"}).load(jax.eval_shape(lambda: state))
    assert again.attempts_on == [elsewhere, here, here]


def test_a_checkpoint_of_another_run_or_code_is_removed_not_resumed(tmp_path):
    state = _state(rows=8)
    template = jax.eval_shape(lambda: state)
    history = [{"step": np.array([8, 8])}]
    Checkpoint(tmp_path / "run", {"key": "a", "source": "old"}).save(state, history, 1.0, 1.0, 1)
    other = Checkpoint(tmp_path / "run", {"key": "a", "source": "new"})
    with pytest.warns(UserWarning, match="differs in source"):
        assert other.load(template) is None
    assert not (tmp_path / "run").exists()
    # Another seed offset is another run: another directory, and another fingerprint.
    assert checkpoint.directory(SAC, 1, tmp_path) != checkpoint.directory(SAC, 0, tmp_path)
    assert checkpoint.fingerprint(SAC, 1) != checkpoint.fingerprint(SAC, 0)


def test_run_and_store_removes_the_checkpoint_once_the_record_is_stored(tmp_path, monkeypatch):
    from sweep_fakes import fake_result

    monkeypatch.setenv(checkpoint.ROOT_ENV, str(tmp_path / "checkpoints"))
    where = checkpoint.directory(SAC)

    def run_fn(config, progress=False, fail=False):
        Checkpoint.of(config).save(_state(rows=1), [{"step": np.array([1, 1])}], 1.0, 1.0, 1)
        if fail:
            raise RuntimeError("killed after its checkpoint")
        return fake_result(config)

    failed = run_and_store(SAC, tmp_path / "results", run_fn=lambda c, progress: run_fn(c, fail=True),
                           compilation_cache=False)
    assert failed.status == "failed" and (where / checkpoint.FILE).exists()  # kept for the rerun
    done = run_and_store(SAC, tmp_path / "results", run_fn=run_fn, compilation_cache=False)
    assert done.status == "done" and not where.exists()


def test_a_checkpoints_progress_shortens_the_runs_estimate(tmp_path, monkeypatch):
    from dimreturn.campaign import costs

    monkeypatch.setenv(checkpoint.ROOT_ENV, str(tmp_path / "checkpoints"))
    whole = costs.Estimate(compile_s=10.0, run_s=100.0, source="measured")
    monkeypatch.setattr(costs, "estimate", lambda config, table=None: whole)
    assert checkpoint.progress(SAC) == 0.0 and costs.default_estimate(SAC) == whole  # no checkpoint
    done = SAC.num_evals // 2
    history = [{"step": np.array([i, i])} for i in range(done)]
    Checkpoint.of(SAC).save(_state(rows=1), history, 1.0, 1.0, 1)
    assert checkpoint.progress(SAC) == done / SAC.num_evals
    left = costs.default_estimate(SAC)
    assert left.compile_s == 10.0 and left.run_s == pytest.approx(100.0 * (1 - done / SAC.num_evals))
    # a checkpoint this code would not resume (another code's fingerprint) counts for nothing
    Checkpoint(checkpoint.directory(SAC), {"key": SAC.key, "source": "old"}).save(_state(rows=1), history, 1.0, 1.0, 1)
    assert checkpoint.progress(SAC) == 0.0 and costs.default_estimate(SAC) == whole


def test_the_code_fingerprint_covers_training_and_not_the_analysis(tmp_path, monkeypatch, request):
    import shutil

    import dimreturn

    copy = tmp_path / "dimreturn"
    shutil.copytree(Path(dimreturn.__file__).parent, copy, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(checkpoint, "__file__", str(copy / "rl" / "checkpoint.py"))
    request.addfinalizer(checkpoint.source_digest.cache_clear)  # the real package's digest again after

    def digest():
        checkpoint.source_digest.cache_clear()  # read once per process otherwise
        return checkpoint.source_digest()
    before = digest()
    (copy / "analysis" / "figures.py").write_text((copy / "analysis" / "figures.py").read_text() + "\n# x\n")
    (copy / "book" / "page.py").write_text((copy / "book" / "page.py").read_text() + "\n# x\n")
    assert digest() == before
    (copy / "rl" / "estimators.py").write_text((copy / "rl" / "estimators.py").read_text() + "\n# x\n")
    assert digest() != before


def test_the_checkpoints_command_lists_how_far_each_run_got_and_whether_this_code_resumes_it(tmp_path, capsys):
    from dimreturn import cli

    config = Config("inverted_pendulum", budget="smoke")
    history = [{"step": np.array([48, 48])}]
    Checkpoint(checkpoint.directory(config, root=tmp_path), checkpoint.fingerprint(config)).save(
        _state(rows=2), history, compile_s=1.0, run_s=7200.0, attempts=1)
    stale = dict(checkpoint.fingerprint(config), source="0" * 64)
    Checkpoint(tmp_path / "0123456789abcdef", {**stale, "key": "0123456789abcdef"}).save(
        _state(rows=2), history, compile_s=1.0, run_s=60.0, attempts=1)
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / checkpoint.FILE).write_bytes(b"not a checkpoint")

    assert cli.main(["checkpoints", "--root", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"3 checkpoints under {tmp_path}"
    ours = next(line for line in lines if config.key in line)
    assert f"@ smoke: 1/{config.num_evals} intervals, step 48, 2.00 h over 1 attempt(s)" in ours
    assert f"on {machine.cpu_model()}" in ours and ours.endswith("resumed by this code")
    other = next(line for line in lines if "0123456789abcdef" in line)
    assert "a config no grid has" in other and other.endswith("not resumed by this code (differs in source)")
    assert any(line.startswith("  broken: does not read back") for line in lines)
