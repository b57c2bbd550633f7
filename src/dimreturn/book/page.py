"""The notebook runtime: what every page of the book calls around its figures.

A notebook starts with :func:`setup`, then makes a :class:`Page` from its parameters: the page
runs and loads its grids (training what the results store lacks), states the budget and the
provenance of its numbers (read from the records, never typed), says what the grid drops at
this budget, and shows and saves figures. Nothing here imports the build driver
(:mod:`dimreturn.book.driver`: papermill, Jupyter Book), so a notebook opened in Jupyter needs
neither.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

from dimreturn.book.chapters import CHAPTER_BY_NAME, figures_dir, log_dir, resolve, root
from dimreturn.book.tables import budget_summary
from dimreturn.config import BUDGET_NAMES, Config
from dimreturn.campaign.grids import within


@contextlib.contextmanager
def quiet_stdout() -> Iterator[None]:
    """Swallow what imports print on stdout (``import brax.envs`` prints 'Failed to import warp')."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


class QuietRun:
    """A sweep ``run_fn``: the trainer (default :func:`dimreturn.campaign.sweep.train_run`) under
    :func:`quiet_stdout`, so that a run trained in a page's kernel prints nothing on the page.
    Picklable for the subprocess and cluster executors."""

    def __init__(self, run_fn=None):
        self.run_fn = run_fn

    def __call__(self, config: Config, progress: bool = True):
        from dimreturn.campaign.sweep import train_run

        with quiet_stdout():
            return (self.run_fn or train_run)(config, progress=progress)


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
        from dimreturn.campaign.store import Store

        if budget not in BUDGET_NAMES:
            raise ValueError(f"budget = {budget!r} is not allowed; allowed: {', '.join(BUDGET_NAMES)}")
        self.chapter = CHAPTER_BY_NAME[chapter]
        self.budget = budget
        self.results = resolve(results)
        self.store = Store(self.results)
        self.executor, self.jobs = executor, int(jobs)
        self.run_fn = run_fn  # the trainer (tests pass a fake); default dimreturn.rl.train.run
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
        from dimreturn.campaign.grids import get_grid
        from dimreturn.campaign.sweep import sweep

        grid = get_grid(grid_name)
        chosen = {**self.overrides_for(grid), **overrides}
        plan = grid.resolve(self.budget, **chosen)
        missing = [c for c in plan.configs if not self.store.has(c)]
        if missing:
            print(f"{grid.name}: {len(missing)} of {len(plan.configs)} runs are not stored yet; running them "
                  f"({self.executor}, {self.jobs} at a time)", flush=True)
            summary = sweep(grid, self.budget, results=self.results, executor=self.executor, jobs=self.jobs,
                            run_fn=QuietRun(self.run_fn), progress=False, verbose=False, **chosen)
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
        from dimreturn.campaign.grids import get_grid

        grid = get_grid(grid_name)
        return grid.resolve(self.budget, **self.overrides_for(grid)).configs[0]

    # ----- what the page states --------------------------------------------------------------
    def header(self, live: str | None = None):
        """Markdown at the top of a page (a cell's last expression): the budget, the provenance of
        its numbers (from the records it read, or -- ``live`` -- from this execution for numbers
        computed on the page), and what the budget drops."""
        from dimreturn.campaign import provenance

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
                             f"({', '.join(self.chapter.figures) or 'none'}): "
                             f"add it to dimreturn.book.chapters.CHAPTERS")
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
