"""The GPU path (issue 37): the CUDA lock and make's switch, the device and the paper budget's
cost said before anything runs, the refusal on a CPU, and the device check's dry run."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from dimreturn.campaign import device as dev
from dimreturn.campaign import sweep as sweep_module
from dimreturn.cli import main as dimreturn_main
from dimreturn.config import Config
from dimreturn.campaign.costs import CostTable, Probe
from dimreturn.campaign.store import Store

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).parent


def pins(lock: Path) -> dict[str, tuple[str, frozenset]]:
    """name -> (version, hashes) of a hashed requirements file."""
    out, name = {}, None
    for line in lock.read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9_.\-]+)==([^ \\]+)", line)
        if m:
            name = m.group(1).lower()
            out[name] = (m.group(2), frozenset())
        h = re.search(r"--hash=(sha256:[0-9a-f]+)", line)
        if h and name:
            out[name] = (out[name][0], out[name][1] | {h.group(1)})
    return out


def test_the_cuda_lock_is_the_cpu_lock_plus_the_cuda_plugin_at_the_pinned_jaxlib():
    cpu, cuda = pins(ROOT / "environment.lock"), pins(ROOT / "environment-cuda.lock")
    assert {name: cuda.get(name) for name in cpu} == cpu  # every CPU pin, same version, same hashes
    jaxlib = cpu["jaxlib"][0]
    assert cuda["jax-cuda12-plugin"][0] == jaxlib and cuda["jax-cuda12-pjrt"][0] == jaxlib
    assert all(cuda[name][1] for name in cuda)  # every package hashed
    extra = set(cuda) - set(cpu)
    assert extra == {"jax-cuda12-plugin", "jax-cuda12-pjrt"} | {n for n in extra if n.startswith("nvidia-")}


def make(*args, env=None) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if k not in ("JAX_PLATFORMS", "XLA_PYTHON_CLIENT_PREALLOCATE",
                                                                "MAKEFLAGS", "MFLAGS", "MAKELEVEL")}
    return subprocess.run(["make", "--no-print-directory", *args], cwd=ROOT, capture_output=True, text=True,
                          env={**clean, **(env or {})})


def test_device_cuda_selects_the_cuda_lock_and_its_venv_and_leaves_the_cpu_path_as_it_was(tmp_path):
    cuda = make("-n", "-B", "book", "BUDGET=paper", "DEVICE=cuda").stdout
    cpu = make("-n", "-B", "book", "BUDGET=paper").stdout
    assert f"--no-deps -r environment-cuda.lock" in cuda and f"{dev.CUDA_VENV}/bin/python -m dimreturn.book " \
        "--budget paper --results results" in cuda
    assert "environment.lock" not in cuda and re.search(rf"touch {re.escape(dev.CUDA_VENV)}/\.installed-\w+", cuda)
    stamp = re.search(r"touch (\.venv/\.installed-\w+)", cpu).group(1)
    assert cpu.splitlines() == [  # the CPU path, exactly as before the switch existed
        "test -x .venv/bin/python || python3 -m venv .venv",
        ".venv/bin/python -m pip install --quiet --require-hashes --no-deps -r installer.lock",
        ".venv/bin/uv pip install --quiet --python .venv/bin/python --compile-bytecode --require-hashes --no-deps "
        "-r environment.lock",
        ".venv/bin/uv pip install --quiet --python .venv/bin/python --no-deps --no-build-isolation -e .",
        f"rm -f .venv/.installed-*; touch {stamp}",
        ".venv/bin/python -m dimreturn.book --budget paper --results results"]
    assert "DEVICE=rocm is not allowed; allowed: cpu (the default), cuda" in make("-n", "book", "DEVICE=rocm").stderr
    # What the book's command sees: a stand-in venv whose python prints its environment.
    for device, platforms, preallocate in (("cuda", "unset", "false"), ("cpu", "cpu", "unset")):
        venv = tmp_path / device
        (venv / "bin").mkdir(parents=True)
        (venv / "bin" / "python").write_text('#!/bin/sh\necho "JAX_PLATFORMS=${JAX_PLATFORMS-unset} '
                                             'PREALLOCATE=${XLA_PYTHON_CLIENT_PREALLOCATE-unset} $*"\n')
        (venv / "bin" / "python").chmod(0o755)
        planned = make("-n", "-B", "book", f"DEVICE={device}", f"VENV={venv}").stdout
        (venv / re.search(r"touch \S+/(\.installed-\w+)", planned).group(1)).touch()  # installed
        ran = make("book", f"DEVICE={device}", f"VENV={venv}", "BUDGET=paper")
        assert ran.returncode == 0, ran.stderr
        assert ran.stdout.splitlines()[-1] == (f"JAX_PLATFORMS={platforms} PREALLOCATE={preallocate} "
                                               "-m dimreturn.book --budget paper --results results")


PAPER_TEX = [p / "shared" / "paper" / "diminishing_return_value_expansion.tex" for p in (ROOT, ROOT.parent)]


@pytest.mark.skipif(not any(p.is_file() for p in PAPER_TEX), reason="the paper's source is not beside the checkout")
def test_the_table_is_the_papers_own_rows():
    tex = next(p for p in PAPER_TEX if p.is_file()).read_text()
    table = tex[:tex.index(r"\label{tab:computation_times}")]
    body = table[table.rindex(r"\textbf{H}"):table.rindex(r"\bottomrule")]
    squash = lambda text: [line.strip() for line in text.strip().splitlines()]  # noqa: E731
    assert squash(dev.PAPER_TABLE) == squash(body)


def test_paper_estimates_against_a_hand_computation_from_the_papers_table():
    flops = {c["key"]: c["flops"] for c in json.loads((ROOT / "src/dimreturn/measured/flops.json").read_text())["counts"]}
    ce5 = Config("hopper", agent="sac", expansion="critic", model="oracle", horizon=5, budget="paper")
    e = dev.paper_estimate(ce5)
    assert (e.source, e.total_s) == ("paper", 5.5 * 3600)  # 5h30m
    walker = dev.paper_estimate(ce5.replace(env="walker2d"))  # Hopper & Walker2d share the row
    assert (walker.source, walker.total_s) == ("paper", 5.5 * 3600)
    assert dev.paper_estimate(Config("hopper", agent="sac", budget="paper")).total_s == 20 * 60
    rt5 = Config("hopper", agent="sac", expansion="retrace", horizon=5, budget="paper")
    assert dev.paper_estimate(rt5).total_s / dev.paper_estimate(Config("hopper", agent="sac", budget="paper")).total_s \
        == pytest.approx(1.15)  # 23m / 20m
    # A learned model is not in the table: its oracle cell, x the FLOPs of one update (same updates and seeds).
    ens = ce5.replace(model="ensemble")
    e = dev.paper_estimate(ens)
    assert e.source == "paper x FLOPs"
    assert e.total_s == pytest.approx(5.5 * 3600 * flops[ens.key] / flops[ce5.key], rel=1e-12)
    # HalfCheetah's AE at H = 20 is '-': the nearest horizon with a time, H = 10 (168h), scaled.
    ae20 = Config("halfcheetah", agent="sac", expansion="actor", model="oracle", horizon=20, budget="paper")
    ae10 = ae20.replace(horizon=10)
    assert dev.paper_estimate(ae20).total_s == pytest.approx(168 * 3600 * flops[ae20.key] / flops[ae10.key], rel=1e-12)


def _probe(config: Config, device: str | None, wall: float, cpu: float) -> Probe:
    machine = {"cpu": "x"} if device is None else {"cpu": "x", "device": device}
    return Probe(config.key, config.to_dict(), 10, wall, wall, [wall] * 3, wall, wall, cpu, cpu, [cpu] * 3, cpu,
                 cpu, machine)


def test_a_gpu_probe_estimates_runs_on_that_gpu_only_in_wall_seconds():
    base = Config("inverted_pendulum", agent="sac", budget="paper")
    table = CostTable([_probe(base, "gpu:NVIDIA H100", wall=2.0, cpu=50.0), _probe(base.replace(seeds=1), None, 3.0, 7.0)])
    assert [p.cfg.seeds for p in table.for_device("cpu").probes.values()] == [1]  # no device named: a CPU's
    on_gpu = dev.estimator(dev.Device("gpu", "NVIDIA H100"), table)(base)
    assert (on_gpu.source, on_gpu.compile_s) == ("measured", 2.0)  # wall, not the host's 50 CPU seconds
    other_gpu = dev.estimator(dev.Device("gpu", "NVIDIA A100-SXM4-80GB"), table)(base)
    assert other_gpu.source == "paper" and other_gpu.total_s == 6 * 60  # no probe of that GPU: the paper's 6m
    assert dev.estimator(dev.Device("cpu", "cpu"), table)(base).compile_s == 7.0  # CPU seconds on a CPU


HOPPER_CE5 = ["sac_main", "--budget", "paper", "--envs", "hopper", "--methods", "ce-oracle", "--horizons", "5",
              "--estimate-fn", "sweep_fakes:no_estimate", "--no-jax-cache"]


@pytest.fixture
def no_training(monkeypatch):
    def refuse(config, progress=False):
        raise AssertionError("trained although the command is refused")

    monkeypatch.setattr(sweep_module, "train_run", refuse)


def test_the_paper_budget_is_refused_on_a_cpu_in_one_line_before_anything_is_written(tmp_path, capsys, no_training):
    results = tmp_path / "r"
    assert dimreturn_main(["sweep", *HOPPER_CE5, "--results", str(results)]) == 2
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1 and not results.exists()
    assert captured.err.startswith("dimreturn sweep: refused: budget paper on cpu: 1 missing run, estimated 5.5 "
                                   "device-hours (5.5 A100 hours of the paper's tab:computation_times)")
    assert "pass --yes" in captured.err
    assert dimreturn_main(["book", "--budget", "paper", "--train-only", "--only", "discount",
                           "--estimate-fn", "sweep_fakes:no_estimate", "--results", str(results)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dimreturn book: refused: budget paper on cpu: ") and err.count("\n") == 1
    assert not results.exists()
    assert dimreturn_main(["sweep", *HOPPER_CE5, "--results", str(results), "--dry-run"]) == 0  # a plan is no start
    assert "cost at budget paper: 1 missing run, estimated 5.5 device-hours" in capsys.readouterr().out


def test_yes_starts_the_paper_budget_on_a_cpu(tmp_path, capsys):
    results = tmp_path / "r"
    assert dimreturn_main(["sweep", *HOPPER_CE5, "--results", str(results), "--yes",
                           "--run-fn", "sweep_fakes:quick_run"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("device: cpu (JAX ") and "1 done" in out
    assert Store(results).has(Config("hopper", agent="sac", expansion="critic", model="oracle", horizon=5,
                                     budget="paper"))


def test_on_a_gpu_the_paper_budget_starts_and_its_cost_is_said_first(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(dev, "local_device", lambda: dev.Device("gpu", "NVIDIA A100-SXM4-80GB"))
    assert dimreturn_main(["sweep", *HOPPER_CE5, "--results", str(tmp_path / "r"),
                           "--run-fn", "sweep_fakes:quick_run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("device: gpu, 1 x NVIDIA A100-SXM4-80GB (JAX ")
    assert lines[1] == ("cost at budget paper: 1 missing run, estimated 5.5 device-hours (5.5 A100 hours of the "
                        "paper's tab:computation_times)")


def test_a_device_jax_cannot_start_is_one_line_and_status_2(tmp_path, capsys, monkeypatch, no_training):
    def fails():
        raise RuntimeError("JAX could not start a device (JAX_PLATFORMS='cuda'): no CUDA device")

    monkeypatch.setattr(dev, "local_device", fails)
    assert dimreturn_main(["sweep", *HOPPER_CE5, "--results", str(tmp_path / "r")]) == 2
    assert capsys.readouterr().err == ("dimreturn sweep: error: JAX could not start a device (JAX_PLATFORMS='cuda'): "
                                       "no CUDA device\n")


def test_the_device_checks_dry_run_prints_the_plan_and_its_estimate_and_touches_nothing(tmp_path):
    out = tmp_path / "out"
    done = subprocess.run(["bash", str(ROOT / "benchmarks" / "device_check.sh"), "--dry-run", str(out)],
                          capture_output=True, text=True, env={**os.environ, "PYTHON": sys.executable})
    assert done.returncode == 0, done.stderr
    text = done.stdout
    assert "1. install: make venv DEVICE=cuda" in text
    for env in ("hopper", "inverted_pendulum"):
        for name in [f"sac {env} H=0"] + [f"sac-{m} {env} H={h}" for m in ("ce-oracle", "retrace") for h in (1, 3, 5)]:
            assert f"   {name} [" in text, name
    assert text.index("sac-ce-oracle hopper H=5") < text.index("sac-ce-oracle hopper H=1")  # the paper's ratios first
    assert re.search(r"sac_main at paper: 31 runs, 0 stored, 31 missing: .*job-hours", text)
    assert not out.exists()
    bad = subprocess.run(["bash", str(ROOT / "benchmarks" / "device_check.sh"), "--dry"], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr == ("device_check.sh: unknown option --dry; allowed: --dry-run, "
                                                  "--wheels DIR and an output folder\n")


def test_the_device_check_with_carried_wheels_plans_the_images_python_and_refuses_an_empty_folder(tmp_path):
    script = str(ROOT / "benchmarks" / "device_check.sh")
    wheels = tmp_path / "whl"
    wheels.mkdir()
    env = {**os.environ, "PYTHON": sys.executable}
    empty = subprocess.run(["bash", script, "--wheels", str(wheels)], capture_output=True, text=True, env=env)
    assert empty.returncode == 2 and "holds no .whl file (make it with benchmarks/device_wheels.sh)" in empty.stderr
    for name in ("brax-0.14.2-py3-none-any.whl", "pandas-2.3.3-cp312-cp312-manylinux_2_28_x86_64.whl"):
        (wheels / name).write_bytes(b"")
    out = tmp_path / "out"
    done = subprocess.run(["bash", script, "--dry-run", "--wheels", str(wheels), str(out)], capture_output=True,
                          text=True, env=env)
    assert done.returncode == 0, done.stderr
    assert f"1. install: the image's python3 and its JAX, with the 2 wheels of {wheels} beside it" in done.stdout
    assert "make venv" not in done.stdout and not out.exists()
    missing = subprocess.run(["bash", script, "--wheels"], capture_output=True, text=True, env=env)
    assert missing.returncode == 2 and "--wheels needs a folder of wheels" in missing.stderr


def test_the_carried_wheels_are_the_locks_pins():
    """device_wheels.sh names each package at environment.lock's version (checked against the
    lock read here)."""
    done = subprocess.run(["bash", str(ROOT / "benchmarks" / "device_wheels.sh"), "--dry-run"], capture_output=True,
                          text=True)
    assert done.returncode == 0, done.stderr
    pins = done.stdout.split(": ", 1)[1].split()
    lock = dict(re.findall(r"^([A-Za-z0-9_.-]+)==(\S+)", (ROOT / "environment.lock").read_text(), re.M))
    lock = {k.lower(): v for k, v in lock.items()}
    assert {"brax", "mujoco-mjx", "distrax", "tfp-nightly", "rliable", "pandas"} <= {p.split("==")[0] for p in pins}
    for pin in pins:
        name, version = pin.split("==")
        assert lock[name.lower()] == version, pin
