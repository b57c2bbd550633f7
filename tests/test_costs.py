"""The cost model: estimates from probes of the real program, lines through a family, the check
against whole runs. The numbers of these tests are made up; what is checked is the arithmetic
that turns probes into estimates (a timing is never asserted)."""

import dataclasses

import pytest

from dimreturn.campaign import costs
from dimreturn.config import Config
from dimreturn.campaign.costs import CostTable, Probe, estimate, family, kind, probe_set
from dimreturn.rl.train import schedule


def probe(config: Config, step_s: float, compile_s: float = 30.0, start_s: float = 2.0, eval_s: float = 0.5) -> Probe:
    """Made-up CPU seconds; the wall-clock ones twice as long (a shared machine): estimates use CPU seconds."""
    return Probe(config.key, config.to_dict(), 50, 2 * compile_s, 2 * start_s, [20.0, 2.0, 2.0], 2 * eval_s,
                 2 * step_s, compile_s, start_s, [9.9, 1.0, 1.0], eval_s, step_s)


def ce(h: int, **kw) -> Config:
    return Config("inverted_pendulum", expansion="critic", horizon=h, budget="quick", **kw)


def test_a_probed_kind_is_its_probe_scaled_to_the_schedule_and_the_seeds():
    c = ce(3)
    table = CostTable([probe(c, step_s=0.04)])
    sch = schedule(c)
    est = table.estimate(c)
    assert est.source == "measured"
    assert est.compile_s == 30.0
    assert est.run_s == pytest.approx(2.0 + sch.num_intervals * (sch.steps_per_interval * 0.04 + 0.5))
    # Another discount and twice the seeds: the same kind, twice the run (seeds are vmapped, linear).
    six = table.estimate(ce(3, seeds=6, gamma=0.9))
    assert six.source == "measured" and six.run_s == pytest.approx(2 * est.run_s)
    # A longer run of the same kind: more steps per interval, the same intervals and evaluations.
    longer = dataclasses.replace(c, total_steps=20_000)
    assert table.estimate(longer).run_s > est.run_s


def test_other_horizons_lie_on_the_line_through_the_familys_probes():
    table = CostTable([probe(ce(1), step_s=0.02, compile_s=20.0), probe(ce(5), step_s=0.06, compile_s=40.0)])
    three = table.estimate(ce(3))
    assert three.source == "fitted"
    assert three.compile_s == pytest.approx(30.0)
    sch = schedule(ce(3))
    assert three.run_s == pytest.approx(2.0 + sch.num_intervals * (sch.steps_per_interval * 0.04 + 0.5))
    assert table.estimate(ce(10)).compile_s == pytest.approx(65.0)  # extrapolated
    # No probe of the family (Retrace): no estimate.
    assert table.estimate(Config("inverted_pendulum", expansion="retrace", horizon=3, budget="quick")) is None
    # Particles are a family of their own: their cost is not proportional to their number.
    assert table.estimate(ce(3, particles=5)) is None


def test_one_probe_and_the_plain_agent_make_a_line():
    plain = Config("inverted_pendulum", budget="quick")
    table = CostTable([probe(plain, step_s=0.01, compile_s=10.0), probe(ce(5), step_s=0.06, compile_s=40.0)])
    three = table.estimate(ce(3))
    sch = schedule(ce(3))
    assert three.source == "fitted" and three.compile_s == pytest.approx(40.0)  # the one probe's compile
    assert three.run_s == pytest.approx(2.0 + sch.num_intervals * (sch.steps_per_interval * 0.04 + 0.5))
    assert CostTable([probe(ce(5), 0.06)]).estimate(ce(3)) is None  # one point is no line
    # The plain agent of another env or agent is not the line's start.
    other = CostTable([probe(Config("cartpole_swingup", budget="quick"), 0.01), probe(ce(5), 0.06)])
    assert other.estimate(ce(3)) is None


def test_a_probed_run_pays_its_probes_once_per_checkpoint_and_its_steps_line_up_with_the_plain_agent():
    from dimreturn.config import Probes

    probed = Config("hopper", budget="quick", probes=Probes.for_budget("quick"))
    plain = Config("hopper", budget="quick")
    assert family(probed) != family(plain)  # the probes' size sets their cost: a family of their own
    p = dataclasses.replace(probe(probed, step_s=0.3), probes_cpu_s=40.0, probes_s=80.0)
    table = CostTable([p])
    sch = schedule(probed)
    est = table.estimate(probed)
    assert est.source == "measured"
    probed_checkpoints = sch.num_intervals // probed.probes.every  # every 5th of 50, the last among them
    assert probed_checkpoints == 10
    assert est.run_s == pytest.approx(2.0 + sch.num_intervals * (sch.steps_per_interval * 0.3 + 0.5)
                                      + probed_checkpoints * 40.0)
    # How often the probes measure is not part of the kind: one probe prices every spacing.
    every = dataclasses.replace(probed, probes=dataclasses.replace(probed.probes, every=1))
    assert table.estimate(every).run_s == pytest.approx(est.run_s + 40 * 40.0)
    assert table.estimate(plain) is None  # no probe of the plain kind itself
    # Expanded runs of the env take the probed run's step (which leaves its probes out) as H = 0.
    ce5 = Config("hopper", expansion="critic", horizon=5, budget="quick")
    ce3 = dataclasses.replace(ce5, horizon=3)
    table.add(probe(ce5, step_s=1.3))
    sch3 = schedule(ce3)
    assert table.estimate(ce3).run_s == pytest.approx(2.0 + sch3.num_intervals * (sch3.steps_per_interval * 0.9 + 0.5))
    # A stored probe made before probes were costed reads as one without any.
    assert Probe(**{k: v for k, v in dataclasses.asdict(probe(plain, 0.1)).items()
                    if not k.startswith("probes")}).probes_cpu_s == 0.0


def test_the_probe_set_estimates_every_config_of_the_quick_budget():
    configs = costs.budget_configs("quick")
    chosen = probe_set(configs)
    assert len({kind(c) for c in chosen}) == len(chosen)  # one probe per kind
    table = CostTable([probe(c, step_s=0.01 * (1 + c.horizon)) for c in chosen])
    assert all(table.estimate(c) is not None for c in configs)
    assert len(chosen) < len(configs)
    for f in {family(c) for c in configs if c.horizon}:  # each family once, at its largest horizon
        probed = [p.horizon for p in chosen if family(p) == f]
        assert probed == [max(c.horizon for c in configs if family(c) == f)]


def test_the_check_against_whole_runs_states_the_error():
    c = ce(3)
    table = CostTable([probe(c, step_s=0.04)])
    est = table.estimate(c).total_s
    (row,) = table.check([(c, 10.0, est - 10.0 + est)])  # the run took twice the estimate
    assert row["error"] == pytest.approx(-0.5)
    assert table.check([(ce(7, seeds=1), 1.0, 1.0)]) == []  # nothing to compare with


def test_the_table_round_trips_through_its_file(tmp_path, monkeypatch):
    table = CostTable([probe(ce(1), 0.02), probe(ce(5), 0.06)])
    path = table.save(tmp_path / "costs.json")
    again = CostTable.load(path)
    assert again.estimate(ce(3)) == table.estimate(ce(3))
    monkeypatch.setenv("DIMRETURN_COSTS", str(path))
    monkeypatch.setattr(costs, "_DEFAULT", None)
    assert estimate(ce(3)) == table.estimate(ce(3))
    assert CostTable.load(tmp_path / "absent.json").probes == {}


def test_plan_hours_schedules_the_longest_first_on_the_jobs():
    table = CostTable([probe(ce(1), 0.02), probe(ce(5), 0.06)])
    configs = [ce(1), ce(3), ce(5)]
    totals = sorted((table.estimate(c).total_s for c in configs), reverse=True)
    job_h, wall_h, unknown = costs.plan_hours(configs, table, 2)
    assert job_h == pytest.approx(sum(totals) / 3600) and unknown == []
    assert wall_h == pytest.approx(max(totals[0], totals[1] + totals[2]) / 3600)


def test_measure_times_the_pieces_of_the_real_program():
    """At smoke: the probe's timed segments are of the config's own schedule, cut to at most
    SEGMENT_STEPS env steps, and its rate is what its segments and evaluation say. (The smoke
    interval is shorter than a segment, so the probe's programs are the smoke SAC run's, which
    the session's compilation cache holds.)"""
    c = Config("inverted_pendulum", budget="smoke")
    p = costs.measure(c, segments=2)
    assert p.key == c.key and Config.from_dict(p.config) == c
    assert p.segment_steps == min(schedule(c).steps_per_interval, costs.SEGMENT_STEPS["brax"])
    assert len(p.segment_s) == len(p.segment_cpu_s) == 2
    assert min(p.compile_s, p.start_s, p.eval_s, p.compile_cpu_s, p.start_cpu_s, p.eval_cpu_s) > 0
    assert p.step_s == pytest.approx(max(p.segment_s[1] - p.eval_s, 0) / p.segment_steps)
    assert p.step_cpu_s == pytest.approx(max(p.segment_cpu_s[1] - p.eval_cpu_s, 0) / p.segment_steps)
    assert p.probes_s == p.probes_cpu_s == 0.0  # a run without the Q4/Q5 probes
    assert CostTable([p]).estimate(c).source == "measured"


def test_measure_times_a_probed_runs_checkpoint_probes_once_and_leaves_them_out_of_its_steps():
    """At smoke, with the Q4/Q5 probes: they are timed alone (a cost per checkpoint), and a
    segment that ended with them (the schedule's own rule, ``probes.probed``) counts its steps
    without them; the table adds them once per probed checkpoint of the run."""
    from dimreturn.config import Probes
    from dimreturn.rl.probes import probed

    c = Config("inverted_pendulum", budget="smoke", probes=Probes.for_budget("smoke"))
    p = costs.measure(c, segments=2)
    assert p.probes_s > 0 and p.probes_cpu_s > 0
    due = bool(probed(c.probes.every, 2, schedule(c).num_intervals))  # the second segment, the one counted
    assert due  # smoke probes at its second checkpoint, so the subtraction below is exercised
    assert p.step_s == pytest.approx(max(p.segment_s[1] - p.eval_s - due * p.probes_s, 0) / p.segment_steps)
    assert p.step_cpu_s == pytest.approx(max(p.segment_cpu_s[1] - p.eval_cpu_s - due * p.probes_cpu_s, 0)
                                         / p.segment_steps)
    n = schedule(c).num_intervals
    checkpoints = sum(bool(probed(c.probes.every, i, n)) for i in range(1, n + 1))
    without = dataclasses.replace(p, probes_s=0.0, probes_cpu_s=0.0)
    assert (CostTable([p]).estimate(c).run_s - CostTable([without]).estimate(c).run_s
            == pytest.approx(checkpoints * p.probes_cpu_s))


def test_a_probe_whose_process_dies_is_reported_and_the_others_are_stored(tmp_path, capsys):
    from sweep_fakes import probe_worker_that_dies_on_the_baseline

    todo = probe_set(costs.budget_configs("smoke"))[:4]  # cheap first: the H = 0 runs among them
    table = costs.measure_missing("smoke", tmp_path / "costs.json", jobs=2, limit=4,
                                  worker=probe_worker_that_dies_on_the_baseline)
    assert any(c.horizon == 0 for c in todo) and any(c.horizon > 0 for c in todo)
    assert {p.key for p in table.probes.values()} == {c.key for c in todo if c.horizon > 0}
    assert "its process ended without an answer" in capsys.readouterr().out


def test_the_measured_tables_are_package_data_found_without_a_checkout(monkeypatch):
    """The cost and FLOP tables live inside the package (declared package data), so an installed
    wheel finds them where a checkout does; the environment variables still override them."""
    import tomllib
    from pathlib import Path

    import dimreturn
    from dimreturn.campaign import flops

    monkeypatch.delenv("DIMRETURN_COSTS", raising=False)
    monkeypatch.delenv("DIMRETURN_FLOPS", raising=False)
    package = Path(dimreturn.__file__).resolve().parent
    assert costs.default_table_path() == package / "measured" / "costs.json"
    assert flops.default_table_path() == package / "measured" / "flops.json"
    assert costs.default_table_path().is_file() and flops.default_table_path().is_file()
    declared = tomllib.loads((package.parents[1] / "pyproject.toml").read_text())
    assert "measured/*.json" in declared["tool"]["setuptools"]["package-data"]["dimreturn"]
    monkeypatch.setenv("DIMRETURN_COSTS", "/elsewhere/costs.json")
    assert costs.default_table_path() == Path("/elsewhere/costs.json")


def test_the_check_against_whole_runs_reads_the_campaigns_records_too(monkeypatch):
    """A campaign cell's record (not in the book's grids yet) is a whole run the estimates are
    checked against, as the grids' records are."""
    from dimreturn.campaign import grids, store

    cell = grids.campaign_configs("quick")[0]
    kept = costs.budget_configs("quick")[0]

    class Held:  # a store that holds exactly these two records
        def __init__(self, root):
            self.root = root

        def has(self, c):
            return c.key in (cell.key, kept.key)

        def provenance(self, c):
            return {"compile_s": 10.0, "run_s": 100.0 if c.key == cell.key else 50.0}

    monkeypatch.setattr(store, "Store", Held)
    runs = {c.key: (compile_s, run_s) for c, compile_s, run_s in costs.stored_runs("anywhere", "quick")}
    assert runs == {kept.key: (10.0, 50.0), cell.key: (10.0, 100.0)}


def test_the_cli_writes_the_page_from_the_table_and_refuses_bad_counts(tmp_path, capsys):
    """``dimreturn costs report`` writes what :func:`costs.report` makes of the table it is given;
    ``--jobs 0`` and ``--steps 0`` exit 2 naming the option, before anything is probed."""
    from dimreturn import cli

    path = tmp_path / "costs.json"
    CostTable([probe(ce(1), step_s=0.02), probe(ce(5), step_s=0.06)]).save(path)
    out = tmp_path / "costs.md"
    assert cli.main(["costs", "report", "--budget", "smoke", "--table", str(path), "--out", str(out)]) == 0
    assert out.read_text() == costs.report("smoke", CostTable.load(path), None)
    for option in ("--jobs", "--steps"):
        with pytest.raises(SystemExit) as exit_:
            cli.main(["costs", "measure", "--table", str(path), option, "0"])
        assert exit_.value.code == 2 and f"{option} 0: allowed: an integer >= 1" in capsys.readouterr().err
