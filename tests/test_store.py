"""The results store: stable keys, atomic records, validation, the grid table."""

import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dimreturn.campaign import provenance
import dataclasses

from dimreturn.config import (ABSENT, SCHEMA_VERSION, Config, ContinuousHyper, DQNHyper, EnsembleHyper, Probes,
                              TargetAnalysis, optional)
from dimreturn.campaign.grids import GRIDS
from dimreturn.campaign.store import CorruptRecordWarning, ID_COLUMNS, Store, StoreNotWritable

from sweep_fakes import fake_result

TESTS = Path(__file__).parent
BASE = Config("inverted_pendulum", expansion="critic", horizon=3, budget="smoke")


# ----- keys ----------------------------------------------------------------------------------
def test_same_config_same_key():
    assert Config("inverted_pendulum", expansion="critic", horizon=3, budget="smoke").key == BASE.key
    assert Config.from_dict(BASE.to_dict()).key == BASE.key
    assert Config.from_dict(json.loads(BASE.to_json())).key == BASE.key
    # Spelling out a default (the preset gamma, the model CE uses) is the same run.
    assert BASE.replace(gamma=0.95).key == BASE.key
    assert Config("inverted_pendulum", expansion="critic", model=None, horizon=3, budget="smoke").key == BASE.key


def test_key_is_stable_across_processes():
    code = ("from dimreturn.config import Config; "
            "print(Config('inverted_pendulum', expansion='critic', horizon=3, budget='smoke').key)")
    for hashseed in ("1", "12345"):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             env={**os.environ, "PYTHONHASHSEED": hashseed})
        assert out.stdout.split()[-1] == BASE.key


@pytest.mark.parametrize("change", [
    dict(env="cartpole_swingup"), dict(agent="ddpg"), dict(expansion="actor"), dict(expansion="retrace"),
    dict(model="ensemble"), dict(horizon=5), dict(particles=30), dict(gamma=0.99), dict(seeds=3),
    dict(budget="quick"), dict(total_steps=200), dict(batch_size=32), dict(num_evals=3), dict(eval_envs=4),
    dict(min_replay=48), dict(episode_length=80), dict(continuous=ContinuousHyper(tau=0.01)),
])
def test_any_field_change_gives_a_new_key(change):
    fields = dict(env=BASE.env, expansion="critic", horizon=3, budget="smoke")
    fields.update(change)
    assert Config(**fields).key != BASE.key


def test_a_budgets_change_of_one_envs_hyperparameters_reaches_that_env_alone():
    # quick trains HalfCheetah's temperature at 3e-4 (brax's rate); every other env and budget keeps
    # the paper's 5e-5 (tab:hyper_parameters), and a config that names its hyperparameters keeps them.
    from dimreturn.config import BUDGETS

    assert BUDGETS["quick"].continuous_by_env == {"halfcheetah": {"alpha_lr": 3e-4}}
    paper = ContinuousHyper().alpha_lr
    assert paper == 5e-5
    assert Config("halfcheetah", budget="quick").continuous.alpha_lr == 3e-4
    assert Config("halfcheetah", expansion="critic", horizon=3, budget="quick").continuous.alpha_lr == 3e-4
    for env, budget in (("halfcheetah", "paper"), ("halfcheetah", "smoke"), ("hopper", "quick"), ("walker2d", "quick")):
        assert Config(env, budget=budget).continuous.alpha_lr == paper, (env, budget)
    named = Config("halfcheetah", budget="quick", continuous=ContinuousHyper(tau=0.01)).continuous
    assert (named.alpha_lr, named.tau) == (paper, 0.01)
    # The change is part of the run, so of its key.
    assert (Config("halfcheetah", budget="quick").key
            != Config("halfcheetah", budget="quick", continuous=ContinuousHyper()).key)


# ----- keys that survive a new field --------------------------------------------------------
RESULTS = TESTS.parent / "results"
#: The fields of the keyed dataclasses when the first records were stored. A field added since is
#: declared ``optional()`` (left out of the key at its absent value), or every stored key changes.
FIRST_FIELDS = {
    Config: ("env agent expansion model horizon particles gamma seeds budget total_steps num_envs action_repeat "
             "episode_length min_replay max_replay batch_size num_evals eval_envs continuous dqn ensemble "
             "target_analysis"),
    ContinuousHyper: ("actor_lr critic_lr alpha_lr alpha_init target_entropy_scale tau hidden retrace_lambda "
                      "exploration_noise updates_per_step"),
    DQNHyper: ("lr optimizer eps_start eps_end eps_steps eval_eps target_period hidden conv_features "
               "retrace_lambda updates_per_step"),
    EnsembleHyper: ("members hidden lr weight_decay logvar_min_init logvar_max_init logvar_bound_penalty "
                    "batch_size updates_per_step holdout_fraction holdout_block pretrain_steps epochs_per_step "
                    "normalize_targets eval_transitions eval_starts"),
    TargetAnalysis: "samples particles mc_horizon horizons chunk",
    # Added with the probes, before any record of them: its later fields are optional too.
    Probes: "samples particles mc_horizon horizons models gradient_batches fit_steps chunk",
}


@pytest.mark.parametrize("cls", list(FIRST_FIELDS), ids=lambda c: c.__name__)
def test_every_field_added_since_the_first_records_is_optional(cls):
    added = [f.name for f in dataclasses.fields(cls) if f.name not in FIRST_FIELDS[cls].split()]
    plain = [name for name in added if ABSENT not in {f.name: f for f in dataclasses.fields(cls)}[name].metadata]
    assert plain == [], (f"{cls.__name__} fields {plain} change every stored record key: declare them with "
                         "config.optional() (absent from the key at their default)")


def _with_new_field(cls, spec):
    return dataclasses.make_dataclass(f"{cls.__name__}WithNewField", [("probe_interval", int | None, spec)],
                                      bases=(cls,), frozen=True)


def _committed_configs():
    for folder in sorted(p for p in RESULTS.iterdir() if (p / "config.json").is_file()):
        yield folder.name, json.loads((folder / "config.json").read_text())


def test_a_new_optional_field_keeps_every_committed_key():
    # Config and a hyperparameter dataclass each get a field defaulting to its absent value: every
    # committed record (results/) and every key of every grid at every budget (record_keys.json) stays.
    from record_keys import committed

    NewConfig, NewHyper = _with_new_field(Config, optional()), _with_new_field(ContinuousHyper, optional())
    records = list(_committed_configs())
    assert len(records) >= 37
    for key, stored in records:
        config = NewConfig.from_dict(stored)
        if config.continuous is not None:
            config = dataclasses.replace(config, continuous=NewHyper(**dataclasses.asdict(config.continuous)))
            assert type(config.continuous) is NewHyper
        assert config.key == key, f"record {key}: the new field changed its key"
    names = [f.name for f in dataclasses.fields(Config)]
    for grid, budgets in committed().items():
        for budget, keys in budgets.items():
            configs = [NewConfig(**{n: getattr(c, n) for n in names}) for c in GRIDS[grid].configs(budget)]
            assert sorted(c.key for c in configs) == keys, f"grid {grid} at {budget}"
    # Set, the new field is part of the run's identity.
    key, stored = records[0]
    assert NewConfig.from_dict({**stored, "probe_interval": 5}).key != key


def test_a_new_plain_field_would_change_the_keys():
    # The control of the test above: without optional(), the same field orphans every record.
    NewConfig = _with_new_field(Config, dataclasses.field(default=None))
    key, stored = next(_committed_configs())
    assert NewConfig.from_dict(stored).key != key
    assert Config.from_dict(stored).key == key


# ----- writing and reading -------------------------------------------------------------------
def test_save_and_load_round_trip(tmp_path):
    store = Store(tmp_path)
    result = fake_result(BASE, diverge_seed=1)
    result.extras = {"checkpoints": {"actor": np.arange(6.0).reshape(2, 3), "step": np.array([10, 20])}, "n": 3}
    where = store.save(result, provenance.collect())
    assert where == tmp_path / BASE.key and store.keys() == [BASE.key]
    assert sorted(p.name for p in where.iterdir()) == ["config.json", "extras.npz", "metrics.parquet",
                                                       "provenance.json"]
    assert store.has(BASE)
    loaded = store.load(BASE)
    pd.testing.assert_frame_equal(loaded.metrics, result.metrics)
    assert loaded.config == BASE and [s.to_dict() for s in loaded.seeds] == [s.to_dict() for s in result.seeds]
    assert (loaded.compile_s, loaded.run_s) == (0.5, 1.0)
    np.testing.assert_array_equal(loaded.extras["checkpoints"]["actor"], result.extras["checkpoints"]["actor"])
    assert loaded.extras["n"] == 3

    prov = store.provenance(BASE)
    assert prov["key"] == BASE.key and prov["schema_version"] == SCHEMA_VERSION and prov["budget"] == "smoke"
    assert prov["seeds"][1] == dict(seed=1, status="diverged", terminated_at=96, reason="non-finite loss")
    assert set(prov["git"]) == {"commit", "dirty"}
    assert {"jax", "brax", "gymnax", "flax", "optax", "numpy"} <= set(prov["packages"])
    assert prov["packages"]["numpy"] == np.__version__
    for field in ("python", "cpu", "platform", "created", "compile_s", "run_s", "host"):
        assert field in prov, field
    assert store.quarantined == []


def test_a_bad_result_is_refused_before_anything_is_written(tmp_path):
    store = Store(tmp_path)
    result = fake_result(BASE)
    result.metrics = result.metrics.drop(columns="eval_return")
    with pytest.raises(ValueError, match="eval_return"):
        store.save(result)
    result = fake_result(BASE)
    result.extras = {"a/b": 1}
    with pytest.raises(ValueError, match="'/'"):
        store.save(result)
    assert store.keys() == [] and not list((tmp_path / ".tmp").glob("*"))


@pytest.mark.parametrize("where", ["rename", "parquet"])
def test_crash_mid_write_leaves_no_partial_record_and_old_state_intact(tmp_path, monkeypatch, where):
    store = Store(tmp_path)
    other = BASE.replace(horizon=1)
    store.save(fake_result(other))
    before = {p.name: p.read_bytes() for p in (tmp_path / other.key).iterdir()}

    if where == "rename":
        monkeypatch.setattr(os, "rename", lambda *a: (_ for _ in ()).throw(OSError(5, "injected I/O error")))
        error = OSError
    else:
        def half_then_crash(self, f, **kw):
            f.write(b"PAR1 half a file")
            raise KeyboardInterrupt  # not even an Exception: cleanup must still happen
        monkeypatch.setattr(pd.DataFrame, "to_parquet", half_then_crash)
        error = KeyboardInterrupt
    with pytest.raises(error):
        store.save(fake_result(BASE))
    monkeypatch.undo()

    assert not (tmp_path / BASE.key).exists() and not store.has(BASE)
    assert store.keys() == [other.key]
    assert {p.name: p.read_bytes() for p in (tmp_path / other.key).iterdir()} == before
    assert not list((tmp_path / ".tmp").iterdir())  # the writer removed its own temp dir
    assert store.quarantined == []


def test_process_killed_mid_write_leaves_no_record(tmp_path):
    # A hard death between writing the files and the rename: nothing to clean up runs.
    code = textwrap.dedent(f"""
        import os, sys
        sys.path.insert(0, {str(TESTS)!r})
        from sweep_fakes import fake_result
        from dimreturn.config import Config
        from dimreturn.campaign.store import Store
        os.rename = lambda *a: os._exit(9)
        Store({str(tmp_path)!r}).save(fake_result(Config.from_dict({BASE.to_dict()!r})))
    """)
    assert subprocess.run([sys.executable, "-c", code]).returncode == 9
    store = Store(tmp_path)
    assert store.keys() == [] and not store.has(BASE) and store.quarantined == []
    assert len(list((tmp_path / ".tmp").iterdir())) == 1  # the orphan stays in .tmp, invisible
    store.save(fake_result(BASE))
    assert store.has(BASE)


def test_an_existing_valid_record_is_never_overwritten(tmp_path):
    store = Store(tmp_path)
    store.save(fake_result(BASE))
    first = (tmp_path / BASE.key / "metrics.parquet").read_bytes()
    second = fake_result(BASE)
    second.metrics["eval_return"] += 100.0
    assert store.save(second) == tmp_path / BASE.key
    assert (tmp_path / BASE.key / "metrics.parquet").read_bytes() == first
    assert not list((tmp_path / ".tmp").iterdir()) and store.quarantined == []


def test_an_invalid_record_in_the_way_is_moved_aside_by_save(tmp_path):
    store = Store(tmp_path)
    (tmp_path / BASE.key).mkdir()
    (tmp_path / BASE.key / "config.json").write_text("{}")
    with pytest.warns(CorruptRecordWarning):
        store.save(fake_result(BASE))
    assert store.has(BASE)
    assert [q.key for q in store.quarantined] == [BASE.key]
    assert (store.quarantined[0].moved_to / "config.json").read_text() == "{}"


# ----- validation ----------------------------------------------------------------------------
def _truncate_parquet(d):
    data = (d / "metrics.parquet").read_bytes()
    (d / "metrics.parquet").write_bytes(data[: len(data) // 2])


def _edit_config(d):
    config = json.loads((d / "config.json").read_text())
    config["horizon"] = 5
    (d / "config.json").write_text(json.dumps(config))


def _edit_provenance(field, value):
    def edit(d):
        prov = json.loads((d / "provenance.json").read_text())
        prov[field] = value
        (d / "provenance.json").write_text(json.dumps(prov))
    return edit


def _rewrite_metrics(change):
    def edit(d):
        change(pd.read_parquet(d / "metrics.parquet")).to_parquet(d / "metrics.parquet")
    return edit


CORRUPTIONS = {
    "truncated parquet": (_truncate_parquet, "metrics.parquet unreadable"),
    "edited config.json": (_edit_config, "hashes to key"),
    "config.json not json": (lambda d: (d / "config.json").write_text("{horizon: 3"), "config.json unreadable"),
    "wrong schema": (_edit_provenance("schema_version", SCHEMA_VERSION - 1), "schema version"),
    "seed fates lost": (_edit_provenance("seeds", []), "seed fates"),
    "provenance missing": (lambda d: (d / "provenance.json").unlink(), "missing provenance.json"),
    "seeds out of range": (_rewrite_metrics(lambda m: m.assign(seed=m.seed + 5)), "outside 0..1"),
    "float steps": (_rewrite_metrics(lambda m: m.assign(step=m.step + 0.5)), "'step' is float64"),
    "duplicated rows": (_rewrite_metrics(lambda m: pd.concat([m, m])), "repeat (seed, step)"),
    "no eval_return": (_rewrite_metrics(lambda m: m.drop(columns="eval_return")), "eval_return"),
    "text metric": (_rewrite_metrics(lambda m: m.assign(critic_loss="x")), "not numeric"),
}


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_corrupted_record_is_reported_moved_aside_and_treated_as_missing(tmp_path, name):
    corrupt, expected = CORRUPTIONS[name]
    store = Store(tmp_path)
    store.save(fake_result(BASE))
    corrupt(tmp_path / BASE.key)
    problems = store.problems(BASE.key)
    assert any(expected in p for p in problems), problems
    assert (tmp_path / BASE.key).exists()  # problems() only looks

    with pytest.warns(CorruptRecordWarning, match=BASE.key):
        assert store.load(BASE) is None
    assert not (tmp_path / BASE.key).exists()
    (moved,) = (tmp_path / ".corrupt").iterdir()
    assert moved.name.startswith(BASE.key) and store.quarantined[0].moved_to == moved
    assert any(expected in p for p in store.quarantined[0].problems)
    assert not store.has(BASE)  # now simply missing: no second warning, nothing else moved
    assert len(list((tmp_path / ".corrupt").iterdir())) == 1
    store.save(fake_result(BASE))
    assert store.has(BASE)


# ----- the grid table ------------------------------------------------------------------------
def test_load_grid_returns_tidy_curves_and_the_missing(tmp_path):
    store = Store(tmp_path)
    configs = GRIDS["sac_main"].configs("smoke")
    for config in configs[:4]:
        store.save(fake_result(config))
    curves, missing = store.load_grid("sac_main", "smoke")
    assert [c.key for c in missing] == [c.key for c in configs[4:]]
    assert list(curves.columns[: len(ID_COLUMNS) + 2]) == [*ID_COLUMNS, "seed", "step"]
    assert {"eval_return", "critic_loss"} <= set(curves.columns)
    per_run = configs[0].seeds * configs[0].num_evals
    assert len(curves) == 4 * per_run
    assert curves.groupby("key").size().to_dict() == {c.key: per_run for c in configs[:4]}
    first = curves[curves.key == configs[1].key].iloc[0]
    assert (first.method, first.env, first.horizon, first.gamma, first.budget) == (
        configs[1].method, "inverted_pendulum", configs[1].horizon, 0.95, "smoke")
    # Overrides narrow the table like the sweep.
    curves, missing = store.load_grid(GRIDS["sac_main"], "smoke", horizons=[0])
    assert set(curves.horizon) == {0} and missing == []


def test_load_grid_of_an_empty_store(tmp_path):
    curves, missing = Store(tmp_path / "none").load_grid("dqn_main", "smoke")
    assert not (tmp_path / "none").exists()  # reading creates nothing
    assert curves.empty and list(curves.columns) == [*ID_COLUMNS, "seed", "step"]
    assert len(missing) == len(GRIDS["dqn_main"].configs("smoke"))


# ----- where records can go ----------------------------------------------------------------------
def read_only_folder(tmp_path) -> Path:
    """An existing folder this process cannot write: chmod for a user, a read-only mount for root."""
    if os.geteuid() != 0:
        folder = tmp_path / "read-only"
        folder.mkdir()
        folder.chmod(0o555)
        return folder
    for folder in (Path("/sys"), Path("/proc")):
        try:
            os.rmdir(tempfile.mkdtemp(dir=folder))
        except OSError:
            return folder
    pytest.skip("running as root with no read-only mount to write into")


def test_check_writable_names_a_file_a_read_only_folder_and_a_path_under_a_file(tmp_path):
    file = tmp_path / "results.txt"
    file.write_text("mine")
    for where, says in [(file, "is a file"), (read_only_folder(tmp_path), "is not a writable directory"),
                        (file / "below", "is not a writable directory")]:
        with pytest.raises(StoreNotWritable, match=says) as raised:
            Store(where).check_writable()
        assert str(where) in str(raised.value)
    assert file.read_text() == "mine"


def test_check_writable_creates_the_store_and_removes_only_old_staging_leftovers(tmp_path):
    store = Store(tmp_path / "new" / "results")
    store.check_writable()
    assert (store.root / ".tmp").is_dir() and not list(store.root.glob(".writable-*"))
    old, fresh = store.root / ".tmp" / "0123456789abcdef-killed", store.root / ".tmp" / "0123456789abcdef-writing"
    for leftover in (old, fresh):
        leftover.mkdir()
        (leftover / "metrics.parquet").write_bytes(b"half")
    hours_ago = time.time() - 2 * 3600
    os.utime(old, (hours_ago, hours_ago))
    store.check_writable()
    assert not old.exists() and fresh.is_dir()


def test_record_failure_in_an_unwritable_store_reports_instead_of_raising(tmp_path):
    file = tmp_path / "results.txt"
    file.write_text("mine")
    assert Store(file).record_failure(Config(env="inverted_pendulum", budget="smoke"), "boom") is None
    assert file.read_text() == "mine"


def tree(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root``: a file's bytes, None for a folder."""
    return {str(p.relative_to(root)): None if p.is_dir() else p.read_bytes() for p in sorted(root.rglob("*"))}


def test_a_read_only_store_reports_an_invalid_record_and_leaves_it_where_it_is(tmp_path):
    Store(tmp_path / "r").save(fake_result(BASE))
    _truncate_parquet(tmp_path / "r" / BASE.key)
    before = tree(tmp_path)
    reader = Store(tmp_path / "r", read_only=True)
    with pytest.warns(CorruptRecordWarning, match=f"record {BASE.key} is invalid .*metrics.parquet unreadable.*left in place"):
        assert not reader.has(BASE)
    with pytest.warns(CorruptRecordWarning):
        assert reader.load(BASE) is None
    assert [q.key for q in reader.quarantined] == [BASE.key, BASE.key]
    with pytest.raises(StoreNotWritable, match="read-only"):
        reader.save(fake_result(Config(env="inverted_pendulum", budget="smoke")))
    assert reader.record_failure(BASE, "boom") is None
    reader.check_writable()
    Store(tmp_path / "new" / "store", read_only=True).check_writable()  # creatable: fine, and not created
    assert tree(tmp_path) == before


def test_a_read_only_store_refuses_the_locations_a_writing_one_refuses_with_the_same_line(tmp_path):
    file = tmp_path / "results.txt"
    file.write_text("mine")
    for where in (file, file / "below", read_only_folder(tmp_path), read_only_folder(tmp_path) / "below"):
        with pytest.raises(StoreNotWritable) as writing:
            Store(where).check_writable()
        with pytest.raises(StoreNotWritable) as reading:
            Store(where, read_only=True).check_writable()
        assert str(reading.value) == str(writing.value)
    assert file.read_text() == "mine"
