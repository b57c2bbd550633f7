"""The book: every notebook executed with papermill at a budget, then rendered by Jupyter Book.

``make book BUDGET=quick`` runs ``python -m dimreturn.book --budget quick --results results``:

0. it prints, per grid, the runs stored and missing and the estimated hours of the missing ones
   at ``--jobs`` (:func:`outlook`; ``--dry-run`` prints only that). ``--train-only`` then trains
   every missing run of the book in one pool, longest first, within ``--hours`` if given, and
   executes no notebook (:func:`train_only`); the notebooks themselves train without a deadline.
1. each notebook of :data:`CHAPTERS` (``notebooks/<name>.ipynb``, in the order of ``_toc.yml``)
   is executed by papermill with the parameters ``budget``, ``results``, ``executor``, ``jobs``
   and ``figures`` into an executed copy; the source notebooks are never written. A notebook
   runs what its grids lack in the results store (:func:`dimreturn.sweep.sweep`) and reads the
   rest, so a second build computes nothing. A cell that raises stops everything: no failed
   notebook is ever rendered (its copy goes to ``_build/failed/<budget>/`` for inspection).
2. the book is staged in ``_build/book/<budget>/`` -- ``_config.yml`` and ``_toc.yml`` of the
   repository root, the prose pages of ``book/`` and the executed notebooks in ``notebooks/`` --
   and built by ``jupyter-book build`` with execution off and warnings as errors, into
   ``_build/book/<budget>/_build/html``, and copied to ``_build/html`` (the last budget built).

Figures are written as PNG and PDF to ``_build/figures/<budget>/`` as well.

The notebooks share :class:`Page`: it runs and loads a page's grids, states the budget and the
provenance of the page's numbers (read from the records, never typed), says what the grid
drops at this budget, and shows and saves figures.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import io
import os
import re
import shutil
import subprocess
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

from dimreturn.config import BUDGET_NAMES, BUDGETS, Config
from dimreturn.grids import within

# ----- the chapters ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Chapter:
    """One notebook of the book: the grids it runs and the figures it promises (file stems in
    the figure folder; the book's test checks that each is rendered)."""

    name: str
    title: str
    grids: tuple[str, ...] = ()
    figures: tuple[str, ...] = ()

    @property
    def source(self) -> Path:
        return root() / "notebooks" / f"{self.name}.ipynb"


#: Every notebook, in the order of the table of contents.
CHAPTERS: tuple[Chapter, ...] = (
    Chapter("budgets", "Budgets"),
    Chapter("preliminaries", "Preliminaries: the value-expansion estimators", figures=("appendix_a_identity",)),
    Chapter("diminishing_returns", "Diminishing returns on continuous control", ("sac_main",),
            ("sac_learning_curves", "sac_final_performance", "sac_learning_speed", "sac_improvement",
             "sac_performance_profiles", "sac_cost")),
    Chapter("discrete", "Diminishing returns on discrete control", ("dqn_main",),
            ("dqn_aggregated", "dqn_learning_curves", "dqn_final_performance", "dqn_improvement",
             "dqn_performance_profiles", "dqn_cost")),
    Chapter("target_distributions", "Q3: H-step target distributions", ("target_analysis",),
            ("sac_target_distributions",)),
    Chapter("target_variance", "Q4: is target variance the cause?", ("ddpg_main", "sac_particles", "sac_main"),
            ("ddpg_aggregated", "ddpg_final_performance", "sac_particles")),
    Chapter("gradients", "Q5: gradients", ("gradients",),
            ("selected_gradients", "sac_critic_gradients", "sac_actor_gradients", "ddpg_critic_gradients",
             "ddpg_actor_gradients")),
    Chapter("discount", "Q6: the discount factor", ("discount",), ("discount_ablation_ce", "discount_ablation_retrace")),
    Chapter("model_error", "Model error and its cost", ("sac_main", "ddpg_main"),
            ("sac_compounding_error", "ddpg_compounding_error")),
    Chapter("appendix", "Appendix: hyperparameters, computation times, DDPG per env",
            ("sac_main", "ddpg_main", "dqn_main"), ("ddpg_learning_curves",)),
)
CHAPTER_BY_NAME = {c.name: c for c in CHAPTERS}


def root() -> Path:
    """The repository root: the directory holding ``_toc.yml``, searched upwards from the working
    directory (a notebook opened in ``notebooks/``), else from this file (an editable install)."""
    for start in (Path.cwd(), Path(__file__).resolve().parent):
        for d in (start, *start.parents):
            if (d / "_toc.yml").is_file() and (d / "notebooks").is_dir():
                return d
    raise FileNotFoundError("no _toc.yml above the working directory or the dimreturn package: "
                            "run from the repository")


def resolve(path: str | os.PathLike) -> Path:
    """A path given to the book: absolute as is, relative to the repository root otherwise."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else root() / p


def figures_dir(budget: str) -> Path:
    return root() / "_build" / "figures" / budget


def log_dir(budget: str) -> Path:
    """Where a page's kernel and native libraries log (XLA's compile alarms, the kernel's own log)."""
    return root() / "_build" / "logs" / budget


def stage_dir(budget: str) -> Path:
    return root() / "_build" / "book" / budget


# ----- running grids from a notebook -------------------------------------------------------------


@contextlib.contextmanager
def _key_lock(results: Path, key: str) -> Iterator[None]:
    """An exclusive lock on one record key of a store, across the processes of this machine
    (notebooks executed side by side share a store: a config two of them need is trained once).
    The lock files live in the temporary directory, not in the store, which may be committed."""
    import hashlib
    import tempfile

    store_id = hashlib.sha256(str(Path(results).resolve()).encode()).hexdigest()[:16]
    folder = Path(tempfile.gettempdir()) / "dimreturn-locks" / store_id
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / f"{key}.lock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


class LockedRun:
    """A sweep ``run_fn`` that trains a config under its key's lock and stores it before letting
    go, so that a second process waiting for the same config finds the record and reuses it.
    ``run_fn``: the trainer (default :func:`dimreturn.sweep.train_run`); picklable for the
    subprocess and cluster executors."""

    def __init__(self, results: str | os.PathLike, run_fn=None):
        self.results = str(results)
        self.run_fn = run_fn

    def __call__(self, config: Config, progress: bool = True):
        from dimreturn import provenance
        from dimreturn.store import Store
        from dimreturn.sweep import train_run

        store = Store(self.results)
        with _key_lock(Path(self.results), config.key):
            stored = store.load(config)
            if stored is not None:
                return stored
            with quiet_stdout():
                result = (self.run_fn or train_run)(config, progress=progress)
            store.save(result, provenance.collect())  # before the lock is released
            return result


@contextlib.contextmanager
def quiet_stdout() -> Iterator[None]:
    """Swallow what imports print on stdout (``import brax.envs`` prints 'Failed to import warp')."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


_NATIVE_LOG = None


def _native_stderr_to(path: Path) -> Path | None:
    """Send what native code writes to file descriptor 2 (XLA's "Very slow compile?" alarms,
    absl logging) to ``path`` instead of the page: a kernel forwards that descriptor into the
    notebook, where it would read like an error. Python's ``sys.stderr`` (warnings, tracebacks)
    is the kernel's own stream and still reaches the page. Only inside a kernel; once per process."""
    global _NATIVE_LOG
    if _NATIVE_LOG is not None or "ipykernel" not in sys.modules:
        return _NATIVE_LOG
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 2)
    os.close(fd)
    _NATIVE_LOG = path
    return path


class RunsFailed(RuntimeError):
    """Some runs of a page's grid failed; the page would show partial results, so it stops."""


class Page:
    """What every notebook does around its figures.

    ``page = Page("diminishing_returns", budget=budget, results=results, ...)`` with the
    notebook's parameters; ``page.runs("sac_main")`` runs what the store lacks and returns the
    grid's tidy curves; ``page.header()`` states the budget, the provenance of the numbers and
    what the budget leaves out; ``page.show(fig, "sac_learning_curves")`` displays a figure and
    saves it as PNG and PDF; ``page.finish()`` checks that every promised figure was shown.
    """

    def __init__(self, chapter: str, *, budget: str, results: str | os.PathLike = "results",
                 executor: str = "local", jobs: int = 1, figures: str | os.PathLike | None = None,
                 envs: Sequence[str] | None = None, horizons: Sequence[int] | None = None,
                 seeds: int | None = None, run_fn=None):
        from dimreturn.store import Store

        if budget not in BUDGET_NAMES:
            raise ValueError(f"budget = {budget!r} is not allowed; allowed: {', '.join(BUDGET_NAMES)}")
        self.chapter = CHAPTER_BY_NAME[chapter]
        self.budget = budget
        self.results = resolve(results)
        self.store = Store(self.results)
        self.executor, self.jobs = executor, int(jobs)
        self.run_fn = run_fn  # the trainer (tests pass a fake); default dimreturn.train.run
        self.figures = resolve(figures) if figures else figures_dir(budget)
        self.overrides = dict(envs=envs, horizons=horizons, seeds=seeds)
        self.configs: dict[str, Config] = {}  # every config whose record this page reads
        self.grid_configs: dict[str, tuple[Config, ...]] = {}
        self.dropped: dict[str, list[str]] = {}
        self.computed = 0  # runs trained while executing this page
        self.shown: list[str] = []
        self.started = time.time()
        self.native_log = _native_stderr_to(log_dir(budget) / f"{chapter}.log")

    # ----- data ----------------------------------------------------------------------------------
    def overrides_for(self, grid) -> dict[str, Any]:
        return dict(envs=within(grid, "envs", self.overrides["envs"]),
                    horizons=within(grid, "horizons", self.overrides["horizons"]),
                    seeds=self.overrides["seeds"])

    def runs(self, grid_name: str, **overrides):
        """The tidy curves of ``grid_name`` at the page's budget, after running what is missing.

        ``overrides`` (e.g. ``methods=[...]``) narrow the grid further; the notebook's ``envs``,
        ``horizons`` and ``seeds`` parameters always apply. A failed run raises
        :class:`RunsFailed` with the sweep's summary (tracebacks are in the store's
        ``failures/``)."""
        from dimreturn.grids import get_grid
        from dimreturn.sweep import sweep

        grid = get_grid(grid_name)
        chosen = {**self.overrides_for(grid), **overrides}
        plan = grid.resolve(self.budget, **chosen)
        missing = [c for c in plan.configs if not self.store.has(c)]
        if missing:
            print(f"{grid.name}: {len(missing)} of {len(plan.configs)} runs are not stored yet; running them "
                  f"({self.executor}, {self.jobs} at a time)", flush=True)
            summary = sweep(grid, self.budget, results=self.results, executor=self.executor, jobs=self.jobs,
                            run_fn=LockedRun(self.results, self.run_fn), progress=False, verbose=False, **chosen)
            if summary.failed:
                raise RunsFailed(str(summary))
            self.computed += len(summary.done)
        loaded = self.store.load_grid(grid, self.budget, **chosen)
        if loaded.missing:  # e.g. a SLURM sweep submitted without waiting
            raise RunsFailed(f"{grid.name}: {len(loaded.missing)} runs are still missing from {self.results}")
        self.configs.update({c.key: c for c in plan.configs})
        self.grid_configs[grid.name] = plan.configs
        self.dropped[grid.name] = list(plan.dropped)
        return loaded.curves

    @staticmethod
    def normalizable(table, agent: str):
        """``table`` without the envs whose ``agent`` H = 0 baseline never scores above 0 (there the
        paper's normalization, by the baseline's best IQM, is undefined: a smoke run of Freeway
        crosses no road). What is left out is said on the page, where it happens."""
        from IPython.display import Markdown, display

        from dimreturn.analysis import aggregate as ag

        keep, gone = [], []
        for env in dict.fromkeys(table.loc[table["agent"] == agent, "env"]):
            try:
                ag.normalization_constants(table[table["env"] == env], agent)
                keep.append(env)
            except ValueError:
                gone.append(env)
        if gone:
            display(Markdown(f"*Left out of the normalized statistics of {agent.upper()}:* "
                             f"{', '.join(f'`{e}`' for e in gone)} -- the H = 0 baseline's best IQM return "
                             f"there is not above 0, so returns cannot be normalized by it."))
        if not keep:
            raise ValueError(f"no env of these {agent} runs has a baseline return above 0 to normalize by")
        return table[table["env"].isin(keep) | (table["agent"] != agent)]

    @staticmethod
    def envs_present(preferred: Sequence[str], table) -> list[str]:
        """``preferred`` envs (the paper's choice for a figure) that ``table`` has; if none, every
        env it has (a smaller budget may keep other envs)."""
        have = list(dict.fromkeys(table["env"]))
        return [e for e in preferred if e in have] or have

    def config(self, grid_name: str) -> Config:
        """The first config of a grid at the page's budget (for budget-derived settings)."""
        from dimreturn.grids import get_grid

        grid = get_grid(grid_name)
        return grid.resolve(self.budget, **self.overrides_for(grid)).configs[0]

    # ----- what the page states --------------------------------------------------------------
    def header(self, live: str | None = None):
        """Markdown at the top of a page (a cell's last expression): the budget, the provenance of
        its numbers (from the records it read, or -- ``live`` -- from this execution for numbers
        computed on the page), and what the budget drops."""
        from dimreturn import provenance

        paragraphs = [f"**Budget: `{self.budget}`** — {budget_summary(self.budget)}."]
        if self.configs:
            provs = [self.store.provenance(c) for c in self.configs.values()]
            grids = ", ".join(f"`{g}`" for g in self.dropped)
            trained = (f"{self.computed} of them {'was' if self.computed == 1 else 'were'} not stored when "
                       f"this page started and trained while it ran." if self.computed
                       else "all read from the store, none trained while this page ran.")
            paragraphs.append(f"**Numbers:** {len(provs)} stored run{'s' if len(provs) != 1 else ''} of {grids} in "
                              f"`{_shown_path(self.results)}`; {trained}")
            paragraphs += provenance_lines(provs)
        if live:
            paragraphs.append(f"**Computed on this page:** {live}")
        if live or not self.configs:
            import jax  # noqa: F401  (provenance names JAX's devices only once JAX is imported)

            paragraphs += provenance_lines([provenance.collect()], what="Executed")
        dropped = [line for grid_lines in self.dropped.values() for line in grid_lines]
        text = paragraphs[0] + "\n\n" + "\n".join(f"- {p}" for p in paragraphs[1:])
        if dropped:
            text += "\n\n**Left out at this budget** (`Grid.dropped`):\n\n" + "\n".join(f"- {d}" for d in dropped)
        elif self.dropped:
            text += "\n\n**Left out at this budget:** nothing; this is the paper's grid."
        return _markdown(text)

    def show(self, fig, name: str):
        """Display ``fig`` and save it as ``<figures>/<name>.png`` and ``.pdf``."""
        import matplotlib.pyplot as plt

        from dimreturn.analysis.figures import save

        if name not in self.chapter.figures:
            raise ValueError(f"figure {name!r} is not one that chapter '{self.chapter.name}' promises "
                             f"({', '.join(self.chapter.figures) or 'none'}): add it to dimreturn.book.CHAPTERS")
        save(fig, self.figures / name)
        _display(fig)
        plt.close(fig)
        self.shown.append(name)

    def finish(self):
        """Check that every promised figure was shown; Markdown saying where the files are."""
        missing = [f for f in self.chapter.figures if f not in self.shown]
        if missing:
            raise RuntimeError(f"chapter '{self.chapter.name}' promises figures it did not show: {missing}")
        took = time.time() - self.started
        text = (f"This page was executed in {took:.0f} s." if not self.chapter.figures else
                f"Figures of this page, as PNG and PDF: `{_shown_path(self.figures)}/` "
                f"({', '.join(f'`{f}`' for f in self.chapter.figures)}); executed in {took:.0f} s.")
        if WARNINGS:
            text += "\n\n**Warnings raised while this page ran:**\n\n" + "\n".join(
                f"- `{where}`: {message}" for message, where in WARNINGS.items())
        return _markdown(text)


def _shown_path(path: Path) -> str:
    try:
        return str(path.relative_to(root()))
    except ValueError:
        return str(path)


def _markdown(text: str):
    """Markdown that a notebook renders as the cell's result (``.data`` is the text)."""
    from IPython.display import Markdown

    return Markdown(text)


def _display(obj) -> None:
    from IPython.display import display

    display(obj)


def budget_summary(budget: str) -> str:
    """What a budget is, in words, from :data:`dimreturn.config.BUDGETS`."""
    spec = BUDGETS[budget]
    words = [f"{spec.seeds} seeds per run", f"{spec.eval_envs} evaluation episodes per checkpoint"]
    if spec.steps_cap:
        caps = sorted(set(spec.steps_cap.values()))
        words.append("env steps capped at " + (f"{caps[0]:,}" if len(caps) == 1 else "per env (see Budgets)"))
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
        if v is None:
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
    they cost on the machine of the cost table (:mod:`dimreturn.costs`): the estimated job-hours
    of all its runs and, with ``results``, how many are stored and the hours they took (compile
    and run, from their provenance). The last row counts each run once (grids share records)."""
    import pandas as pd

    from dimreturn import costs
    from dimreturn.grids import GRIDS
    from dimreturn.store import Store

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
    (:func:`dimreturn.grids.cut_cells`), per grid: the cells and their estimated job-hours on the
    machine of the cost table. Empty at budgets without a cut."""
    import pandas as pd

    from dimreturn import costs
    from dimreturn.grids import cut_cells
    from dimreturn.sweep import describe

    cut, rows = cut_cells(budget), []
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


def provenance_lines(provs: Sequence[Mapping[str, Any]], what: str = "Recorded") -> list[str]:
    """Markdown lines summing up provenance records: code versions, packages, machines, dates,
    timings. Values that differ across records are listed with their counts."""
    from collections import Counter

    from dimreturn.analysis.tidy import device_label

    def counted(values: Iterable[str]) -> str:
        c = Counter(values)
        if len(c) == 1:
            return next(iter(c))
        return "; ".join(f"{v} ({n} runs)" for v, n in c.most_common())

    def commit(p):
        git = p.get("git") or {}
        if not git.get("commit"):
            return "no git checkout"
        return f"`{git['commit'][:10]}`" + (" with uncommitted changes" if git.get("dirty") else "")

    def machine(p):
        return f"{device_label(p)}, host {p.get('host') or '?'}"

    def packages(p):
        pk = p.get("packages") or {}
        return ", ".join(f"{k} {v}" for k, v in pk.items() if v and k != "dimreturn")

    lines = [f"**Code:** dimreturn {counted((p.get('packages') or {}).get('dimreturn') or '?' for p in provs)} "
             f"at commit {counted(commit(p) for p in provs)}; Python {counted(p.get('python') or '?' for p in provs)}.",
             f"**Packages:** {counted(packages(p) for p in provs)}.",
             f"**Machine:** {counted(machine(p) for p in provs)}."]
    created = sorted(p.get("created") for p in provs if p.get("created"))
    if created:
        span = created[0][:16].replace("T", " ") + (
            "" if created[0][:16] == created[-1][:16] else f" to {created[-1][:16].replace('T', ' ')}")
        timing = ""
        if any("run_s" in p for p in provs):
            compile_s = sum(float(p.get("compile_s", 0)) for p in provs)
            run_s = sum(float(p.get("run_s", 0)) for p in provs)
            timing = f"; compile {_duration(compile_s)} and run {_duration(run_s)} in total"
        lines.append(f"**{what}:** {span} UTC{timing}.")
    return lines


def _duration(seconds: float) -> str:
    from dimreturn.analysis.tables import format_duration

    return format_duration(seconds)


#: Warnings raised while a page runs (message -> first location); :meth:`Page.finish` lists them.
WARNINGS: dict[str, str] = {}


def _collect_warning(message, category, filename, lineno, file=None, line=None) -> None:
    WARNINGS.setdefault(f"{category.__name__}: {message}", f"{Path(filename).name}:{lineno}")


def setup() -> None:
    """A notebook's first call: figures inline as PNG, quiet imports, readable tables, and
    warnings collected for the end of the page instead of printed on stderr mid-page."""
    import matplotlib
    import pandas as pd

    warnings.showwarning = _collect_warning
    warnings.filterwarnings("ignore", message="Brax System")
    warnings.filterwarnings("ignore", message="IProgress not found")  # tqdm.auto in a kernel without widgets
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.filterwarnings("ignore", category=FutureWarning)
    try:
        from IPython import get_ipython

        shell = get_ipython()
    except ImportError:
        shell = None
    if shell is not None:
        shell.run_line_magic("matplotlib", "inline")
        from matplotlib_inline.backend_inline import set_matplotlib_formats

        set_matplotlib_formats("png")
    matplotlib.rcParams["figure.dpi"] = 110
    pd.set_option("display.precision", 3)
    pd.set_option("display.max_columns", 40)
    pd.set_option("display.width", 160)
    with quiet_stdout():
        import dimreturn.analysis  # noqa: F401  (rliable, arch: slow first import)


# ----- the driver ------------------------------------------------------------------------------


def grid_configs(budget: str, chapters: Iterable[Chapter] = CHAPTERS) -> dict[str, list[Config]]:
    """The configs of each grid ``chapters`` use at ``budget``, grids in the order pages first run them."""
    from dimreturn.grids import get_grid

    return {name: get_grid(name).configs(budget) for name in dict.fromkeys(g for c in chapters for g in c.grids)}


def outlook(budget: str, results: Path, chapters: Iterable[Chapter] = CHAPTERS, *, jobs: int = 2,
            deadline: float | None = None, estimate=None, now: float | None = None) -> str:
    """What the book's grids need, printed before anything trains (all that ``--dry-run`` prints).

    Per grid of ``chapters``: its runs, how many are stored, what the missing ones take at
    ``jobs`` (:meth:`dimreturn.plan.Plan.summary`). Then the book's distinct runs (grids share
    records: each is counted once), planned in one pool as ``--train-only`` runs them -- with
    ``deadline`` (a ``time.time()``), what fits it -- and, without one, what the notebooks take
    training grid by grid, each run by the first page that needs it. The runs without an
    estimate and those left out for the deadline are named. ``estimate``: the cost table
    (default :func:`dimreturn.costs.estimate`)."""
    from dimreturn.plan import default_estimate, hours, plan_deadline
    from dimreturn.store import Store
    from dimreturn.sweep import describe

    store, estimate = Store(results), estimate or default_estimate
    now = time.time() if now is None else now
    stored: dict[str, bool] = {}
    distinct: dict[str, Config] = {}
    lines, page_by_page = [], 0.0
    for name, configs in grid_configs(budget, chapters).items():
        for c in configs:
            if c.key not in stored:  # each record checked once
                stored[c.key] = store.has(c)
        missing = [c for c in configs if not stored[c.key]]
        plan = plan_deadline(missing, estimate, jobs, now=now)
        lines.append(f"  {name}: {plan.summary(len(configs), len(configs) - len(missing))}")
        page_by_page += plan_deadline([c for c in missing if c.key not in distinct], estimate, jobs, now=now).wall_s
        distinct.update((c.key, c) for c in configs)
    missing = [c for c in distinct.values() if not stored[c.key]]
    pool = plan_deadline(missing, estimate, jobs, deadline, now)
    lines.append(f"  all grids in one pool (--train-only), each run counted once: "
                 f"{pool.summary(len(distinct), len(distinct) - len(missing))}")
    if deadline is None and pool.started:
        lines.append(f"    the notebooks, training grid by grid: {hours(page_by_page)} at --jobs {jobs}")
    unknown = "no estimate" if deadline is None else "no estimate, not started under the deadline"
    lines += [f"    {unknown}: {describe(c)}" for c in pool.unknown]
    lines += [f"    left out for the deadline: {describe(c)} (estimated {hours(pool.seconds[c.key])})"
              for c in pool.left_out]
    return "\n".join(lines)


def train_only(budget: str, results: Path, chapters: Iterable[Chapter] = CHAPTERS, **options):
    """Train every run the ``chapters`` lack in one pool (``--train-only``): with ``jobs=2`` both
    slots stay busy across grids, where the notebooks sweep grid by grid. ``options``: those of
    :func:`dimreturn.sweep.run_configs` (``deadline``, ``jobs``, ``executor``, ``estimate``,
    ``run_fn``, which runs under the book's per-key locks). Prints and returns the summary."""
    from dimreturn.sweep import run_configs

    configs = {c.key: c for configs in grid_configs(budget, chapters).values() for c in configs}
    options["run_fn"] = LockedRun(results, options.get("run_fn"))
    return run_configs("book", budget, list(configs.values()), results=results, **options)


def execute(chapter: Chapter, budget: str, results: Path, output: Path, *, executor: str = "local", jobs: int = 1,
            figures: Path | None = None, log_output: bool = False, failed_dir: Path | None = None) -> Path:
    """Execute one notebook with papermill into ``output/<name>.ipynb`` (written only on success;
    a failing notebook is kept in ``failed_dir``, and the error re-raised)."""
    import papermill

    output.mkdir(parents=True, exist_ok=True)
    final = output / f"{chapter.name}.ipynb"
    partial = output / f".{chapter.name}.{os.getpid()}.partial.ipynb"
    parameters = dict(budget=budget, results=str(results), executor=executor, jobs=jobs,
                      figures=str(figures or figures_dir(budget)))
    try:
        papermill.execute_notebook(str(chapter.source), str(partial), parameters=parameters, kernel_name="python3",
                                   cwd=str(root()), progress_bar=False, log_output=log_output,
                                   request_save_on_cell_execute=False, start_timeout=300,
                                   kernel_manager_class=_kernel_manager(log_dir(budget) / f"{chapter.name}.kernel.log"))
    except BaseException:
        if partial.exists():
            where = failed_dir or (root() / "_build" / "failed" / budget)
            where.mkdir(parents=True, exist_ok=True)
            os.replace(partial, where / f"{chapter.name}.ipynb")
        raise
    problems = output_problems(partial)
    errors = [p for p in problems if ": stderr: " not in p]
    if errors:
        where = failed_dir or (root() / "_build" / "failed" / budget)
        where.mkdir(parents=True, exist_ok=True)
        os.replace(partial, where / f"{chapter.name}.ipynb")
        raise RuntimeError(f"notebook {chapter.name} has outputs a book must not show: {'; '.join(errors)}")
    for p in problems:  # shown on the page; the book's test (smoke) requires there are none
        print(f"\n  note: notebooks/{chapter.name}.ipynb printed on stderr, {p}", end="", flush=True)
    os.replace(partial, final)
    return final


def _kernel_manager(log: Path | None = None):
    """A kernel manager class whose kernels write their own stderr -- the kernel's log: 'running
    over TCP without encryption' at every start, 'KeyboardInterrupt caught in kernel' at every
    shutdown (jupyter_client interrupts before it asks a kernel to stop) -- to ``log`` instead of
    the terminal of ``make book``."""
    from jupyter_client.manager import AsyncKernelManager

    class QuietKernelManager(AsyncKernelManager):
        async def _async_launch_kernel(self, kernel_cmd, **kw):
            if log is None:
                return await super()._async_launch_kernel(kernel_cmd, **kw)
            log.parent.mkdir(parents=True, exist_ok=True)
            with open(log, "ab") as stderr:  # the kernel process keeps its own descriptor
                return await super()._async_launch_kernel(kernel_cmd, **{**kw, "stderr": stderr})

    return QuietKernelManager


def output_problems(path: Path) -> list[str]:
    """What an executed notebook must not contain: error outputs, tracebacks, stderr streams."""
    import nbformat

    nb = nbformat.read(str(path), as_version=4)
    problems = []
    for i, cell in enumerate(nb.cells):
        for out in cell.get("outputs", []):
            if out.get("output_type") == "error":
                problems.append(f"cell {i}: error {out.get('ename')}: {out.get('evalue')}")
            elif out.get("output_type") == "stream" and out.get("name") == "stderr":
                problems.append(f"cell {i}: stderr: {out.get('text', '').strip()[:300]}")
            elif "Traceback (most recent call last)" in str(out.get("text", "")) + str(out.get("data", "")):
                problems.append(f"cell {i}: a traceback in its output")
    return problems


def toc_files(toc: Path | None = None) -> list[str]:
    """Every file of ``_toc.yml`` (without suffix), in order."""
    import yaml

    data = yaml.safe_load((toc or root() / "_toc.yml").read_text())
    files = [data["root"]]

    def walk(node):
        if isinstance(node, dict):
            if "file" in node:
                files.append(node["file"])
            for key in ("parts", "chapters", "sections"):
                for child in node.get(key, []) or []:
                    walk(child)
        elif isinstance(node, list):
            for child in node:
                walk(child)

    walk(data)
    return [re.sub(r"\.(md|ipynb)$", "", f) for f in files]


def stage(budget: str, executed: Path, where: Path | None = None) -> tuple[Path, list[str]]:
    """Lay out the book's sources for ``budget`` in ``where`` (default :func:`stage_dir`): the
    root's ``_config.yml`` (title marked with the budget) and ``_toc.yml``, ``book/``, and the
    executed notebooks as ``notebooks/``. Prose pages the TOC names but that do not exist yet are
    left out of the staged TOC (returned, so the caller can say so); a missing notebook raises."""
    import yaml

    src = root()
    where = where or stage_dir(budget)
    (where / "notebooks").mkdir(parents=True, exist_ok=True)
    config = yaml.safe_load((src / "_config.yml").read_text())
    config["title"] = f"{config.get('title', 'dimreturn')} [{budget}]"
    (where / "_config.yml").write_text(yaml.safe_dump(config, sort_keys=False, allow_unicode=True))
    if (where / "book").exists():
        shutil.rmtree(where / "book")
    shutil.copytree(src / "book", where / "book", ignore=shutil.ignore_patterns("_build", ".*"))
    left_out = []
    for file in toc_files():
        if file.startswith("notebooks/"):
            name = file.split("/", 1)[1]
            nb = executed / f"{name}.ipynb"
            if not nb.is_file():
                raise FileNotFoundError(f"the TOC names {file}, but no executed copy {nb} exists")
            if nb.resolve() != (where / "notebooks" / nb.name).resolve():
                shutil.copy2(nb, where / "notebooks" / nb.name)
        elif not any((src / f"{file}{ext}").is_file() for ext in (".md", ".ipynb")):
            left_out.append(file)
    toc = (src / "_toc.yml").read_text()
    if left_out:
        data = yaml.safe_load(toc)
        _drop_files(data, set(left_out))
        toc = yaml.safe_dump(data, sort_keys=False)
    (where / "_toc.yml").write_text(toc)
    return where, left_out


def _drop_files(node, gone: set[str]) -> None:
    if isinstance(node, dict):
        for key in ("parts", "chapters", "sections"):
            if key in node:
                node[key] = [c for c in node[key] if re.sub(r"\.(md|ipynb)$", "", c.get("file", "")) not in gone]
                for c in node[key]:
                    _drop_files(c, gone)


def build(source: Path, *, quiet: bool = True) -> Path:
    """``jupyter-book build`` of a staged source with execution off and every Sphinx warning an
    error (``-W --keep-going``: all warnings are listed, then the build fails). Returns the HTML
    index; raises with the build's log if it fails."""
    exe = Path(sys.executable).with_name("jupyter-book")
    cmd = [str(exe) if exe.exists() else "jupyter-book", "build", str(source), "--path-output", str(source),
           "--builder", "html", "-W", "--keep-going"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=str(source))
    log = done.stdout + done.stderr
    # jupyter-book exits 0 after some failures; a warning line in the log fails the build too.
    bad = [line for line in log.splitlines() if re.search(r"\b(WARNING|ERROR|CRITICAL)\b|Traceback", line)]
    if done.returncode != 0 or bad:
        raise RuntimeError(f"jupyter-book build failed (exit {done.returncode}):\n" + ("\n".join(bad) or log[-4000:]))
    if not quiet:
        print(log)
    index = source / "_build" / "html" / "index.html"
    if not index.is_file():
        raise RuntimeError(f"jupyter-book reported success but wrote no {index}:\n{log[-4000:]}")
    return index


def main(argv: Sequence[str] | None = None) -> int:
    from dimreturn.store import Store, StoreNotWritable
    from dimreturn.sweep import add_plan_options, plan_arguments

    parser = argparse.ArgumentParser(prog="python -m dimreturn.book", description=__doc__.splitlines()[0])
    parser.add_argument("--budget", choices=BUDGET_NAMES, default="quick", help="default: quick")
    parser.add_argument("--results", default="results", help="results store (default: results)")
    parser.add_argument("--executor", choices=("local", "submitit-local", "slurm"), default="local")
    add_plan_options(parser, 2, "runs at a time for missing records, each in its own process (default 2: "
                                "stepping a simulator uses about one core)")
    parser.add_argument("--train-only", action="store_true",
                        help="train every missing run of the book (of --only's notebooks) in one pool of --jobs "
                             "slots, longest first, and stop: no notebook is executed")
    parser.add_argument("--only", nargs="+", metavar="NOTEBOOK", choices=[c.name for c in CHAPTERS],
                        help="execute only these notebooks (the others must have executed copies already)")
    parser.add_argument("--no-build", action="store_true", help="execute the notebooks, do not render")
    parser.add_argument("--log-output", action="store_true", help="stream the notebooks' outputs here")
    args = parser.parse_args(argv)
    if args.hours is not None and not (args.train_only or args.dry_run):
        parser.error("argument --hours: allowed only with --train-only or --dry-run (the notebooks train "
                     "without a deadline)")
    if args.run_fn and not args.train_only:
        parser.error("argument --run-fn: allowed only with --train-only (the notebooks train with dimreturn.train.run)")
    now = time.time()
    try:
        planning = plan_arguments(args, now)
    except ValueError as error:
        parser.error(str(error))

    budget, results = args.budget, resolve(args.results)
    if not args.dry_run:
        try:
            Store(results).check_writable()  # before any notebook trains
        except StoreNotWritable as error:
            parser.error(f"argument --results: {error}")
    source = stage_dir(budget)
    executed = source / "notebooks"
    todo = [c for c in CHAPTERS if not args.only or c.name in args.only]
    print(f"dimreturn book at budget '{budget}' ({budget_summary(budget)}); results store {results}", flush=True)
    print(outlook(budget, results, todo, jobs=args.jobs, deadline=planning["deadline"],
                  estimate=planning["estimate"], now=now), flush=True)
    if args.dry_run:
        return 0
    if args.train_only:
        try:
            summary = train_only(budget, results, todo, executor=args.executor, jobs=args.jobs, **planning)
        except KeyboardInterrupt:
            print("interrupted; what finished is stored, the same command resumes", file=sys.stderr)
            return 130
        return 0 if summary.ok else 1
    started = time.time()
    for i, chapter in enumerate(todo, 1):
        t0 = time.time()
        print(f"[{i}/{len(todo)}] notebooks/{chapter.name}.ipynb ...", end=" ", flush=True)
        try:
            execute(chapter, budget, results, executed, executor=args.executor, jobs=args.jobs,
                    log_output=args.log_output)
        except Exception as error:
            print("FAILED", flush=True)
            print(f"\n{type(error).__name__}: {error}\n\nThe failed notebook is in "
                  f"{root() / '_build' / 'failed' / budget}; nothing was rendered.", file=sys.stderr)
            return 1
        print(f"{time.time() - t0:.0f} s", flush=True)
    if args.no_build:
        print(f"executed notebooks are in {executed} ({time.time() - started:.0f} s)")
        return 0
    t0 = time.time()
    try:
        staged, left_out = stage(budget, executed, source)
        for page in left_out:
            print(f"note: {page} is in _toc.yml but does not exist yet; left out of this build", flush=True)
        index = build(staged)
    except Exception as error:
        print(f"{type(error).__name__}: {error}", file=sys.stderr)
        return 1
    html = root() / "_build" / "html"  # the README's place for the book, whatever the budget
    if html.exists():
        shutil.rmtree(html)
    shutil.copytree(index.parent, html)
    print(f"rendered in {time.time() - t0:.0f} s; whole book {time.time() - started:.0f} s")
    print(f"The book ({budget}) is at {html / 'index.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
