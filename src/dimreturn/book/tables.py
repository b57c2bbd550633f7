"""The budget tables of the *Budgets* page: what each budget is, what a run costs at it, and
what it leaves out of the paper's grids, all computed from :mod:`dimreturn.config`,
:mod:`dimreturn.campaign.grids` and the cost table (:mod:`dimreturn.campaign.costs`), never typed."""

from __future__ import annotations

import os

from dimreturn.book.chapters import resolve
from dimreturn.config import BUDGET_NAMES, BUDGETS, ENV_PRESETS, ENVS, Config


def steps_caps(caps: dict[str, int]) -> str:
    """A budget's step caps in words: ``96`` when one cap holds for every env, else each cap with
    its envs (in :data:`~dimreturn.config.ENVS` order), and the paper's count of those it leaves."""
    if set(caps) == set(ENVS) and len(set(caps.values())) == 1:
        return f"{next(iter(caps.values())):,}"
    by_cap: dict[int, list[str]] = {}
    for env in ENVS:
        if env in caps:
            by_cap.setdefault(caps[env], []).append(env)
    text = ", ".join(f"{cap:,} ({', '.join(envs)})" for cap, envs in sorted(by_cap.items()))
    uncapped = [env for env in ENVS if env not in caps]
    return text + "".join(f"; {env} the paper's {ENV_PRESETS[env].total_steps:,}" for env in uncapped)


def budget_summary(budget: str) -> str:
    """What a budget is, in words, from :data:`dimreturn.config.BUDGETS`."""
    spec = BUDGETS[budget]
    words = [f"{spec.seeds} seeds per run", f"{spec.eval_envs} evaluation episodes per checkpoint"]
    if spec.steps_cap:
        words.append("env steps capped at " + steps_caps(spec.steps_cap))
    if spec.num_evals:
        words.append(f"{spec.num_evals} checkpoints per run")
    if budget == "paper":
        words.append("the paper's step counts")
    return ", ".join(words)


def budget_table():
    """Every field of every budget (:data:`dimreturn.config.BUDGETS`); '–' keeps the paper's value."""
    import dataclasses

    import pandas as pd

    def shown(v) -> str:
        if v is None or v == {}:  # an empty per-env mapping changes nothing either
            return "–"
        return f"{v:,}" if isinstance(v, int) and not isinstance(v, bool) else str(v)

    rows = {f.name.replace("_", " "): [shown(getattr(BUDGETS[b], f.name)) for b in BUDGET_NAMES]
            for f in dataclasses.fields(BUDGETS["paper"]) if f.name not in ("name", "steps_cap")}
    return pd.DataFrame.from_dict(rows, orient="index", columns=list(BUDGET_NAMES), dtype=object)


def steps_table():
    """Per env and budget: env steps (collected transitions), parallel envs, checkpoints and
    seeds of a run, as :class:`~dimreturn.config.Config` resolves them."""
    import pandas as pd

    from dimreturn.config import ENV_PRESETS, ENVS

    rows = []
    for env in ENVS:
        agent = "dqn" if ENV_PRESETS[env].family == "minatar" else "sac"
        row = {"env": env}
        for b in BUDGET_NAMES:
            c = Config(env=env, agent=agent, budget=b)
            row[b] = f"{c.total_steps:,} steps, {c.num_envs} env{'s' if c.num_envs > 1 else ''}, " \
                     f"{c.num_evals} checkpoints, {c.seeds} seeds"
        rows.append(row)
    return pd.DataFrame(rows).set_index("env")


def grid_table(budget: str, results: str | os.PathLike | None = None):
    """Per named grid at ``budget``: the figures it feeds, its runs, envs and horizons, and what
    they cost on the machine of the cost table (:mod:`dimreturn.campaign.costs`): the estimated job-hours
    of all its runs and, with ``results``, how many are stored and the hours they took (compile
    and run, from their provenance). The last row counts each run once (grids share records)."""
    import pandas as pd

    from dimreturn.campaign import costs
    from dimreturn.campaign.grids import GRIDS
    from dimreturn.campaign.store import Store

    store = Store(resolve(results)) if results is not None else None

    def cost(configs) -> dict:
        ests = [costs.estimate(c) for c in configs]
        row = {"estimated job-hours": round(sum(e.total_s for e in ests if e) / 3600, 1)
               if all(ests) else "unknown for " + str(sum(e is None for e in ests))}
        if store is not None:
            stored = [c for c in configs if store.has(c)]
            provs = [store.provenance(c) for c in stored]
            row["stored"] = f"{len(stored)} of {len(configs)}"
            row["measured hours"] = round(sum(float(p["compile_s"]) + float(p["run_s"]) for p in provs) / 3600, 1)
        return row

    rows, every = [], {}
    for name, grid in GRIDS.items():
        r = grid.resolve(budget)
        every.update({c.key: c for c in r.configs})
        rows.append(dict(grid=name, figures=grid.figure, runs=len(r.configs), envs=", ".join(r.envs),
                         horizons=", ".join(map(str, r.horizons)),
                         gammas=", ".join("preset" if g is None else f"{g:g}" for g in r.gammas),
                         **cost(r.configs)))
    rows.append(dict(grid="all (each run once)", figures="", runs=len(every), envs="", horizons="", gammas="",
                     **cost(every.values())))
    return pd.DataFrame(rows).set_index("grid")


def cut_table(budget: str):
    """What the paper's findings ask of ``budget`` that it leaves out to fit its hours
    (:func:`dimreturn.campaign.grids.cut_cells`), per grid: the cells and their estimated job-hours on the
    machine of the cost table. Empty at budgets without a cut."""
    import pandas as pd

    from dimreturn.campaign import costs
    from dimreturn.campaign.grids import cut_cells
    from dimreturn.config import describe

    from dimreturn.campaign.grids import campaign_configs

    pending = {c.key for c in campaign_configs(budget)}  # listed apart: campaign_table
    cut = {name: [c for c in configs if c.key not in pending] for name, configs in cut_cells(budget).items()}
    rows = []
    for name, configs in cut.items():
        if not configs:
            continue
        ests = [costs.estimate(c) for c in configs]
        hours = sum(e.total_s for e in ests if e) / 3600
        rows.append({"grid": name, "runs left out": "; ".join(describe(c).rsplit(" [", 1)[0] for c in configs),
                     "estimated job-hours": round(hours, 1) if all(ests) else
                     f"{hours:.1f} + {sum(e is None for e in ests)} unknown"})
    if rows:
        every = {c.key: c for configs in cut.values() for c in configs}
        ests = [costs.estimate(c) for c in every.values()]
        rows.append({"grid": "all", "runs left out": f"{len(every)} runs",
                     "estimated job-hours": round(sum(e.total_s for e in ests if e) / 3600, 1)})
    return pd.DataFrame(rows, columns=["grid", "runs left out", "estimated job-hours"]).set_index("grid")


def campaign_table(budget: str, results):
    """The campaign's runs (:func:`dimreturn.campaign.grids.campaign_configs`: the cells the quick grids take
    in once their records are committed), in its order of priority: each with its estimated
    job-hours on the machine of the cost table and whether ``results`` holds it, and the running
    total. Empty at budgets without a campaign."""
    import pandas as pd

    from dimreturn.campaign import costs
    from dimreturn.config import describe
    from dimreturn.campaign.grids import campaign_configs
    from dimreturn.campaign.store import Store

    store, rows, total = Store(results, read_only=True), [], 0.0
    for c in campaign_configs(budget):
        est = costs.estimate(c)
        total += est.total_s / 3600 if est else 0.0
        rows.append({"run": describe(c).rsplit(" [", 1)[0],
                     "transitions": f"{c.total_steps:,}",
                     "estimated job-hours": round(est.total_s / 3600, 2) if est else "no estimate",
                     "total": round(total, 1), "stored": "yes" if store.has(c) else "no"})
    return pd.DataFrame(rows, columns=["run", "transitions", "estimated job-hours", "total", "stored"])
