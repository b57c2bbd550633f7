"""The paper's experiment grids, one per figure, resolved under a budget into configs.

A :class:`Grid` names the axes of one figure of the paper (envs, methods, horizons, discount
factors, particles) at paper scale. :meth:`Grid.resolve` turns it into concrete
:class:`~dimreturn.config.Config` objects at a budget: the budget's :class:`Scope` keeps the
envs and horizons a smaller machine can afford, and the notebooks' parameter cells may
override the axes. What a budget leaves out is said by :meth:`Grid.dropped`, so every page of
the book can state it.

``horizon = 0`` is the plain agent whatever the method (:class:`Config` canonicalises it to
``expansion = "none"``), so every method of a grid shares one baseline run per env and gamma;
grids that share points (``gradients`` and ``sac_main``, ``target_analysis`` and the SAC
baselines) share the stored records, because a record's key is its config's hash.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

from dimreturn.config import (BUDGET_NAMES, CONTINUOUS_ENVS, CONTINUOUS_METHODS, DISCRETE_ENVS, DQN_HORIZONS,
                              DQN_METHODS, METHODS, PAPER_HORIZONS, Config, Probes, TargetAnalysis)


@dataclass(frozen=True)
class Scope:
    """What a budget keeps of a grid; ``None`` keeps the whole axis.

    ``cells``, where given, names per env the methods it runs and the horizons of each (an env
    or a method it does not list is not run): the budget keeps the cells of a figure that show
    its finding, not a rectangle of the paper's grid. ``probes`` names the envs whose plain
    agent (H = 0) measures the Q4 and Q5 probes (:class:`~dimreturn.config.Probes` at the
    budget's size) at its checkpoints: that run is the grid's baseline there, and a record of
    its own.
    """

    envs: tuple[str, ...] | None = None
    horizons: tuple[int, ...] | None = None
    gammas: tuple[float, ...] | None = None
    particles: int | None = None  # at most this many particles per target
    cells: Mapping[str, Mapping[str, tuple[int, ...]]] | None = None
    probes: tuple[str, ...] = ()

    def horizons_of(self, env: str, method: str, full: tuple[int, ...]) -> tuple[int, ...]:
        """The horizons this scope keeps for ``method`` on ``env`` (``full``: the grid's)."""
        if self.cells is not None:
            return tuple(h for h in full if h in self.cells.get(env, {}).get(method, ()))
        return full if self.horizons is None else tuple(h for h in full if h in self.horizons)


@dataclass(frozen=True)
class Resolved:
    """A grid at a budget: the axes it keeps, its configs (baselines first), what it drops."""

    grid: "Grid"
    budget: str
    envs: tuple[str, ...]
    methods: tuple[str, ...]
    horizons: tuple[int, ...]
    gammas: tuple[float | None, ...]
    seeds: int | None
    configs: tuple[Config, ...]
    dropped: tuple[str, ...]


@dataclass(frozen=True)
class Grid:
    """The runs behind one figure of the paper, at paper scale.

    ``gammas = (None,)`` runs each env at its preset discount. ``particles`` gives the particles
    per target for a method (1 if absent). ``scopes`` narrows the grid at the smaller budgets.
    ``target_analysis``: the runs measure the Q3 target distributions at every checkpoint
    (:class:`~dimreturn.config.TargetAnalysis` at the budget's size), which makes them
    records of their own.
    """

    name: str
    figure: str  # the tex labels the grid feeds
    agents: tuple[str, ...]
    envs: tuple[str, ...]
    methods: tuple[str, ...]
    horizons: tuple[int, ...]
    gammas: tuple[float | None, ...] = (None,)
    particles: Mapping[str, int] = field(default_factory=dict)
    scopes: Mapping[str, Scope] = field(default_factory=dict)
    target_analysis: bool = False
    #: A grid that is the union of other grids (``gradients``: every SAC and DDPG run) names
    #: them; it resolves to their configs at every budget, so it can never drift from them.
    union: tuple["Grid", ...] = ()

    def resolve(self, budget: str, *, envs: Iterable[str] | None = None,
                horizons: Iterable[int] | None = None, methods: Iterable[str] | None = None,
                gammas: Iterable[float] | None = None, seeds: int | None = None) -> Resolved:
        """The grid's configs at ``budget``.

        An override replaces the budget's choice for its axis and must name values of the
        grid (so ``envs=["hopper"]`` runs Hopper even at ``quick``); ``seeds`` replaces the
        budget's seed count. Bad values raise :class:`ValueError` before anything runs.
        """
        if budget not in BUDGET_NAMES:
            self._reject("budget", budget, BUDGET_NAMES)
        if self.union:
            return self._resolve_union(budget, envs=envs, horizons=horizons, methods=methods, gammas=gammas,
                                       seeds=seeds)
        scope = self.scopes.get(budget, Scope())
        in_cells = None if scope.cells is None else tuple(e for e in self.envs if e in scope.cells)
        envs = self._choose("envs", envs, self.envs, scope.envs if in_cells is None else in_cells)
        horizon_override = None if horizons is None else self._choose("horizons", horizons, self.horizons, None)
        method_override = None if methods is None else self._choose("methods", methods, self.methods, None)
        gammas = self._choose("gammas", gammas, self.gammas, scope.gammas)
        if seeds is not None and (isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1):
            raise ValueError(f"grid '{self.name}': seeds = {seeds!r} is not allowed; allowed: an integer >= 1")

        # The cells: per env, the horizons of each method (an override replaces the budget's choice).
        cells: dict[str, dict[str, tuple[int, ...]]] = {}
        for env in envs:
            listed = scope.cells is not None and env in scope.cells
            for method in method_override or self.methods:
                if listed and method_override is None and method not in scope.cells[env]:
                    continue
                kept = (horizon_override if horizon_override is not None
                        else scope.horizons_of(env, method, self.horizons) if listed or scope.cells is None
                        else self.horizons)
                if kept:
                    cells.setdefault(env, {})[method] = kept
        methods = tuple(m for m in self.methods if any(m in per_env for per_env in cells.values()))
        horizons = tuple(h for h in self.horizons if any(h in hs for per_env in cells.values() for hs in per_env.values()))

        analysis = TargetAnalysis.for_budget(budget) if self.target_analysis else None
        configs: dict[str, Config] = {}
        for agent in self.agents:
            for env in envs:
                for gamma in gammas:
                    for horizon in horizons:
                        for method, kept in cells.get(env, {}).items():
                            if horizon not in kept:
                                continue
                            expansion, model = METHODS[method]
                            probes = Probes.for_budget(budget, env) if horizon == 0 and env in scope.probes else None
                            c = Config(env=env, agent=agent, expansion=expansion if horizon else "none",
                                       model=model, horizon=horizon,
                                       particles=self.particles_at(budget).get(method, 1) if horizon else 1,
                                       gamma=gamma, seeds=seeds, budget=budget, target_analysis=analysis,
                                       probes=probes)
                            configs.setdefault(c.key, c)
        resolved = dict(envs=envs, methods=methods, horizons=horizons, gammas=gammas, cells=cells)
        return Resolved(self, budget, envs, methods, horizons, gammas, seeds, tuple(configs.values()),
                        tuple(self._dropped(budget, resolved, seeds, tuple(configs.values()))))

    def _resolve_union(self, budget: str, **overrides) -> Resolved:
        """The configs of every grid of :attr:`union`, each resolved with the overrides it has axes for."""
        for axis, value in overrides.items():  # a value the union does not have is an error
            if value is not None and axis != "seeds":
                self._choose(axis, value, getattr(self, axis), None)
        parts = []
        for part in self.union:
            chosen = {axis: within(part, axis, v) if axis != "seeds" else v for axis, v in overrides.items()}
            parts.append(part.resolve(budget, **chosen))
        configs = tuple({c.key: c for r in parts for c in r.configs}.values())
        union = lambda axis, full: tuple(v for v in full if any(v in getattr(r, axis) for r in parts))  # noqa: E731
        return Resolved(self, budget, union("envs", self.envs), union("methods", self.methods),
                        union("horizons", self.horizons), union("gammas", self.gammas), overrides.get("seeds"),
                        configs, tuple(dict.fromkeys(line for r in parts for line in r.dropped)))

    def particles_at(self, budget: str) -> dict[str, int]:
        """Particles per target for each method with more than one, at ``budget`` (its scope's cap)."""
        cap = self.scopes.get(budget, Scope()).particles
        return {m: n if cap is None else min(n, cap) for m, n in self.particles.items()}

    def configs(self, budget: str, **overrides) -> list[Config]:
        """The configs of :meth:`resolve`, baselines (H = 0) first within each env."""
        return list(self.resolve(budget, **overrides).configs)

    def dropped(self, budget: str, **overrides) -> list[str]:
        """Human-readable lines: what this budget (and the overrides) leave out of the paper's grid."""
        return list(self.resolve(budget, **overrides).dropped)

    # ----- internals -----------------------------------------------------------------------
    def _reject(self, axis: str, value, allowed: Sequence) -> None:
        shown = ", ".join("preset" if a is None else str(a) for a in allowed)
        raise ValueError(f"grid '{self.name}': {axis} = {value!r} is not allowed; allowed: {shown}")

    def _choose(self, axis: str, override, full: tuple, scoped: tuple | None) -> tuple:
        if override is None:
            return full if scoped is None else tuple(v for v in full if v in scoped)
        if isinstance(override, (str, int, float)):
            override = [override]
        chosen = tuple(override)
        for v in chosen:
            if v not in full or isinstance(v, bool):
                self._reject(axis, v, full)
        if not chosen:
            self._reject(axis, chosen, full)
        return tuple(v for v in full if v in chosen)  # the grid's order, no duplicates

    def _dropped(self, budget: str, kept: dict, seeds: int | None, configs: tuple[Config, ...]) -> list[str]:
        lines = []
        for axis, full in (("envs", self.envs), ("methods", self.methods),
                           ("horizons", self.horizons), ("gammas", self.gammas)):
            gone = [v for v in full if v not in kept[axis]]
            if gone:
                lines.append(f"{self.name} at {budget}: {axis} {', '.join(map(str, gone))} "
                             f"left out (the paper has {', '.join(map(str, full))})")
        # Within the kept axes: the methods an env does not run, the horizons a method does not.
        for env, per_method in kept["cells"].items():
            absent = [m for m in kept["methods"] if m not in per_method]
            if absent:
                lines.append(f"{self.name} at {budget}: on {env} only {', '.join(per_method)} "
                             f"({', '.join(absent)} left out)")
            for method, hs in per_method.items():
                gone = [h for h in kept["horizons"] if h not in hs]
                if gone:
                    lines.append(f"{self.name} at {budget}: on {env}, {method} runs H {', '.join(map(str, hs))} "
                                 f"({', '.join(map(str, gone))} left out)")
        if self.particles_at(budget) != dict(self.particles) and any(kept["horizons"]):
            here = ", ".join(f"{n} for {m}" for m, n in self.particles_at(budget).items() if m in kept["methods"])
            paper = ", ".join(f"{n} for {m}" for m, n in self.particles.items() if m in kept["methods"])
            lines.append(f"{self.name} at {budget}: particles per target {here} (the paper has {paper})")
        paper_seeds = Config(env=self.envs[0], agent=self.agents[0], budget="paper").seeds
        if configs and configs[0].seeds != paper_seeds:
            lines.append(f"{self.name} at {budget}: {configs[0].seeds} seeds per run (the paper has {paper_seeds})")
        if budget != "paper":
            for env in kept["envs"]:
                agent = self.agents[0]
                here, paper = Config(env=env, agent=agent, budget=budget), Config(env=env, agent=agent, budget="paper")
                if here.total_steps != paper.total_steps:
                    lines.append(f"{self.name} at {budget}: {env} runs {here.total_steps:,} steps "
                                 f"(the paper runs {paper.total_steps:,})")
        return lines


#: smoke: the baseline and one multi-step expansion (the rollout loop, masks and bootstrap all
#: run) of every method; a run's compile dominates there, so each horizon costs a compile.
SMOKE_HORIZONS = (0, 3)
#: quick: the horizons a CPU affords at (near) paper scale on the small envs.
QUICK_HORIZONS = (0, 1, 3, 5)
#: quick: the MinAtar games and the particles per target the cost model affords.
QUICK_DQN_ENVS = ("breakout",)
QUICK_PARTICLES = 3
#: quick: one horizon past 5 for the methods whose plateau the paper shows there (fig:sac_mve_ivg_retrace).
QUICK_PLATEAU = (0, 1, 3, 5, 10)
#: quick: the horizons kept where the cost model cuts 3 (the ends of the rise the paper shows).
QUICK_ENDS = (0, 1, 5)

#: quick: the envs whose plain SAC run measures the Q4/Q5 probes (:class:`~dimreturn.config.Probes`).
QUICK_PROBED = ("hopper", "halfcheetah", "walker2d")

#: The cells the locomotion campaign trains at quick (the paper's effects live on these tasks:
#: arXiv 2412.20537, sec. 5), in the order of their priority, cut from the bottom to fit 30
#: job-hours: ``(grid, env, method, horizons)``. A cell joins the book's quick grids (``_QUICK``
#: below) once its records are committed, so that a fresh clone's quick book never trains it;
#: until then the Budgets page lists it as being trained, with its estimated hours
#: (:func:`campaign_configs`, ``python -m dimreturn.cli campaign``).
CAMPAIGN: tuple[tuple[str, str, str, tuple[int, ...]], ...] = (
    ("sac_main", "hopper", "ce-oracle", (0, 1, 3, 5)),  # H = 0 with probes
    ("sac_main", "hopper", "retrace", (1, 3, 5)),
    ("sac_main", "halfcheetah", "ce-oracle", (0,)),  # H = 0 with probes: F5's explosion
    ("sac_main", "hopper", "ce-ensemble", (1, 3)),
    ("sac_main", "walker2d", "retrace", (0, 3)),  # H = 0 with probes
    *(("dqn_main", game, method, QUICK_ENDS) for game in ("freeway", "asterix", "space_invaders")
      for method in ("ce-oracle", "retrace")),
)


def _with_campaign(grid: str, scope: Scope) -> Scope:
    """``scope`` with the :data:`CAMPAIGN` cells of ``grid`` added (and the probed envs)."""
    cells = {env: dict(per) for env, per in (scope.cells or {}).items()}
    if scope.cells is None:  # a rectangle: its cells, spelled out
        cells = {env: {m: scope.horizons or () for m in DQN_METHODS} for env in scope.envs or ()}
    for name, env, method, hs in CAMPAIGN:
        if name == grid:
            per = cells.setdefault(env, {})
            per[method] = tuple(sorted(set(per.get(method, ())) | set(hs)))
    return dataclasses.replace(scope, envs=None, horizons=None, cells=cells, probes=QUICK_PROBED)


# What the paper's findings ask of the quick budget, in the order of their priority (critic
# expansion's plateau on InvertedPendulum first, the Q3 run last; the campaign's cells after) ...
_ASKED = {
    "sac_main": _with_campaign("sac_main", Scope(cells={
        "inverted_pendulum": {"ce-oracle": QUICK_PLATEAU, "ce-ensemble": QUICK_HORIZONS, "retrace": QUICK_PLATEAU,
                              "ae-oracle": QUICK_HORIZONS, "ae-ensemble": QUICK_HORIZONS},
        "cartpole_swingup": {"ce-oracle": QUICK_HORIZONS, "retrace": QUICK_HORIZONS}})),
    "dqn_main": _with_campaign("dqn_main", Scope(envs=QUICK_DQN_ENVS, horizons=QUICK_HORIZONS)),
    "ddpg_main": Scope(cells={"inverted_pendulum": {"ce-oracle": QUICK_HORIZONS, "retrace": QUICK_HORIZONS}}),
    "discount": Scope(horizons=(0, 3, 5)),
    "sac_particles": Scope(cells={"inverted_pendulum": {"ce-oracle": (0, 3, 5)}}, particles=QUICK_PARTICLES),
    "target_analysis": Scope(envs=("inverted_pendulum",)),
}
# ... and what quick keeps of it: the cells that fit 20 job-hours of the 2-core machine by the
# cost model (book/measured/costs.md). Each finding keeps the cells that show it; the Budgets
# page lists what was cut with its estimated hours (cut_cells).
_QUICK = {
    "sac_main": Scope(cells={
        "inverted_pendulum": {"ce-oracle": QUICK_PLATEAU, "ce-ensemble": QUICK_ENDS, "retrace": QUICK_PLATEAU,
                              "ae-oracle": (0, 1), "ae-ensemble": QUICK_ENDS},
        "cartpole_swingup": {"ce-oracle": QUICK_ENDS, "retrace": QUICK_ENDS},
        # the campaign's committed cells (CAMPAIGN): Hopper's plain run measures the probes
        "hopper": {"ce-oracle": (0, 1, 3, 5), "retrace": QUICK_HORIZONS, "ce-ensemble": (0, 1)}}, probes=QUICK_PROBED),
    # Breakout, and the campaign's committed games (CAMPAIGN: Asterix, SpaceInvaders, Freeway), at the same cells
    "dqn_main": Scope(envs=QUICK_DQN_ENVS + ("asterix", "space_invaders", "freeway"), horizons=QUICK_ENDS),
    "ddpg_main": Scope(cells={"inverted_pendulum": {"ce-oracle": QUICK_ENDS, "retrace": QUICK_ENDS}}),
    "discount": Scope(horizons=(0, 5)),
    # Particles cost several times one particle even at H = 1 (the cost table): one cell, the
    # cheapest that has a one-particle counterpart in sac_main, tests Q3's "same returns".
    "sac_particles": Scope(cells={"inverted_pendulum": {"ce-oracle": (0, 1)}}, particles=QUICK_PARTICLES),
    "target_analysis": Scope(envs=("inverted_pendulum",)),
    # The probed plain runs are the campaign's whose records are committed.
    "probes": Scope(envs=("hopper",), probes=QUICK_PROBED),
}


def _smoke_scope(**changes) -> Scope:
    # smoke: every method's code path on the smallest env.
    return Scope(envs=("inverted_pendulum",), horizons=SMOKE_HORIZONS, **changes)


def _grids() -> dict[str, Grid]:
    sac = Grid("sac_main", "fig:sac_mve_ivg_retrace, fig:aggregated_final_performance, "
               "fig:aggregated_learning_speed, tab:computation_times",
               ("sac",), CONTINUOUS_ENVS, CONTINUOUS_METHODS, PAPER_HORIZONS,
               scopes={"smoke": _smoke_scope(), "quick": _QUICK["sac_main"]})
    ddpg = Grid("ddpg_main", "fig:ddpg_aggregated, fig:ddpg_all", ("ddpg",), CONTINUOUS_ENVS,
                CONTINUOUS_METHODS, PAPER_HORIZONS,
                scopes={"smoke": _smoke_scope(), "quick": _QUICK["ddpg_main"]})
    dqn = Grid("dqn_main", "fig:discrete_aggregated", ("dqn",), DISCRETE_ENVS, DQN_METHODS, DQN_HORIZONS,
               # Breakout steps deterministically; Freeway draws randomness in its step, so the
               # oracle's stored key is exercised too.
               scopes={"smoke": Scope(envs=("breakout", "freeway"), horizons=SMOKE_HORIZONS),
                       "quick": _QUICK["dqn_main"]})
    # smoke: two particles run the averaging over particles, once in the critic's target and once
    # in the actor's objective; the particle axis is the same vmap whatever the model, so one
    # model each (the two cheapest of the four programs) runs every code path. At 10 particles,
    # actor expansion's backward pass through the simulator made it the longest run of the book.
    # quick: CE (oracle) at H = 1 only, with 3 particles (the cost table prices the others out).
    particles = Grid("sac_particles", "fig:sac_particles", ("sac",), CONTINUOUS_ENVS,
                     ("ce-oracle", "ce-ensemble", "ae-oracle", "ae-ensemble"), PAPER_HORIZONS,
                     particles={"ce-oracle": 30, "ce-ensemble": 30, "ae-oracle": 10, "ae-ensemble": 10},
                     scopes={"smoke": Scope(cells={"inverted_pendulum": {"ce-oracle": SMOKE_HORIZONS,
                                                                         "ae-ensemble": SMOKE_HORIZONS}},
                                            particles=2),
                             "quick": _QUICK["sac_particles"]})
    discount = Grid("discount", "fig:different_discount", ("sac",), ("inverted_pendulum",),
                    ("ce-oracle", "retrace"), PAPER_HORIZONS, gammas=(0.9, 0.95, 0.99),
                    # smoke: the preset's 0.95 only, whose runs are sac_main's: another discount is
                    # another constant in the same program, which at smoke would only cost compiles
                    # (the figure and the verdicts over several discounts are tested on synthetic
                    # runs: test_figures, test_findings)
                    scopes={"smoke": Scope(horizons=SMOKE_HORIZONS, gammas=(0.95,)),
                            "quick": _QUICK["discount"]})
    # Q3: plain SAC (H = 0) runs that measure the H-step target distributions, for every H of
    # the analysis, at each checkpoint inside the training program.
    targets = Grid("target_analysis", "fig:sac_h_target_wasserstein", ("sac",), CONTINUOUS_ENVS,
                   ("ce-oracle",), (0,), scopes={"smoke": _smoke_scope(), "quick": _QUICK["target_analysis"]},
                   target_analysis=True)
    # Q4 and Q5 at the checkpoints of plain SAC runs (dimreturn.rl.probes): the actor-expansion gradient
    # and the CE target's variance and bias for every H, through the oracle and a learned ensemble.
    # At quick they are sac_main's baselines of the probed envs (the same records); at paper, runs
    # of their own, as the Q3 runs are.
    probes = Grid("probes", "fig:expansion_selected_grads, fig:actor_grads_all (probes)", ("sac",), CONTINUOUS_ENVS,
                  ("ce-oracle",), (0,), scopes={"smoke": _smoke_scope(probes=("inverted_pendulum",)),
                                                "quick": _QUICK["probes"], "paper": Scope(probes=CONTINUOUS_ENVS)})
    # Gradient statistics are logged by every SAC and DDPG run: the union of both main grids.
    gradients = Grid("gradients", "fig:expansion_selected_grads, fig:critic_grads_all, "
                     "fig:actor_grads_all, fig:*_grads_all_ddpg", ("sac", "ddpg"), CONTINUOUS_ENVS,
                     CONTINUOUS_METHODS, PAPER_HORIZONS, union=(sac, ddpg))
    return {g.name: g for g in (sac, dqn, ddpg, particles, discount, targets, probes, gradients)}


#: Every named grid, by name.
GRIDS: dict[str, Grid] = _grids()


def cut_cells(budget: str = "quick") -> dict[str, list[Config]]:
    """Per grid, the runs the paper's findings ask of ``budget`` that it leaves out (the cost
    model's cut; empty at budgets without one). Runs another grid keeps are not counted."""
    if budget != "quick":
        return {}
    kept = {c.key for g in GRIDS.values() for c in g.configs(budget)}
    out = {}
    for name, scope in _ASKED.items():
        grid = GRIDS[name]
        asked = dataclasses.replace(grid, scopes={**grid.scopes, budget: scope}).configs(budget)
        out[name] = [c for c in asked if c.key not in kept]
    return out


def campaign_configs(budget: str = "quick", *, envs: Iterable[str] | None = None,
                     methods: Iterable[str] | None = None, horizons: Iterable[int] | None = None) -> list[Config]:
    """The :data:`CAMPAIGN` runs the book's ``budget`` grids do not keep yet, in the campaign's
    order of priority (empty at budgets other than quick). ``envs``, ``methods`` (of the
    expanded runs) and ``horizons`` keep only those of the campaign's; a value it does not
    have raises :class:`ValueError`."""
    chosen = {}
    for axis, values, have in (("envs", envs, [env for _, env, _, _ in CAMPAIGN]),
                               ("methods", methods, [m for _, _, m, _ in CAMPAIGN]),
                               ("horizons", horizons, [h for *_, hs in CAMPAIGN for h in hs])):
        have = list(dict.fromkeys(have))
        if values is not None:
            values = [values] if isinstance(values, (str, int)) else list(values)
            wrong = [v for v in values if v not in have or isinstance(v, bool)]
            if wrong or not values:
                raise ValueError(f"campaign: {axis} {', '.join(map(str, wrong)) or '(none)'} not allowed; "
                                 f"allowed: {', '.join(map(str, have))}")
        chosen[axis] = values
    if budget != "quick":
        return []
    kept = {c.key for g in GRIDS.values() for c in g.configs(budget)}
    out: dict[str, Config] = {}
    for name, env, method, hs in CAMPAIGN:
        if chosen["envs"] is not None and env not in chosen["envs"]:
            continue
        grid = GRIDS[name]
        cell = Scope(cells={env: {method: hs}}, probes=QUICK_PROBED)
        for c in dataclasses.replace(grid, scopes={**grid.scopes, budget: cell}).configs(budget):
            if chosen["horizons"] is not None and c.horizon not in chosen["horizons"]:
                continue
            if chosen["methods"] is not None and c.horizon and method not in chosen["methods"]:
                continue
            if c.key not in kept:
                out.setdefault(c.key, c)
    return list(out.values())


def within(grid: Grid, axis: str, values):
    """An override narrowed to the values ``grid`` has on ``axis`` (None stays None), so that one
    override (a notebook's ``envs`` parameter) applies to each grid of a page."""
    if values is None:
        return None
    values = [values] if isinstance(values, (str, int, float)) else list(values)
    full = getattr(grid, axis)
    kept = [v for v in values if v in full]
    if not kept:
        raise ValueError(f"grid '{grid.name}' has none of the {axis} {values}; it has {', '.join(map(str, full))}")
    return kept


def get_grid(grid: str | Grid) -> Grid:
    """The named grid (a :class:`Grid` passes through); unknown names raise :class:`ValueError`."""
    if isinstance(grid, Grid):
        return grid
    if grid not in GRIDS:
        raise ValueError(f"unknown grid {grid!r}; allowed: {', '.join(GRIDS)}")
    return GRIDS[grid]
