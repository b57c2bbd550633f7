"""Sweeps: skipping what is stored, failure isolation, resume after SIGKILL, the executors, the CLI.

The run function is :class:`sweep_fakes.FakeRun`, which leaves a marker file per run start and
end, so each test counts how often every config really ran.
"""

import contextlib
import functools
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections import Counter
from pathlib import Path

import pytest

from dimreturn.campaign import sweep as sweep_module
from dimreturn.cli import main as dimreturn_main
from dimreturn.campaign.grids import GRIDS
from dimreturn.campaign.store import CorruptRecordWarning, Store
from dimreturn.config import describe
from dimreturn.campaign.sweep import ClusterOptions, sweep

from sweep_fakes import FakeRun, markers

TESTS = Path(__file__).parent
H = [0, 1, 3]  # the tests' horizons, whatever the smoke budget keeps
SMOKE = GRIDS["sac_main"].configs("smoke", horizons=H)  # 11 runs on inverted_pendulum
TWO_METHODS = ["ce-oracle", "retrace"]
SMOKE_TWO = GRIDS["sac_main"].configs("smoke", horizons=H, methods=TWO_METHODS)  # 5 runs


def counts(folder, phase):
    return Counter(p.name.split(".")[0] for p in Path(folder).glob(f"*.{phase}"))


def run(tmp_path, **kw):
    kw.setdefault("run_fn", FakeRun(str(tmp_path / "markers")))
    kw.setdefault("horizons", H)
    return sweep("sac_main", "smoke", results=tmp_path / "results", compilation_cache=False, progress=False, **kw)


def test_sweep_runs_everything_once_then_skips_it(tmp_path, capsys):
    summary = run(tmp_path)
    assert summary.ok and len(summary.done) == len(SMOKE) and summary.skipped == []
    store = Store(tmp_path / "results")
    assert all(store.has(c) for c in SMOKE) and len(store.keys()) == len(SMOKE)
    assert counts(tmp_path / "markers", "end") == {c.key: 1 for c in SMOKE}
    assert f"{len(SMOKE)} done, 0 already stored, 0 failed" in capsys.readouterr().out

    again = run(tmp_path)
    assert again.ok and again.done == [] and len(again.skipped) == len(SMOKE)
    assert counts(tmp_path / "markers", "start") == {c.key: 1 for c in SMOKE}  # nothing rerun
    assert f"0 done, {len(SMOKE)} already stored" in capsys.readouterr().out


def test_sweep_summary_reports_dropped_and_diverged(tmp_path):
    summary = run(tmp_path, run_fn=FakeRun(str(tmp_path / "m"), diverge_horizon=3))
    text = str(summary)
    assert "dropped at this budget: sac_main at smoke: horizons 5, 10, 20, 30 left out" in text
    diverged = [line for line in text.splitlines() if "diverged:" in line]
    assert len(diverged) == 5  # seed 0 of each method at H = 3
    assert "H=3" in diverged[0] and "seed 0 at step 96 (non-finite loss)" in diverged[0]
    # Stored records' diverged seeds are reported by a later sweep too.
    assert len(run(tmp_path).diverged) == 5


def test_one_failing_config_does_not_stop_the_others(tmp_path):
    summary = run(tmp_path, run_fn=FakeRun(str(tmp_path / "m"), fail_horizons=(1,)))
    assert not summary.ok
    failed = {o.key for o in summary.failed}
    assert failed == {c.key for c in SMOKE if c.horizon == 1} and len(failed) == 5
    assert len(summary.done) == len(SMOKE) - 5
    text = str(summary)
    assert text.count("FAILED:") == 5 and "RuntimeError: fake failure of sac-ce-oracle on inverted_pendulum at H=1" in text
    for outcome in summary.failed:  # the whole traceback is kept
        log = Path(outcome.log).read_text()
        assert "Traceback (most recent call last)" in log and "sweep_fakes.py" in log and outcome.key in log
        assert Path(outcome.log).parent == tmp_path / "results" / "failures"
    # A second sweep retries only what failed.
    retry = run(tmp_path, run_fn=FakeRun(str(tmp_path / "m")))
    assert retry.ok and {o.key for o in retry.done} == failed


def test_bad_overrides_raise_before_anything_runs(tmp_path):
    for bad in (dict(envs=["hopperr"]), dict(horizons=[7]), dict(methods=["mbpo"]), dict(seeds=-1),
                dict(executor="ray"), dict(jobs=0)):
        with pytest.raises(ValueError) as error:
            run(tmp_path, **bad)
        assert ("grid 'sac_main'" in str(error.value)) or ("allowed" in str(error.value))
    assert not (tmp_path / "results").exists() and not (tmp_path / "markers").exists()


@pytest.mark.parametrize("corruption", ["truncated parquet", "edited config", "wrong schema"])
def test_a_corrupted_record_is_detected_reported_and_rerun(tmp_path, corruption):
    run(tmp_path)
    victim = SMOKE[2]
    where = tmp_path / "results" / victim.key
    if corruption == "truncated parquet":
        data = (where / "metrics.parquet").read_bytes()
        (where / "metrics.parquet").write_bytes(data[:100])
    else:
        name, field, value = (("config.json", "horizon", 30) if corruption == "edited config"
                              else ("provenance.json", "schema_version", 0))
        d = json.loads((where / name).read_text())
        d[field] = value
        (where / name).write_text(json.dumps(d))
    with pytest.warns(CorruptRecordWarning):
        summary = run(tmp_path)
    assert [o.key for o in summary.done] == [victim.key] and len(summary.skipped) == len(SMOKE) - 1
    assert [q.key for q in summary.quarantined] == [victim.key]
    assert f"invalid record {victim.key} moved to" in str(summary)
    assert counts(tmp_path / "markers", "end")[victim.key] == 2
    assert Store(tmp_path / "results").has(victim)
    assert len(list((tmp_path / "results" / ".corrupt").iterdir())) == 1


SWEEP_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
from sweep_fakes import FakeRun
from dimreturn.campaign.sweep import sweep
summary = sweep("sac_main", "smoke", results={results!r}, jobs={jobs}, compilation_cache=False, progress=False,
                horizons=[0, 1, 3], methods={methods!r}, run_fn=FakeRun({markers!r}, seconds={seconds}, block_at={block_at}))
sys.exit(0 if summary.ok else 1)
"""


def start_sweep(tmp_path, jobs=1, seconds=0.0, block_at=None, methods=None):
    script = SWEEP_SCRIPT.format(tests=str(TESTS), results=str(tmp_path / "results"), methods=methods,
                                 markers=str(tmp_path / "markers"), jobs=jobs, seconds=seconds, block_at=block_at)
    return subprocess.Popen([sys.executable, "-c", script], start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def wait_for(condition, process, timeout=60.0):
    deadline = time.monotonic() + timeout
    while not condition():
        assert process.poll() is None, f"sweep exited early:\n{process.stdout.read()}"
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def record_files(results):
    """(key -> inode and bytes of provenance.json): a rewritten record would change both."""
    store = Store(results)
    return {k: ((results / k / "provenance.json").stat().st_ino, (results / k / "provenance.json").read_bytes())
            for k in store.keys()}


def test_resume_after_sigkill_runs_every_config_exactly_once(tmp_path):
    sweeper = start_sweep(tmp_path, block_at=5)
    wait_for(lambda: (tmp_path / "markers" / "blocked").exists(), sweeper)
    os.killpg(sweeper.pid, signal.SIGKILL)
    sweeper.wait()
    results = tmp_path / "results"
    before = record_files(results)
    assert len(before) == 4 and set(before) < {c.key for c in SMOKE}  # the four finished runs, complete
    (killed,) = set(counts(tmp_path / "markers", "start")) - set(before)  # runs start longest estimate first
    assert counts(tmp_path / "markers", "start")[killed] == 1 and not (results / killed).exists()

    (tmp_path / "markers" / "blocked").unlink()
    resumed = start_sweep(tmp_path)
    output, _ = resumed.communicate(timeout=120)
    assert resumed.returncode == 0, output
    assert f"{len(SMOKE) - 4} done, 4 already stored, 0 failed" in output
    assert counts(tmp_path / "markers", "end") == {c.key: 1 for c in SMOKE}
    starts = counts(tmp_path / "markers", "start")
    assert starts[killed] == 2 and all(starts[c.key] == 1 for c in SMOKE if c.key != killed)
    after = record_files(results)
    assert set(after) == {c.key for c in SMOKE}
    assert all(after[k] == before[k] for k in before)  # no completed record lost or rewritten


def test_resume_after_sigkill_with_two_worker_processes(tmp_path):
    sweeper = start_sweep(tmp_path, jobs=2, seconds=0.2, methods=TWO_METHODS)
    results = tmp_path / "results"
    wait_for(lambda: results.exists() and len(Store(results).keys()) >= 2, sweeper)
    os.killpg(sweeper.pid, signal.SIGKILL)  # the sweep and both workers, mid-run
    sweeper.wait()
    before = record_files(results)
    started_before = counts(tmp_path / "markers", "start")

    resumed = start_sweep(tmp_path, jobs=2, methods=TWO_METHODS)
    output, _ = resumed.communicate(timeout=120)
    assert resumed.returncode == 0, output
    after = record_files(results)
    assert set(after) == {c.key for c in SMOKE_TWO} and len(before) < len(after)
    assert all(after[k] == before[k] for k in before)
    starts = counts(tmp_path / "markers", "start")
    assert all(starts[k] == started_before[k] for k in before)  # stored runs were not rerun
    assert all(starts[c.key] >= 1 for c in SMOKE_TWO)


def test_two_sweeps_of_one_store_train_each_config_once(tmp_path):
    # Each config is trained under its key's lock: the second sweep waits, then finds the record.
    sweeps = [start_sweep(tmp_path, seconds=0.5, methods=TWO_METHODS) for _ in range(2)]
    outputs = [s.communicate(timeout=300)[0] for s in sweeps]
    assert [s.returncode for s in sweeps] == [0, 0], outputs
    assert counts(tmp_path / "markers", "start") == {c.key: 1 for c in SMOKE_TWO}


def test_a_sweep_trains_what_no_one_else_is_training_first_and_then_reads_the_others_record(tmp_path):
    # Another process (a thread here, on its own lock handle) holds the first config's lock and
    # stores that record only once the sweep has stored every other one: a sweep that waited for
    # the first config before the others would wait until the holder gives up (then train it).
    from sweep_fakes import fake_result, no_estimate

    results = tmp_path / "results"
    first, others = SMOKE_TWO[0], SMOKE_TWO[1:]
    store, holding = Store(results), threading.Event()

    def other_process():
        with store.lock(first):
            holding.set()
            deadline = time.monotonic() + 60
            while not all(store.has(c) for c in others) and time.monotonic() < deadline:
                time.sleep(0.05)
            if time.monotonic() < deadline:
                store.save(fake_result(first))

    holder = threading.Thread(target=other_process)
    holder.start()
    holding.wait(30)
    assert store.busy(first) and not store.busy(others[0])
    run_fn = FakeRun(str(tmp_path / "markers"))
    summary = sweep_module.run_configs("two", "smoke", SMOKE_TWO, results=results, run_fn=run_fn,
                                       estimate=no_estimate, compilation_cache=False, progress=False, verbose=False)
    holder.join()
    assert [o.key for o in summary.done] == [c.key for c in others]  # in order, the held one left out
    assert counts(tmp_path / "markers", "start") == {c.key: 1 for c in others}
    assert Store(results).has(first) and not store.busy(first)


def session_processes(sid: int) -> list[int]:
    """Pids of the live processes of session ``sid`` (zombies aside), read from /proc."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            state, _ppid, _pgrp, session = stat.read_text().rsplit(")", 1)[1].split()[:4]
        except (OSError, ValueError):
            continue  # gone meanwhile
        if int(session) == sid and state != "Z":
            pids.append(int(stat.parent.name))
    return pids


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_an_interrupted_sweep_leaves_no_worker_running(tmp_path, signum):
    if signal.getsignal(signum) is signal.SIG_IGN:
        pytest.skip(f"{signum.name} is ignored here, so in the sweep too")
    env = {**os.environ, "SWEEP_FAKES_MARKERS": str(tmp_path / "m"),
           "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "dimreturn.cli", "sweep", "sac_main", "--budget", "smoke", "--horizons", "0", "1", "3",
           "--methods", *TWO_METHODS, "--jobs", "2", "--results", str(tmp_path / "r"), "--no-jax-cache",
           "--run-fn", "sweep_fakes:slow_run", "--estimate-fn", "sweep_fakes:hours_estimate"]
    sweeper = subprocess.Popen(cmd, env=env, start_new_session=True, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    try:
        wait_for(lambda: len(list((tmp_path / "m").glob("*.start"))) == 2, sweeper)  # both workers in a run
        workers = {int(p.name.split(".")[1]) for p in (tmp_path / "m").glob("*.start")}
        assert set(session_processes(sweeper.pid)) >= workers | {sweeper.pid}
        os.kill(sweeper.pid, signum)  # the sweep only, not its process group
        output, _ = sweeper.communicate(timeout=60)
        assert sweeper.returncode == 128 + signum, output
        deadline = time.monotonic() + 15  # what the sweep stopped may take a moment to exit
        while session_processes(sweeper.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert session_processes(sweeper.pid) == []
    finally:  # a failing test must not leave its processes running
        with contextlib.suppress(ProcessLookupError):
            os.killpg(sweeper.pid, signal.SIGKILL)
        sweeper.wait()


@pytest.mark.parametrize("run_fn, stuck", [("xla_bound_run", True), ("thread_bound_run", False)],
                         ids=["main-thread-in-xla", "xla-on-another-thread"])
def test_a_sweep_busy_in_one_long_xla_computation_ends_soon_after_sigterm(tmp_path, run_fn, stuck):
    # --jobs 1 trains in the sweep's own process. With the main thread inside XLA, Python cannot
    # run the signal's handler until the computation returns (hours here); with XLA busy on
    # another thread (JAX's compile), the handler runs, but the interpreter's exit would wait for
    # that thread and then crash tearing down XLA under it.
    from dimreturn.campaign.processes import STUCK_AFTER_S

    env = {**os.environ, "SWEEP_FAKES_MARKERS": str(tmp_path / "m"),
           "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "dimreturn.cli", "sweep", "sac_main", "--budget", "smoke", "--horizons", "0",
           "--jobs", "1", "--results", str(tmp_path / "r"), "--no-jax-cache",
           "--run-fn", f"sweep_fakes:{run_fn}", "--estimate-fn", "sweep_fakes:hours_estimate"]
    sweeper = subprocess.Popen(cmd, env=env, start_new_session=True, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    try:
        wait_for(lambda: any((tmp_path / "m").glob("*.start")), sweeper, timeout=180)
        time.sleep(1.0)  # well inside the computation
        sent = time.monotonic()
        os.kill(sweeper.pid, signal.SIGTERM)
        output, _ = sweeper.communicate(timeout=STUCK_AFTER_S + 50)
        took = time.monotonic() - sent
        assert sweeper.returncode == 128 + signal.SIGTERM, output
        if stuck:
            assert STUCK_AFTER_S <= took < STUCK_AFTER_S + 50, took
            assert "interrupted (SIGTERM), but still running: inside a compile" in output, output
        else:
            assert took < STUCK_AFTER_S, took
            assert "interrupted; what finished is stored, the same sweep resumes" in output, output
        baseline = GRIDS["sac_main"].configs("smoke", horizons=[0])[0]
        assert not Store(tmp_path / "r").has(baseline) and session_processes(sweeper.pid) == []
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(sweeper.pid, signal.SIGKILL)
        sweeper.wait()


INTERRUPTED_SCRIPT = """
import os, signal, sys, threading, time
from pathlib import Path
# Ctrl-C as Python sets it by default, whatever disposition the test runner passed down.
signal.signal(signal.SIGINT, signal.default_int_handler)
sys.path.insert(0, {tests!r})
from sweep_fakes import FakeRun, hours_estimate
from dimreturn.campaign.sweep import sweep
markers = Path({markers!r})

def interrupt():  # Ctrl-C once both workers are in a run
    while len(list(markers.glob("*.start"))) < 2:
        time.sleep(0.05)
    os.kill(os.getpid(), signal.SIGINT)

threading.Thread(target=interrupt, daemon=True).start()
try:
    sweep("sac_main", "smoke", results={results!r}, jobs=2, compilation_cache=False, progress=False,
          horizons=[0, 1, 3], methods=["ce-oracle", "retrace"], run_fn=FakeRun(str(markers), seconds=600),
          estimate=hours_estimate)
except KeyboardInterrupt:
    workers = [int(p.name.split(".")[1]) for p in markers.glob("*.start")]
    print("workers", len(workers), "running", len([w for w in workers if Path(f"/proc/{{w}}").exists()]))
"""


def test_an_interrupted_sweep_call_stops_its_workers_before_it_raises(tmp_path):
    # The caller lives on (a notebook's kernel): its exit does not stop the workers for it.
    script = INTERRUPTED_SCRIPT.format(tests=str(TESTS), markers=str(tmp_path / "m"), results=str(tmp_path / "r"))
    sweeper = subprocess.Popen([sys.executable, "-c", script], start_new_session=True, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    try:
        # Generous: on a loaded 2-core machine two spawned workers can take long to start.
        output, _ = sweeper.communicate(timeout=300)
        assert "workers 2 running 0" in output, output
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(sweeper.pid, signal.SIGKILL)
        sweeper.wait()


def test_two_local_worker_processes(tmp_path):
    summary = run(tmp_path, jobs=2, run_fn=FakeRun(str(tmp_path / "m"), die_horizons=(3,)), methods=TWO_METHODS)
    # A worker killed by a signal fails only its own run.
    dead = {c.key for c in SMOKE_TWO if c.horizon == 3}
    assert {o.key for o in summary.failed} == dead and len(dead) == 2
    assert all("worker process died with exit code -9" in o.error for o in summary.failed)
    assert {o.key for o in summary.done} == {c.key for c in SMOKE_TWO} - dead
    pids = {p.name.split(".")[1] for p in (tmp_path / "m").glob("*.end")}
    assert len(pids) == len(summary.done) and str(os.getpid()) not in pids  # a fresh process per run


def importable_fakes(monkeypatch):
    """Let submitit's job processes unpickle FakeRun (sbatch exports this environment too)."""
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))


def test_submitit_local_executor_runs_real_subprocesses(tmp_path, monkeypatch):
    importable_fakes(monkeypatch)
    summary = run(tmp_path, executor="submitit-local", jobs=2,
                  run_fn=FakeRun(str(tmp_path / "m"), fail_horizons=(3,), die_horizons=(1,)),
                  cluster=ClusterOptions(gpus_per_task=0, timeout_min=5), methods=TWO_METHODS)
    configs = SMOKE_TWO
    by_horizon = {h: {c.key for c in configs if c.horizon == h} for h in (0, 1, 3)}
    assert {o.key for o in summary.done} == by_horizon[0]
    assert {o.key for o in summary.failed} == by_horizon[1] | by_horizon[3]
    died = [o for o in summary.failed if o.key in by_horizon[1]]
    assert all("did not finish" in o.error for o in died)
    raised = [o for o in summary.failed if o.key in by_horizon[3]]
    assert all("RuntimeError: fake failure" in o.error for o in raised)
    assert all(o.job_id for o in summary.outcomes)
    store = Store(tmp_path / "results")
    assert [c.key for c in configs if store.has(c)] == list(by_horizon[0])
    assert not (counts(tmp_path / "m", "end").keys() & {str(os.getpid())})


def slurm_up():
    if shutil.which("sbatch") is None or shutil.which("scontrol") is None:
        return False
    ping = subprocess.run(["scontrol", "ping"], capture_output=True, text=True)
    idle = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True)
    return "UP" in ping.stdout and any(s in idle.stdout for s in ("idle", "mixed", "allocated"))


@pytest.mark.skipif(not slurm_up(), reason="no SLURM cluster answers here (bring one up with .ci/slurm/up.sh)")
def test_slurm_executor_runs_a_job_array_into_the_store(tmp_path, monkeypatch):
    importable_fakes(monkeypatch)
    options = ClusterOptions(gpus_per_task=0, cpus_per_task=1, mem_gb=0.5, timeout_min=10, poll_s=0.5,
                             result_grace_s=3)
    configs = GRIDS["dqn_main"].configs("smoke", envs=["breakout"], horizons=H)
    summary = sweep("dqn_main", "smoke", envs=["breakout"], horizons=H, executor="slurm", results=tmp_path / "results",
                    run_fn=FakeRun(str(tmp_path / "m"), fail_horizons=(3,), die_horizons=(1,)), cluster=options,
                    compilation_cache=False, progress=False)
    assert {o.key for o in summary.done} == {c.key for c in configs if c.horizon == 0}
    raised = {o.key: o.error for o in summary.failed if "RuntimeError: fake failure" in o.error}
    killed = {o.key: o.error for o in summary.failed if "did not finish" in o.error}  # found through squeue
    assert set(raised) == {c.key for c in configs if c.horizon == 3}
    assert set(killed) == {c.key for c in configs if c.horizon == 1}
    array_ids = {o.job_id.split("_")[0] for o in summary.outcomes}
    assert len(array_ids) == 1 and all("_" in o.job_id for o in summary.outcomes)  # one job array
    store = Store(tmp_path / "results")
    for outcome in summary.done:
        prov = json.loads((store.root / outcome.key / "provenance.json").read_text())
        assert prov["slurm_job"] == outcome.job_id and prov["key"] == outcome.key  # ran as that array task
    again = sweep("dqn_main", "smoke", envs=["breakout"], horizons=H, executor="slurm", results=tmp_path / "results",
                  run_fn=FakeRun(str(tmp_path / "m")), cluster=options, compilation_cache=False, progress=False)
    assert again.ok and {o.key for o in again.done} == {c.key for c in configs if c.horizon > 0}
    assert counts(tmp_path / "m", "end") == {c.key: 1 for c in configs}


def test_slurm_parameters_ask_for_a_gpu_per_task_by_default():
    params = ClusterOptions(partition="gpu", additional={"account": "rl"}).parameters("slurm", "x")
    assert params["gpus_per_node"] == 1 and params["tasks_per_node"] == 1 and params["nodes"] == 1
    assert params["slurm_partition"] == "gpu" and params["slurm_additional_parameters"] == {"account": "rl"}
    assert "slurm_partition" not in ClusterOptions().parameters("local", "x")


def fake_slurm(folder: Path, monkeypatch) -> Path:
    """srun and sbatch stand-ins on PATH: sbatch keeps each script it is given in ``folder`` and
    answers as SLURM does. Returns ``folder``."""
    folder.mkdir()
    (folder / "srun").write_text("#!/bin/sh\nexit 0\n")
    (folder / "sbatch").write_text(f'#!/bin/sh\ncp "$1" "{folder}/script.$$.sh"\necho "Submitted batch job 4242"\n')
    for tool in ("srun", "sbatch"):
        (folder / tool).chmod(0o755)
    monkeypatch.setenv("PATH", f"{folder}{os.pathsep}{os.environ['PATH']}")
    return folder


@pytest.mark.parametrize("gpus", ["gres", "gpus-per-task"])
def test_a_slurm_array_on_gpus_asks_for_them_and_runs_in_the_cuda_environment(tmp_path, monkeypatch, gpus):
    slurm = fake_slurm(tmp_path / "bin", monkeypatch)
    request = dict(gres="gpu:a100:1") if gpus == "gres" else dict(gpus_per_task=2)
    options = ClusterOptions(partition="gpu", device="cuda", python="/shared/dimreturn/.venv-cuda/bin/python", **request)
    summary = run(tmp_path, executor="slurm", cluster=options, wait=False, methods=TWO_METHODS)
    assert [o.status for o in summary.outcomes] == ["submitted"] * len(SMOKE_TWO)
    [script] = [p.read_text() for p in slurm.glob("script.*.sh")]  # one array
    assert f"#SBATCH --array=0-{len(SMOKE_TWO) - 1}%" in script and "#SBATCH --partition=gpu" in script
    if gpus == "gres":
        assert "#SBATCH --gres=gpu:a100:1" in script and "--gpus-per-node" not in script
    else:
        assert "#SBATCH --gpus-per-node=2" in script and "--gres" not in script
    setup, command = script.split("# setup\n")[1].split("# command\n")
    assert setup.split() == ["unset", "JAX_PLATFORMS"]  # the submitting shell's cpu does not reach the task
    assert "/shared/dimreturn/.venv-cuda/bin/python -u -m submitit.core._submit" in command
    # The CPU environment, as before: this interpreter, no setup.
    cpu = fake_slurm(tmp_path / "bin-cpu", monkeypatch)
    run(tmp_path / "cpu", executor="slurm", cluster=ClusterOptions(gpus_per_task=0), wait=False, methods=TWO_METHODS)
    [script] = [p.read_text() for p in cpu.glob("script.*.sh")]
    assert "unset JAX_PLATFORMS" not in script and f"{sys.executable} -u -m submitit.core._submit" in script


def test_the_cli_refuses_a_cuda_environment_it_cannot_use_before_submitting(tmp_path, monkeypatch, capsys):
    fake_slurm(tmp_path / "bin", monkeypatch)
    monkeypatch.setattr(sweep_module, "cuda_python", lambda: tmp_path / "none" / "bin" / "python")
    common = ["sac_main", "--budget", "smoke", "--results", str(tmp_path / "r")]
    for argv, error in (
            (["--device", "cuda"], "argument --device: allowed only with --executor slurm"),
            (["--executor", "slurm", "--device", "cuda", "--gpus-per-task", "0"],
             "argument --device cuda: the tasks ask for no GPU (--gpus-per-task 0 and no --gres)"),
            (["--executor", "slurm", "--device", "cuda"],
             f"argument --device cuda: no CUDA environment at {tmp_path / 'none' / 'bin' / 'python'}; make it with "
             "`make venv DEVICE=cuda`")):
        with pytest.raises(SystemExit) as exited:
            cli(*common, *argv)
        assert exited.value.code == 2 and error in capsys.readouterr().err
    assert not (tmp_path / "r").exists() and not list((tmp_path / "bin").glob("script.*"))


def test_a_preempted_task_is_requeued_and_completes(tmp_path, monkeypatch):
    # SLURM signals a preempted task (USR2, as submitit asks); submitit's handler in the task
    # calls ClusterTask.checkpoint and requeues. Here through submitit's local executor.
    import submitit

    importable_fakes(monkeypatch)
    config = SMOKE[0]
    executor = submitit.AutoExecutor(folder=tmp_path / "jobs" / "%j", cluster="local")
    executor.update_parameters(**ClusterOptions(gpus_per_task=0, timeout_min=60).parameters("local", "preempted"))
    task = functools.partial(sweep_module.run_and_store, results=str(tmp_path / "results"),
                             run_fn=FakeRun(str(tmp_path / "m"), block_at=1), compilation_cache=False)
    job = executor.submit(sweep_module.ClusterTask(task), config)
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / "m" / "blocked").exists():
            assert time.monotonic() < deadline and not job.done(), job.stderr()
            time.sleep(0.05)
        os.kill(int((tmp_path / "m" / "blocked").read_text()), signal.SIGUSR2)
        outcome = job.result()
    finally:  # a failing assertion must not leave the task's process running
        if not job.done():
            job.cancel(check=False)
    assert outcome.status == "done" and outcome.key == config.key
    assert counts(tmp_path / "m", "start")[config.key] == 2 and counts(tmp_path / "m", "end")[config.key] == 1
    assert Store(tmp_path / "results").has(config)


def test_compilation_cache_is_on_by_default(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(sweep_module, "enable_compilation_cache", calls.append)
    sweep("target_analysis", "smoke", results=tmp_path / "r", run_fn=FakeRun(str(tmp_path / "m")), progress=False)
    sweep("target_analysis", "smoke", results=tmp_path / "r2", run_fn=FakeRun(str(tmp_path / "m")),
          compilation_cache=tmp_path / "cache", progress=False)
    sweep("target_analysis", "smoke", results=tmp_path / "r3", run_fn=FakeRun(str(tmp_path / "m")),
          compilation_cache=False, progress=False)
    assert calls == [None, tmp_path / "cache"]


def test_enable_compilation_cache_writes_small_programs(tmp_path):
    code = textwrap.dedent(f"""
        import jax, jax.numpy as jnp
        jax.jit(lambda x: x * 2)(jnp.ones(3))  # compiled before the cache is on
        from dimreturn.compile_cache import enable_compilation_cache
        print(enable_compilation_cache({str(tmp_path / 'cache')!r}))
        jax.jit(lambda x: jnp.sin(x) + 1)(jnp.ones(3)).block_until_ready()
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert out.stdout.strip().endswith(str(tmp_path / "cache"))
    assert any(p.is_file() for p in (tmp_path / "cache").rglob("*"))


def test_cache_directory_from_the_environment(tmp_path, monkeypatch):
    from dimreturn.compile_cache import default_cache_dir, enable_compilation_cache

    monkeypatch.setenv("DIMRETURN_JAX_CACHE", str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c"
    monkeypatch.setenv("DIMRETURN_JAX_CACHE", "off")
    assert default_cache_dir() is None and enable_compilation_cache() is None
    monkeypatch.delenv("DIMRETURN_JAX_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert default_cache_dir() == tmp_path / "x" / "dimreturn" / "jax"


# ----- command line ----------------------------------------------------------------------------
def cli(*argv):
    """``dimreturn sweep ARGV``'s exit status."""
    return dimreturn_main(["sweep", *argv])


def test_cli_sweeps_resumes_and_lists(tmp_path, capsys):
    results = str(tmp_path / "r")
    common = ["--budget", "smoke", "--results", results, "--run-fn", "sweep_fakes:quick_run", "--no-jax-cache"]
    assert cli("dqn_main", *common, "--envs", "breakout", "--horizons", "0", "3", "--seeds", "3") == 0
    out = capsys.readouterr().out
    assert "sweep dqn_main at budget smoke (local): 3 runs; 3 done" in out
    configs = GRIDS["dqn_main"].configs("smoke", envs=["breakout"], horizons=[0, 3], seeds=3)
    assert all(Store(results).has(c) and c.seeds == 3 for c in configs)
    assert cli("dqn_main", "--dry-run", "--budget", "smoke", "--results", results, "--seeds", "3") == 0
    listed = capsys.readouterr().out.splitlines()
    assert sum(line.startswith("stored ") for line in listed) == 3
    assert sum(line.startswith("missing") for line in listed) == len(GRIDS["dqn_main"].configs("smoke")) - 3
    assert f"stored   {describe(configs[0])}" in listed


def test_cli_rejects_bad_values_with_exit_code_2(tmp_path, capsys):
    assert cli("sac_main", "--budget", "smoke", "--results", str(tmp_path), "--horizons", "2") == 2
    err = capsys.readouterr().err
    assert "grid 'sac_main': horizons = 2 is not allowed; allowed: 0, 1, 3, 5, 10, 20, 30" in err
    with pytest.raises(SystemExit):
        cli("sac_mian", "--budget", "smoke")


def test_cli_exit_code_1_when_a_run_failed(tmp_path, monkeypatch):
    monkeypatch.setattr(sweep_module, "train_run", FakeRun(str(tmp_path / "m"), fail_horizons=(0,)))
    assert cli("target_analysis", "--budget", "smoke", "--results", str(tmp_path / "r"), "--no-jax-cache") == 1


def test_python_dash_m_entry_point(tmp_path):
    out = subprocess.run([sys.executable, "-m", "dimreturn.cli", "sweep", "discount", "--budget", "smoke", "--dry-run",
                          "--results", str(tmp_path)], capture_output=True, text=True, check=True)
    listed = out.stdout.splitlines()
    assert sum(line.startswith("missing  ") for line in listed) == len(GRIDS["discount"].configs("smoke"))
    assert "discount at smoke: gammas 0.9, 0.99 left out" in out.stdout


@pytest.fixture
def no_training(monkeypatch):
    """dimreturn.rl.train.run replaced by one that fails the test: a refused command trains nothing."""
    def refuse(config, progress=False):
        raise AssertionError(f"trained {describe(config)} although the command is refused")

    monkeypatch.setattr(sweep_module, "train_run", refuse)


@pytest.fixture
def a_file(tmp_path) -> Path:
    """A file where a results store might be named; the tests check it is left as it was."""
    file = tmp_path / "results.txt"
    file.write_text("mine")
    return file


def test_cli_bad_output_locations_exit_2_before_any_training(a_file, no_training, capsys):
    file = a_file
    assert dimreturn_main(["run", "--env", "inverted_pendulum", "--budget", "smoke", "--out", str(file)]) == 2
    assert capsys.readouterr().err.strip() == f"dimreturn run: error: argument --out: {file} is a file, not a directory"
    assert dimreturn_main(["run", "--env", "inverted_pendulum", "--budget", "smoke", "--out", str(file / "x")]) == 2
    assert "argument --out" in capsys.readouterr().err
    assert cli("sac_main", "--budget", "smoke", "--results", str(file)) == 2
    assert capsys.readouterr().err.startswith("dimreturn sweep: error: argument --results: ")
    assert dimreturn_main(["book", "--budget", "smoke", "--train-only", "--results", str(file)]) == 2
    assert capsys.readouterr().err.startswith("dimreturn book: error: argument --results: ")
    assert file.read_text() == "mine"


def test_cli_dry_run_refuses_the_locations_the_real_run_refuses_and_writes_nothing(tmp_path, a_file, no_training,
                                                                                    capsys):
    file = a_file
    for where in (file, file / "below"):
        for command in (["sweep", "sac_main"], ["book"]):
            real = ["--train-only"] if command == ["book"] else []
            assert dimreturn_main([*command, *real, "--budget", "smoke", "--results", str(where)]) == 2
            refused = capsys.readouterr().err
            assert dimreturn_main([*command, "--dry-run", "--budget", "smoke", "--results", str(where)]) == 2
            assert capsys.readouterr().err == refused and refused.count("\n") == 1, refused
    assert file.read_text() == "mine"
    # A store that does not exist yet is fine, and a dry run does not create it.
    assert cli("sac_main", "--dry-run", "--budget", "smoke", "--results", str(tmp_path / "new" / "r")) == 0
    assert not (tmp_path / "new").exists()


def test_a_dry_run_reports_a_corrupt_record_and_leaves_it_in_place(tmp_path, capsys):
    results = tmp_path / "results"
    run(tmp_path, methods=TWO_METHODS)
    victim = SMOKE_TWO[1]
    data = (results / victim.key / "metrics.parquet").read_bytes()
    (results / victim.key / "metrics.parquet").write_bytes(data[:100])
    before = {p: p.read_bytes() if p.is_file() else None for p in sorted(results.rglob("*"))}
    with pytest.warns(CorruptRecordWarning, match=f"{victim.key} is invalid.*left in place"):
        assert cli("sac_main", "--dry-run", "--budget", "smoke", "--results", str(results),
                   "--horizons", *map(str, H), "--methods", *TWO_METHODS) == 0
    listed = capsys.readouterr().out.splitlines()
    assert sum(line.startswith("missing  ") for line in listed) == 1 and f"missing  {describe(victim)}" in \
        "\n".join(listed)  # counted missing: the real run reruns it
    assert {p: p.read_bytes() if p.is_file() else None for p in sorted(results.rglob("*"))} == before


def test_cli_rejects_a_negative_horizon_before_any_training(capsys):
    with pytest.raises(SystemExit) as exited:
        dimreturn_main(["run", "--env", "inverted_pendulum", "--horizon", "-1"])
    assert exited.value.code == 2 and "--horizon must be at least 0, got -1" in capsys.readouterr().err


def test_an_option_that_does_not_apply_is_refused_before_anything_is_written(tmp_path, no_training, capsys):
    out = tmp_path / "r"
    for expansion in ("none", "retrace"):
        argv = ["run", "--env", "inverted_pendulum", "--agent", "sac", "--model", "ensemble", "--budget", "smoke",
                "--out", str(out)] + (["--expansion", expansion, "--horizon", "3"] if expansion != "none" else [])
        assert dimreturn_main(argv) == 2
        assert capsys.readouterr().err == ("dimreturn run: error: argument --model: allowed only with --expansion "
                                           f"critic or actor (--expansion {expansion} uses no model)\n")
    assert not out.exists()


def test_an_expansion_at_horizon_0_says_it_is_the_baseline(tmp_path, monkeypatch, capsys):
    from dimreturn.config import Config

    baseline = Config(env="inverted_pendulum", agent="sac", budget="smoke")  # what H = 0 trains, whatever else
    monkeypatch.setattr(sweep_module, "train_run", FakeRun(str(tmp_path / "m")))
    assert dimreturn_main(["run", "--env", "inverted_pendulum", "--expansion", "critic", "--model", "ensemble",
                           "--particles", "2", "--horizon", "0", "--budget", "smoke", "--out", str(tmp_path / "r")]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first == ("dimreturn run: --expansion critic at --horizon 0 is the baseline, plain SAC without expansion "
                     f"or model: sac inverted_pendulum H=0 [{baseline.key}]")
    assert Store(tmp_path / "r").keys() == [baseline.key]

    for dry in ([], ["--dry-run"]):
        assert cli("sac_main", *dry, "--budget", "smoke", "--results", str(tmp_path / "s"), "--methods", "ce-oracle",
                   "--horizons", "0", "1", "--run-fn", "sweep_fakes:quick_run", "--no-jax-cache") == 0
        first = capsys.readouterr().out.splitlines()[0]
        assert first == ("dimreturn sweep: --methods ce-oracle at H = 0 is the baseline, plain SAC without expansion "
                         f"or model: sac inverted_pendulum H=0 [{baseline.key}]")
    assert cli("sac_main", "--dry-run", "--budget", "smoke", "--results", str(tmp_path / "s"), "--methods",
               "ce-oracle", "--horizons", "1") == 0
    assert "baseline" not in capsys.readouterr().out  # no H = 0 run asked for, nothing to say


def test_a_preempted_cluster_task_is_requeued_as_the_same_config():
    """submitit calls ``checkpoint`` on preemption or timeout and submits what it returns: the same
    task on the same config, whose run resumes from its own checkpoint (tests/test_checkpoint.py)."""
    import submitit

    task = sweep_module.ClusterTask(functools.partial(sweep_module.run_and_store, results="r"))
    config = SMOKE[1]
    again = task.checkpoint(config)
    assert isinstance(again, submitit.helpers.DelayedSubmission)
    assert again.function is task and again.args == (config,) and again.kwargs == {}


def test_a_stored_record_names_the_load_of_the_machine_as_its_run_started_and_over_the_run(tmp_path, monkeypatch):
    from dimreturn.campaign import provenance

    calls = []  # the machine at load 1 as the run starts, at load 5 from then on

    def getloadavg():
        calls.append(None)
        return (1.0 if len(calls) == 1 else 5.0, 0.0, 0.0)

    monkeypatch.setattr(provenance.os, "getloadavg", getloadavg)
    monkeypatch.setattr(provenance, "load_during", functools.partial(provenance.load_during, every_s=0.05))
    outcome = sweep_module.run_and_store(SMOKE[0], tmp_path / "r", run_fn=FakeRun(str(tmp_path / "m"), seconds=0.5),
                                         compilation_cache=False)
    assert outcome.status == "done"
    stored = Store(tmp_path / "r").provenance(SMOKE[0])
    # (1 + 5 k) / (k + 1) for k samples after the start: 3 with the end's alone, more with any during the run
    assert stored["load_before"] == 1.0 and 3.0 < stored["load_mean"] < 5.0, stored["load_mean"]
    assert stored["load_mean"] == (1.0 + 5.0 * (len(calls) - 1)) / len(calls)


def test_a_new_record_states_the_cpu_instruction_set_and_xla_settings_it_was_computed_with(tmp_path, monkeypatch):
    import hashlib
    from importlib import metadata

    import jax  # noqa: F401  (a run imports it; the record describes its backend)

    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_max_isa=AVX2")
    config = GRIDS["sac_main"].configs("smoke")[0]  # smoke compiles with options of its own
    assert config.compiler_options
    sweep_module.run_and_store(config, tmp_path / "r", run_fn=FakeRun(str(tmp_path / "m")), compilation_cache=False)
    prov = Store(tmp_path / "r").provenance(config)

    text = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    flags = sorted(set(next((line.split(":", 1)[1].split() for line in text.splitlines()
                             if line.startswith("flags")), [])))
    features = prov["cpu_features"]
    assert features["flags_count"] == len(flags)
    assert features["flags_sha256"] == (hashlib.sha256(" ".join(flags).encode()).hexdigest()[:16] if flags else None)
    assert set(features["simd"]) <= set(flags) and ("avx2" in flags) == ("avx2" in features["simd"])
    # The levels of XLA:CPU's --xla_cpu_max_isa, lowest first (its help text), by cpuinfo flag.
    levels = ["sse4_2", "avx", "avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_fp16"]
    names = ["SSE4_2", "AVX", "AVX2", "AVX512", "AVX512_VNNI", "AVX512_BF16", "AMX", "AMX_FP16"]
    had = len(levels) if all(f in flags for f in levels) else next(i for i, f in enumerate(levels) if f not in flags)
    assert features["isa"] == (names[had - 1] if had else None)
    xla = prov["xla"]
    assert xla["flags"] == "--xla_cpu_max_isa=AVX2"
    assert xla["compiler_options"] == config.compiler_options
    assert xla["jax_config"]["jax_enable_x64"] is False and xla["platform_version"]
    assert xla["jaxlib_git"] and prov["packages"]["jaxlib"] == metadata.version("jaxlib")
