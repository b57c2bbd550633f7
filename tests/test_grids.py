"""Named grids: what each figure runs at each budget, overrides, and what a budget drops."""

import dataclasses

import pytest

from dimreturn.config import CONTINUOUS_ENVS, DISCRETE_ENVS, Config, TargetAnalysis, parse_method
from dimreturn.campaign.grids import GRIDS, Grid, get_grid


def keys(configs):
    return {c.key for c in configs}


# Per grid and budget: runs = envs * gammas * agents * (1 baseline + methods * horizons > 0);
# quick keeps cells: SAC on IP CE-oracle and Retrace at H 1, 3, 5, 10, the ensembles at 1, 5, AE-oracle
# at 1; on Cartpole CE-oracle and Retrace at 1, 5; on Hopper (the campaign's committed cells)
# CE-oracle and Retrace at 1, 3, 5 and CE-NN at 1, its baseline with the probes. DQN on Breakout and
# the campaign's committed games (Asterix, SpaceInvaders, Freeway) at 0, 1, 5.
EXPECTED = {
    ("sac_main", "paper"): 5 * (1 + 5 * 6), ("sac_main", "quick"): (1 + 2 * 4 + 2 * 2 + 1) + (1 + 2 * 2) + (1 + 3 + 3 + 1),
    ("sac_main", "smoke"): 1 * (1 + 5 * 1),
    ("ddpg_main", "paper"): 155, ("ddpg_main", "quick"): 1 + 2 * 2, ("ddpg_main", "smoke"): 6,
    ("dqn_main", "paper"): 4 * (1 + 2 * 4), ("dqn_main", "quick"): 4 * (1 + 2 * 2),
    ("dqn_main", "smoke"): 2 * (1 + 2 * 1),
    ("sac_particles", "paper"): 5 * (1 + 4 * 6), ("sac_particles", "quick"): 2,
    ("sac_particles", "smoke"): 1 + 2 * 1,
    ("discount", "paper"): 3 * (1 + 2 * 6), ("discount", "quick"): 3 * (1 + 2 * 1),
    ("discount", "smoke"): 1 + 2 * 1,
    ("target_analysis", "paper"): 5, ("target_analysis", "quick"): 1, ("target_analysis", "smoke"): 1,
    ("probes", "paper"): 5, ("probes", "quick"): 1, ("probes", "smoke"): 1,
    ("gradients", "paper"): 2 * 155, ("gradients", "quick"): 25 + 7, ("gradients", "smoke"): 2 * 6,
}


def test_every_grid_is_listed_with_counts():
    assert {name for name, _ in EXPECTED} == set(GRIDS)


@pytest.mark.parametrize("name,budget", sorted(EXPECTED))
def test_grid_expansion_counts(name, budget):
    configs = GRIDS[name].configs(budget)
    assert len(configs) == EXPECTED[name, budget]
    assert len(keys(configs)) == len(configs)  # no run twice
    assert all(c.budget == budget for c in configs)


def test_horizon_zero_is_one_shared_baseline_per_env():
    configs = GRIDS["sac_main"].configs("paper")
    baselines = [c for c in configs if c.horizon == 0]
    assert sorted(c.env for c in baselines) == sorted(CONTINUOUS_ENVS)
    assert all(c.expansion == "none" and c.model is None and c.method == "sac" for c in baselines)
    # Baselines come first within each env, so the normaliser of the aggregate is run first.
    first_per_env = {}
    for c in configs:
        first_per_env.setdefault(c.env, c)
    assert all(c.horizon == 0 for c in first_per_env.values())


def test_sac_main_methods_and_horizons():
    configs = GRIDS["sac_main"].configs("paper")
    methods = {c.method for c in configs}
    assert methods == {"sac", "sac-ce-oracle", "sac-ce-ensemble", "sac-ae-oracle", "sac-ae-ensemble", "sac-retrace"}
    assert {c.horizon for c in configs} == {0, 1, 3, 5, 10, 20, 30}
    assert all(c.particles == 1 for c in configs)


def test_dqn_main_is_minatar_with_ce_oracle_and_retrace():
    configs = GRIDS["dqn_main"].configs("paper")
    assert {c.env for c in configs} == set(DISCRETE_ENVS)
    assert {c.method for c in configs} == {"dqn", "dqn-ce-oracle", "dqn-retrace"}
    assert {c.horizon for c in configs} == {0, 1, 3, 5, 10}


def test_particles_per_method():
    for c in GRIDS["sac_particles"].configs("paper"):
        expected = {"critic": 30, "actor": 10, "none": 1}[c.expansion]
        assert c.particles == expected, c.method
    assert not any("particles per target" in line for line in GRIDS["sac_particles"].dropped("paper"))
    quick = GRIDS["sac_particles"].resolve("quick")
    assert [(c.method, c.horizon, c.particles) for c in quick.configs] == [
        ("sac", 0, 1), ("sac-ce-oracle", 1, 3)]
    assert "sac_particles at quick: horizons 3, 5, 10, 20, 30 left out (the paper has 0, 1, 3, 5, 10, 20, 30)" in quick.dropped
    assert "sac_particles at quick: particles per target 3 for ce-oracle (the paper has 30 for ce-oracle)" in quick.dropped


def test_smoke_caps_the_particles_and_says_so():
    grid = GRIDS["sac_particles"]
    assert {c.particles for c in grid.configs("smoke") if c.horizon} == {2}
    assert grid.particles_at("smoke") == {m: 2 for m in grid.particles}
    assert ("sac_particles at smoke: particles per target 2 for ce-oracle, 2 for ae-ensemble (the paper has "
            "30 for ce-oracle, 10 for ae-ensemble)") in grid.dropped("smoke")
    # the particles in the critic's target and in the actor's objective, each through one model
    assert {(c.expansion, c.model) for c in grid.configs("smoke") if c.horizon} == {("critic", "oracle"),
                                                                                     ("actor", "ensemble")}


def test_discount_grid_gammas_and_shared_points():
    configs = GRIDS["discount"].configs("paper")
    assert {c.gamma for c in configs} == {0.9, 0.95, 0.99}
    assert {c.env for c in configs} == {"inverted_pendulum"}
    # gamma 0.95 is InvertedPendulum's preset: those runs are sac_main's runs, stored once.
    at_preset = keys(c for c in configs if c.gamma == 0.95)
    sac = keys(GRIDS["sac_main"].configs("paper", envs=["inverted_pendulum"], methods=["ce-oracle", "retrace"]))
    assert at_preset == sac
    smoke = GRIDS["discount"].configs("smoke")  # the preset's discount only: no run of its own
    assert {c.gamma for c in smoke} == {0.95}
    assert keys(smoke) <= keys(GRIDS["sac_main"].configs("smoke"))


@pytest.mark.parametrize("budget", ["smoke", "quick", "paper"])
def test_shared_grids_reuse_records(budget):
    sac, ddpg = keys(GRIDS["sac_main"].configs(budget)), keys(GRIDS["ddpg_main"].configs(budget))
    assert keys(GRIDS["gradients"].configs(budget)) == sac | ddpg
    assert keys(GRIDS["gradients"].configs(budget, envs=["inverted_pendulum"], horizons=[0, 3])) == (
        keys(GRIDS["sac_main"].configs(budget, envs=["inverted_pendulum"], horizons=[0, 3]))
        | keys(GRIDS["ddpg_main"].configs(budget, envs=["inverted_pendulum"], horizons=[0, 3])))
    with pytest.raises(ValueError, match="grid 'gradients': horizons = 2"):
        GRIDS["gradients"].configs(budget, horizons=[2])


def test_quick_cells_are_the_ones_the_findings_need():
    cells = {(c.env, c.agent, c.method, c.horizon) for c in GRIDS["sac_main"].configs("quick")}
    ip = {(m, h) for e, a, m, h in cells if e == "inverted_pendulum"}
    assert {m for m, _ in ip} == {"sac", "sac-ce-oracle", "sac-ce-ensemble", "sac-ae-oracle", "sac-ae-ensemble",
                                  "sac-retrace"}
    assert {h for m, h in ip if m in ("sac-ce-oracle", "sac-retrace")} == {1, 3, 5, 10}  # the plateau
    assert {h for m, h in ip if m in ("sac-ce-ensemble", "sac-ae-ensemble")} == {1, 5}  # oracle against model
    assert {h for m, h in ip if m == "sac-ae-oracle"} == {1}  # its backward pass through the simulator
    cartpole = {(m, h) for e, a, m, h in cells if e == "cartpole_swingup"}
    assert cartpole == {("sac", 0)} | {(m, h) for m in ("sac-ce-oracle", "sac-retrace") for h in (1, 5)}
    assert {c.seeds for g in GRIDS.values() for c in g.configs("quick")} == {3}
    discount = GRIDS["discount"].configs("quick")
    assert {(c.gamma, c.horizon) for c in discount} == {(g, h) for g in (0.9, 0.95, 0.99) for h in (0, 5)}


def test_the_quick_cut_is_listed_and_every_cut_run_is_a_cell_the_findings_asked_for():
    from dimreturn.campaign.grids import cut_cells

    cut = cut_cells("quick")
    assert set(cut) <= set(GRIDS) and cut_cells("paper") == {} and cut_cells("smoke") == {}
    kept = {c.key for g in GRIDS.values() for c in g.configs("quick")}
    assert all(c.key not in kept and c.budget == "quick" and c.seeds == 3 for cs in cut.values() for c in cs)
    cells = {(name, c.env, c.method, c.horizon) for name, cs in cut.items() for c in cs}
    assert ("sac_main", "inverted_pendulum", "sac-ae-oracle", 5) in cells
    assert ("sac_main", "cartpole_swingup", "sac-ce-oracle", 3) in cells
    # Of the envs quick keeps, the baselines and the plateau are kept (the campaign's envs are
    # asked for whole until their records land).
    quick_envs = {c.env for g in GRIDS.values() for c in g.configs("quick")}
    assert not any(h in (0, 10) for _, env, _, h in cells if env in quick_envs)



def test_the_campaign_is_the_locomotion_and_minatar_cells_in_priority_order_with_probes_on_the_baselines():
    from dimreturn.config import Probes
    from dimreturn.campaign.grids import CAMPAIGN, QUICK_PROBED, campaign_configs, cut_cells

    runs = campaign_configs("quick")
    assert campaign_configs("smoke") == campaign_configs("paper") == []
    kept = {c.key for g in GRIDS.values() for c in g.configs("quick")}
    assert runs and not {c.key for c in runs} & kept and len(keys(runs)) == len(runs)
    # Priority: the runs still missing come in CAMPAIGN's order (each run's cell: the first that
    # holds its env and horizon, and its method unless it is the plain run); the MinAtar games last,
    # in CAMPAIGN and so among the runs still missing (whether or not any game is still missing).
    def cell(c):
        return next(i for i, (_, env, method, hs) in enumerate(CAMPAIGN)
                    if env == c.env and c.horizon in hs and (c.horizon == 0 or c.method.endswith(method)))

    assert [cell(c) for c in runs] == sorted(cell(c) for c in runs)
    order = [grid for grid, *_ in CAMPAIGN]
    assert order[-1] == "dqn_main" and order == sorted(order, key=lambda grid: grid == "dqn_main")
    continuous = [c for c in runs if not c.discrete]
    assert not any(c.discrete for c in runs[:len(continuous)])
    # Every cell of CAMPAIGN, each horizon once; the plain runs of the probed envs carry the
    # budget's probes, nothing else does.
    def cell(c):
        return c.env, c.method.split("-", 1)[1] if c.horizon else "none", c.horizon

    want = {(env, method if h else "none", h) for grid, env, method, hs in CAMPAIGN for h in hs}
    games = {env for _, env, _, _ in CAMPAIGN}
    committed = {cell(c) for name in ("sac_main", "dqn_main") for c in GRIDS[name].configs("quick") if c.env in games}
    assert committed and committed < want  # the cells whose records are in the quick grids
    assert {cell(c) for c in runs} == want - committed
    for c in runs:
        assert c.seeds == 3 and c.budget == "quick"
        assert c.probes == (Probes.for_budget("quick", c.env) if c.horizon == 0 and c.env in QUICK_PROBED else None)
    # The findings ask for them: the Budgets page's cut lists them (and lists them apart).
    asked = {c.key for cs in cut_cells("quick").values() for c in cs}
    assert keys(runs) <= asked


def test_a_scope_puts_probes_on_the_plain_runs_of_its_probed_envs_only():
    from dimreturn.config import Probes
    from dimreturn.campaign.grids import Scope

    grid = GRIDS["sac_main"]
    scoped = dataclasses.replace(grid, scopes={"quick": Scope(cells={"hopper": {"retrace": (0, 3)},
                                                                     "inverted_pendulum": {"retrace": (0,)}},
                                                              probes=("hopper",))})
    by = {(c.env, c.horizon): c for c in scoped.configs("quick")}
    assert set(by) == {("hopper", 0), ("hopper", 3), ("inverted_pendulum", 0)}
    assert by["hopper", 0].probes == Probes.for_budget("quick")
    assert by["hopper", 3].probes is None and by["inverted_pendulum", 0].probes is None


def test_target_analysis_runs_are_sac_baselines_that_measure_targets():
    for budget in ("smoke", "quick", "paper"):
        targets = GRIDS["target_analysis"].configs(budget)
        assert all(c.method == "sac" and c.horizon == 0 for c in targets)
        assert all(c.target_analysis == TargetAnalysis.for_budget(budget) for c in targets)
        plain = {c.replace(target_analysis=None).key for c in targets}
        assert plain <= keys(GRIDS["sac_main"].configs(budget))  # the same runs, plus the analysis
        assert not keys(targets) & keys(GRIDS["sac_main"].configs(budget))  # stored apart


@pytest.mark.parametrize("name", sorted(GRIDS))
def test_smaller_budgets_are_subsets_of_the_paper_grid(name):
    grid = GRIDS[name]
    strip = lambda cs: {(c.env, c.agent, c.method, c.horizon, c.particles, c.gamma) for c in cs}  # noqa: E731
    paper = strip(grid.configs("paper"))
    # smoke and quick cap the particles per target (test_smoke_caps_the_particles_and_says_so)
    drop_particles = lambda points: {p[:4] + p[5:] for p in points}  # noqa: E731
    for budget in ("smoke", "quick"):
        assert drop_particles(strip(grid.configs(budget))) <= drop_particles(paper)


def test_smoke_keeps_every_method_code_path():
    # (sac_particles: the particle code paths, test_smoke_caps_the_particles_and_says_so)
    for name in ("sac_main", "ddpg_main", "dqn_main"):
        grid = GRIDS[name]
        assert {c.method for c in grid.configs("smoke")} == {c.method for c in grid.configs("paper")}, name


def test_quick_keeps_the_small_envs_and_the_campaigns_committed_cells():
    configs = GRIDS["sac_main"].configs("quick")
    assert {c.env for c in configs} == {"inverted_pendulum", "cartpole_swingup", "hopper"}
    hopper = sorted((c.method, c.horizon, c.probes is not None) for c in configs if c.env == "hopper")
    assert hopper == [("sac", 0, True), ("sac-ce-ensemble", 1, False), ("sac-ce-oracle", 1, False),
                      ("sac-ce-oracle", 3, False), ("sac-ce-oracle", 5, False), ("sac-retrace", 1, False), ("sac-retrace", 3, False), ("sac-retrace", 5, False)]
    assert {c.env for c in GRIDS["dqn_main"].configs("quick")} == {"breakout", "asterix", "space_invaders", "freeway"}


def test_dropped_says_what_a_budget_leaves_out():
    grid = GRIDS["sac_main"]
    assert grid.dropped("paper") == []
    quick = "\n".join(grid.dropped("quick"))
    for word in ("hopper", "walker2d", "halfcheetah", "horizons 20, 30", "3 seeds", "the paper has 9",
                 "on cartpole_swingup only ce-oracle, retrace (ce-ensemble, ae-oracle, ae-ensemble left out)",
                 "on inverted_pendulum, ae-oracle runs H 0, 1 (3, 5, 10 left out)"):
        assert word in quick
    assert "inverted_pendulum, cartpole_swingup, hopper" in quick  # the full axis, for the reader
    assert "envs" not in "\n".join(grid.dropped("quick", envs=list(CONTINUOUS_ENVS)))
    assert any("seeds" in line for line in grid.dropped("paper", seeds=3))


def test_overrides_replace_the_budget_choice():
    grid = GRIDS["sac_main"]
    configs = grid.configs("quick", envs=["hopper"], horizons=[0, 30], methods=["retrace"], seeds=2)
    assert [(c.env, c.method, c.horizon, c.seeds) for c in configs] == [
        ("hopper", "sac", 0, 2), ("hopper", "sac-retrace", 30, 2)]
    assert grid.configs("paper", envs="hopper") == grid.configs("paper", envs=["hopper"])
    # The grid's order whatever the override's order, and no duplicates.
    assert [c.horizon for c in grid.configs("smoke", horizons=[3, 0, 1, 3], methods=["retrace"])] == [0, 1, 3]


@pytest.mark.parametrize("overrides,field,allowed", [
    (dict(envs=["hoper"]), "envs", "inverted_pendulum, cartpole_swingup, hopper, walker2d, halfcheetah"),
    (dict(envs=["breakout"]), "envs", "inverted_pendulum"),
    (dict(horizons=[2]), "horizons", "0, 1, 3, 5, 10, 20, 30"),
    (dict(horizons=["3"]), "horizons", "0, 1, 3"),
    (dict(horizons=[]), "horizons", "0, 1, 3"),
    (dict(methods=["mve"]), "methods", "ce-oracle, ce-ensemble, retrace, ae-oracle, ae-ensemble"),
    (dict(seeds=0), "seeds", "an integer >= 1"),
    (dict(seeds=2.5), "seeds", "an integer >= 1"),
    (dict(gammas=[0.5]), "gammas", "preset"),
])
def test_bad_overrides_name_grid_field_and_allowed_values(overrides, field, allowed):
    with pytest.raises(ValueError) as error:
        GRIDS["sac_main"].configs("quick", **overrides)
    message = str(error.value)
    assert "grid 'sac_main'" in message and field in message and allowed in message


def test_bad_budget_and_unknown_grid():
    with pytest.raises(ValueError, match="grid 'dqn_main': budget = 'huge'.*smoke, quick, paper"):
        GRIDS["dqn_main"].configs("huge")
    with pytest.raises(ValueError, match="unknown grid 'sac'.*sac_main"):
        get_grid("sac")
    assert get_grid(GRIDS["discount"]) is GRIDS["discount"]


def test_discount_override_of_gammas():
    configs = GRIDS["discount"].configs("smoke", gammas=[0.95])
    assert {c.gamma for c in configs} == {0.95}
    assert len(configs) == 1 + 2 * 1


def test_a_custom_grid_resolves_like_the_named_ones():
    grid = Grid("mine", "none", ("sac",), ("inverted_pendulum",), ("ce-oracle",), (0, 5), particles={"ce-oracle": 4})
    resolved = grid.resolve("smoke")
    assert [(c.horizon, c.particles) for c in resolved.configs] == [(0, 1), (5, 4)]
    assert resolved.configs[1] == Config("inverted_pendulum", expansion="critic", horizon=5, particles=4, budget="smoke")


def test_record_keys_are_the_committed_ones():
    """Every grid's keys at every budget (tests/record_keys.json): a change that is meant to keep
    behaviour must keep every key; a key that changes invalidates its stored record."""
    from record_keys import committed, current

    now, then = current(), committed()
    assert sorted(now) == sorted(then)
    for grid in now:
        for budget in now[grid]:
            added, gone = set(now[grid][budget]) - set(then[grid][budget]), set(then[grid][budget]) - set(now[grid][budget])
            assert not added and not gone, f"{grid} at {budget}: {len(added)} keys new, {len(gone)} gone"


def test_a_method_label_names_its_config_and_parses_back():
    # one vocabulary: every run's label is built from, and parses back to, its config's fields
    seen = set()
    for grid in GRIDS.values():
        for budget in ("smoke", "paper"):
            for c in grid.configs(budget):
                assert parse_method(c.method) == (c.agent, c.expansion, c.model)
                seen.add(c.method)
    assert {"sac", "sac-ce-oracle", "sac-ae-ensemble", "ddpg-retrace", "dqn-ce-oracle", "dqn-retrace"} <= seen
    with pytest.raises(KeyError):
        parse_method("sac-mve-oracle")
