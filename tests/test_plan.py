"""Planning with estimates: the deadline scheduler, the real clock replacing the simulated one,
the progress bar's total, the dry runs of a grid and of the book, ``--train-only``'s one pool
and the options' errors. Cost tables are fakes (:func:`sweep_fakes.hours_estimate` or a dict);
nothing trains."""

import io
import time

import pytest
from tqdm import tqdm

from dimreturn import cli as dimreturn_cli
from dimreturn.campaign import sweep as sweep_module
from dimreturn.book import driver
from dimreturn.book.chapters import CHAPTER_BY_NAME
from dimreturn.campaign.costs import Estimate
from dimreturn.campaign.grids import GRIDS
from dimreturn.campaign.plan import plan_deadline
from dimreturn.campaign.store import Store
from dimreturn.config import describe
from dimreturn.campaign.sweep import sweep

from sweep_fakes import FakeRun, fake_result, hours_estimate
from test_sweep import cli

HOUR = 3600.0
CONFIGS = GRIDS["sac_main"].configs("smoke", horizons=[0, 1, 3])  # 11 configs: names only, nothing trains
TODO = GRIDS["sac_main"].configs("smoke", horizons=[0, 1, 3], methods=["ce-oracle", "retrace"])  # 5 of them
SAC_SMOKE = GRIDS["sac_main"].configs("smoke")  # H = 0 and 3: hours_estimate gives 1, 4, 4, 4 h, two unknown


def table(hours, configs=TODO):
    """A fake cost table: configs[i] takes hours[i] (None: no estimate); the others are unknown."""
    known = {c.key: Estimate(0.0, h * HOUR, "measured") for c, h in zip(configs, hours) if h is not None}
    return lambda config: known.get(config.key)


FIVE_TO_ONE = table([5, 4, 3, 2, 1])
#: The hours TODO's runs really take on the fake clock: the 5 h run ends after 1 h (the 3 h and
#: 2 h runs never start in these tests).
REAL = {TODO[0].key: 1, TODO[1].key: 4, TODO[4].key: 1}


def started(plan):
    """(hours estimated, start hour) of each started run, in start order."""
    return [(round((p.end - p.start) / HOUR, 6), round(p.start / HOUR, 6)) for p in plan.started]


def test_deadline_starts_the_longest_run_that_fits_each_free_slot():
    todo = CONFIGS[:6]
    estimate = table([3, 1, 5, None, 2, 4], todo)  # out of order on purpose; one unknown
    plan = plan_deadline(todo, estimate, jobs=2, deadline=6 * HOUR, now=0.0)
    # 5 and 4 start at once; the slot free at 4 h skips 3 h (it would end at 7 h) for 2 h; the
    # slot free at 5 h takes 1 h; 3 h does not fit anywhere; the unknown run is not started.
    assert started(plan) == [(5, 0), (4, 0), (2, 4), (1, 5)]
    assert plan.left_out == [todo[0]] and plan.unknown == [todo[3]]
    assert plan.wall_s == 6 * HOUR and plan.job_s == 12 * HOUR
    assert plan.order == [todo[2], todo[5], todo[4], todo[1]]
    assert plan.summary() == ("6 missing: 4 fit the deadline (6.0 h from now): 6.0 h at --jobs 2 (12.0 job-hours); "
                              "1 left out for the deadline (3.0 job-hours); 1 not started without an estimate")

    free = plan_deadline(todo, estimate, jobs=2, now=100.0)  # no deadline: everything, longest first, unknown last
    assert [c.key for c in free.order] == [todo[i].key for i in (2, 5, 0, 4, 1, 3)]
    assert free.wall_s == 8 * HOUR and free.job_s == 15 * HOUR and free.left_out == []
    assert free.summary(20, 14) == ("20 runs, 14 stored, 6 missing: estimated 8.0 h at --jobs 2 (15.0 job-hours) "
                                    "for 5 of them; 1 without an estimate")
    assert plan_deadline(todo, estimate, jobs=1, deadline=0.5 * HOUR).started == []
    with pytest.raises(ValueError, match="jobs = 0 is not allowed"):
        plan_deadline(todo, estimate, jobs=0)


class FakeClock:
    """Hours that pass only when a fake run says so."""

    def __init__(self):
        self.now = 1_000_000.0

    def __call__(self):
        return self.now


class ClockedRun:
    """An in-process run function that takes ``REAL`` hours of the fake clock; keeps the order."""

    def __init__(self, clock):
        self.clock, self.order = clock, []

    def __call__(self, config, progress=True):
        self.order.append(config.key)
        self.clock.now += REAL[config.key] * HOUR
        return fake_result(config)


def sweep_on_clock(tmp_path, **kw):
    """TODO swept on one slot with FIVE_TO_ONE's estimates, a deadline of 6 h and the fake clock."""
    clock = FakeClock()
    run_fn = ClockedRun(clock)
    summary = sweep("sac_main", "smoke", horizons=[0, 1, 3], methods=["ce-oracle", "retrace"],
                    results=tmp_path / "r", compilation_cache=False, run_fn=run_fn, estimate=FIVE_TO_ONE,
                    deadline=clock.now + 6 * HOUR, clock=clock, verbose=False, **kw)
    return summary, run_fn


def test_a_slot_that_frees_early_takes_the_next_fitting_run_at_the_real_clock(tmp_path):
    # Simulated, one slot of 6 h runs 5 h and then 1 h. Really, the 5 h run ends after 1 h, so
    # at 1 h the 4 h run fits, and at 5 h the 1 h run: 3 h and 2 h are left out.
    assert started(plan_deadline(TODO, FIVE_TO_ONE, 1, 6 * HOUR)) == [(5, 0), (1, 5)]
    summary, run_fn = sweep_on_clock(tmp_path, progress=False)
    assert run_fn.order == [TODO[0].key, TODO[1].key, TODO[4].key]
    assert {o.key for o in summary.done} == set(run_fn.order)
    assert [(c.key, s) for c, s in summary.left_out] == [(TODO[2].key, 3 * HOUR), (TODO[3].key, 2 * HOUR)]
    text = str(summary)
    assert "3 done, 0 already stored, 0 failed, 2 left out for the deadline" in text
    assert f"  left out for the deadline: {describe(TODO[2])} (estimated 3.0 h, does not fit)" in text


class Bars(tqdm):
    """tqdm that keeps its instances (and writes nowhere) for the test to read."""

    made = []

    def __init__(self, *args, **kw):
        super().__init__(*args, **{**kw, "disable": False, "file": io.StringIO()})
        Bars.made.append(self)


def test_the_progress_bar_counts_estimated_seconds_of_the_runs_it_starts(tmp_path, monkeypatch):
    monkeypatch.setattr(sweep_module, "tqdm", Bars)
    Bars.made.clear()
    sweep_on_clock(tmp_path, progress=True)
    (bar,) = Bars.made
    # Planned: 5 h + 1 h; the real clock fitted the 4 h run in too, and it joined the total.
    assert bar.total == bar.n == 10 * HOUR and bar.postfix == "3/3 runs, 0 failed"

    def swept(results, estimate, **kw):
        Bars.made.clear()
        summary = sweep("sac_main", "smoke", horizons=[0, 1, 3], methods=["ce-oracle", "retrace"], results=results,
                        compilation_cache=False, estimate=estimate, verbose=False, **kw)
        (bar,) = Bars.made
        return summary, bar

    summary, bar = swept(tmp_path / "r2", FIVE_TO_ONE, run_fn=FakeRun(str(tmp_path / "m"), fail_horizons=(1,)))
    assert bar.total == bar.n == 15 * HOUR and len(summary.failed) == 2
    assert bar.postfix == "5/5 runs, 2 failed"
    _, bar = swept(tmp_path / "r3", table([1, 2, None, 4, 5]), run_fn=FakeRun(str(tmp_path / "m")))
    assert bar.total == bar.n == 5 and bar.postfix == "5/5 runs, 0 failed"  # one without an estimate: runs


def test_deadline_with_two_worker_processes_leaves_out_what_cannot_fit(tmp_path):
    # Runs take a second, not their estimated hours: at the real clock all that fits 6 h starts.
    summary = sweep("sac_main", "smoke", horizons=[0, 1, 3], methods=["ce-oracle", "retrace"], jobs=2,
                    results=tmp_path / "r", compilation_cache=False, run_fn=FakeRun(str(tmp_path / "m")),
                    estimate=table([7, 5, None, 3, 1]), deadline=time.time() + 6 * HOUR,
                    progress=False, verbose=False)
    assert {o.key for o in summary.done} == {TODO[i].key for i in (1, 3, 4)}
    assert summary.left_out == [(TODO[0], 7 * HOUR), (TODO[2], None)]
    assert f"left out for the deadline: {describe(TODO[2])} (no estimate: not started under a deadline)" in str(summary)


def test_sweep_dry_run_lists_estimates_and_the_hours_of_what_is_missing(tmp_path, capsys):
    results = str(tmp_path / "r")
    assert cli("sac_main", "--budget", "smoke", "--results", results, "--horizons", "0", "--no-jax-cache",
               "--run-fn", "sweep_fakes:quick_run", "--estimate-fn", "sweep_fakes:hours_estimate") == 0
    capsys.readouterr()
    common = ["--budget", "smoke", "--results", results, "--dry-run", "--estimate-fn", "sweep_fakes:hours_estimate"]
    assert cli("sac_main", *common, "--jobs", "2") == 0
    lines = capsys.readouterr().out.splitlines()
    base, ce, ce_ens, retrace, ae, ae_ens = SAC_SMOKE
    assert f"stored   {describe(base)}" in lines
    assert f"missing  {describe(ce)}  (estimated 4.0 h, starts at +0.0 h)" in lines
    assert f"missing  {describe(ce_ens)}  (estimated 4.0 h, starts at +0.0 h)" in lines
    assert f"missing  {describe(retrace)}  (estimated 4.0 h, starts at +4.0 h)" in lines
    assert f"missing  {describe(ae)}  (no estimate)" in lines and f"missing  {describe(ae_ens)}  (no estimate)" in lines
    assert lines[-1] == ("sac_main at smoke: 6 runs, 1 stored, 5 missing: estimated 8.0 h at --jobs 2 "
                         "(12.0 job-hours) for 3 of them; 2 without an estimate")

    assert cli("sac_main", *common, "--jobs", "2", "--hours", "5") == 0
    lines = capsys.readouterr().out.splitlines()
    assert f"missing  {describe(retrace)}  (estimated 4.0 h, left out for the deadline)" in lines
    assert f"missing  {describe(ae)}  (no estimate: not started under a deadline)" in lines
    assert lines[-1] == ("sac_main at smoke: 6 runs, 1 stored, 5 missing: 2 fit the deadline (5.0 h from now): "
                         "4.0 h at --jobs 2 (8.0 job-hours); 1 left out for the deadline (4.0 job-hours); "
                         "2 not started without an estimate")
    assert cli("sac_main", *common) == 0  # one job: the three 4 h runs one after another
    assert capsys.readouterr().out.splitlines()[-1].startswith("sac_main at smoke: 6 runs, 1 stored, 5 missing: "
                                                               "estimated 12.0 h at --jobs 1 (12.0 job-hours)")


def run_book(*argv):
    return dimreturn_cli.main(["book", "--budget", "smoke", "--estimate-fn", "sweep_fakes:hours_estimate", *argv])


def test_book_dry_run_counts_shared_runs_once_and_sums_their_hours(tmp_path, capsys):
    results = tmp_path / "r"
    sweep("sac_main", "smoke", results=results, run_fn=FakeRun(str(tmp_path / "m")), compilation_cache=False,
          estimate=hours_estimate, progress=False, verbose=False)
    assert run_book("--results", str(results), "--dry-run", "--jobs", "2") == 0
    out = capsys.readouterr().out
    lines = {line.strip().split(":")[0]: line.strip() for line in out.splitlines()[1:]}
    assert lines["sac_main"] == "sac_main: 6 runs, 6 stored, 0 missing"
    # gradients is sac_main and ddpg_main: its SAC half is stored.
    assert lines["gradients"] == ("gradients: 12 runs, 6 stored, 6 missing: estimated 8.0 h at --jobs 2 "
                                  "(13.0 job-hours) for 4 of them; 2 without an estimate")
    grids = driver.grid_configs("smoke")
    distinct = {c.key: c for configs in grids.values() for c in configs}
    assert len(distinct) < sum(map(len, grids.values()))  # grids share runs
    missing = [c for c in distinct.values() if c.key not in {s.key for s in SAC_SMOKE}]
    unknown = [c for c in missing if hours_estimate(c) is None]
    job_hours = sum(hours_estimate(c).total_s for c in missing if c not in unknown) / HOUR
    total = lines["all grids in one pool (--train-only), each run counted once"]
    assert total.startswith(f"all grids in one pool (--train-only), each run counted once: {len(distinct)} runs, "
                            f"6 stored, {len(missing)} missing: estimated ")
    assert total.endswith(f" at --jobs 2 ({job_hours:.1f} job-hours) for {len(missing) - len(unknown)} of them; "
                          f"{len(unknown)} without an estimate")
    assert sorted(line.strip() for line in out.splitlines() if "no estimate:" in line) == \
        sorted(f"no estimate: {describe(c)}" for c in unknown)
    assert set(Store(results).keys()) == {c.key for c in SAC_SMOKE}  # the dry run trained nothing


def test_train_only_runs_the_whole_book_in_one_pool_within_the_deadline(tmp_path, capsys):
    results = tmp_path / "r"
    code = run_book("--results", str(results), "--train-only", "--jobs", "1", "--hours", "100",
                    "--only", "diminishing_returns", "discrete", "--run-fn", "sweep_fakes:quick_run")
    out = capsys.readouterr().out
    assert code == 0
    assert out.index("all grids in one pool") < out.index("sweep book at budget smoke")  # the estimate first
    configs = {c.key: c for g in ("sac_main", "dqn_main") for c in GRIDS[g].configs("smoke")}
    unknown = {k for k, c in configs.items() if hours_estimate(c) is None}
    assert set(Store(results).keys()) == set(configs) - unknown and len(unknown) == 2
    assert f"{len(configs) - 2} done, 0 already stored, 0 failed, 2 left out for the deadline" in out

    # One pool: the 4 h runs of both grids (3 of SAC, 4 of DQN) start before any 1 h run (grid
    # by grid, SAC's baseline would run before DQN's 4 h runs).
    order = []

    def recording(config, progress=True):
        order.append(hours_estimate(config).total_s)
        return fake_result(config)

    summary = driver.train_only("smoke", tmp_path / "r2", [CHAPTER_BY_NAME[n] for n in ("diminishing_returns",
                              "discrete")], jobs=1, run_fn=recording, estimate=hours_estimate,
                              deadline=time.time() + 100 * HOUR, progress=False, verbose=False)
    assert order == sorted(order, reverse=True) and order.count(4 * HOUR) == 7 and len(summary.done) == 10


@pytest.mark.parametrize("argv, message", [
    (["--hours", "-1"], "argument --hours: expected a number of hours > 0, got '-1'"),
    (["--hours", "nan"], "argument --hours: expected a number of hours > 0, got 'nan'"),
    (["--jobs", "0"], "argument --jobs: expected an integer >= 1, got '0'"),
])
def test_bad_plan_options_exit_2_naming_the_option(tmp_path, capsys, argv, message):
    for main in (lambda: cli("sac_main", "--results", str(tmp_path / "r"), *argv),
                 lambda: run_book("--results", str(tmp_path / "r"), "--train-only", *argv)):
        with pytest.raises(SystemExit) as exit:
            main()
        assert exit.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit:
        run_book("--results", str(tmp_path / "r"), "--hours", "3")  # the notebooks take no deadline
    assert exit.value.code == 2
    assert "argument --hours: allowed only with --train-only or --dry-run" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
