"""The build driver: every notebook executed with papermill at a budget, then rendered by Jupyter Book.

``make book BUDGET=quick`` runs ``python -m dimreturn.book --budget quick --results results``
(the same as ``dimreturn book``; the options are parsed in :mod:`dimreturn.cli`), which calls
:func:`make_book`:

0. it prints the device the runs use and, at the paper budget, what the missing runs cost on it
   (the ``preamble`` :func:`dimreturn.cli.device_and_cost` gives), then, per grid, the runs stored and missing and the estimated hours of the missing ones
   at ``--jobs`` (:func:`outlook`; ``--dry-run`` prints only that). ``--train-only`` then trains
   every missing run of the book in one pool, longest first, within ``--hours`` if given, and
   executes no notebook (:func:`train_only`); the notebooks themselves train without a deadline.
1. each notebook of :data:`~dimreturn.book.chapters.CHAPTERS` (``notebooks/<name>.ipynb``, in
   the order of ``_toc.yml``) is executed by papermill with the parameters ``budget``,
   ``results``, ``executor``, ``jobs`` and ``figures`` into an executed copy (:func:`execute`);
   the source notebooks are never written. A notebook runs what its grids lack in the results
   store (:class:`dimreturn.book.page.Page`) and reads the rest, so a second build computes
   nothing. A cell that raises stops everything: no failed notebook is ever rendered (its copy
   goes to ``_build/failed/<budget>/`` for inspection).
2. the book is staged in ``_build/book/<budget>/`` -- ``_config.yml`` and ``_toc.yml`` of the
   repository root, the prose pages of ``book/`` and the executed notebooks in ``notebooks/`` --
   (:func:`stage`) and built by ``jupyter-book build`` with execution off and warnings as errors,
   into ``_build/book/<budget>/_build/html`` (:func:`build`), and copied to ``_build/html`` (the
   last budget built).

Figures are written as PNG and PDF to ``_build/figures/<budget>/`` as well.

SIGINT (Ctrl-C) or SIGTERM stops the notebook's kernel and the sweep workers it started
(:func:`_interrupts_stop`) before the command exits, with status 130 or 143 and one line.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterable, Iterator, Sequence

from dimreturn.book.chapters import CHAPTERS, Chapter, failed_notebooks_dir, figures_dir, log_dir, root, stage_dir
from dimreturn.book.page import QuietRun
from dimreturn.book.tables import budget_summary
from dimreturn.config import Config


def grid_configs(budget: str, chapters: Iterable[Chapter] = CHAPTERS) -> dict[str, list[Config]]:
    """The configs of each grid ``chapters`` use at ``budget``, grids in the order pages first run them."""
    from dimreturn.campaign.grids import get_grid

    return {name: get_grid(name).configs(budget) for name in dict.fromkeys(g for c in chapters for g in c.grids)}


def outlook(budget: str, results: Path, chapters: Iterable[Chapter] = CHAPTERS, *, jobs: int = 2,
            deadline: float | None = None, estimate=None, now: float | None = None, read_only: bool = False) -> str:
    """What the book's grids need, printed before anything trains (all that ``--dry-run`` prints).

    Per grid of ``chapters``: its runs, how many are stored, what the missing ones take at
    ``jobs`` (:meth:`dimreturn.campaign.plan.Plan.summary`). Then the book's distinct runs (grids share
    records: each is counted once), planned in one pool as ``--train-only`` runs them -- with
    ``deadline`` (a ``time.time()``), what fits it -- and, without one, what the notebooks take
    training grid by grid, each run by the first page that needs it. The runs without an
    estimate and those left out for the deadline are named. ``estimate``: the cost table
    (default :func:`dimreturn.campaign.costs.estimate`). ``read_only`` (``--dry-run``): an invalid record
    is reported and counted missing but not moved aside (:class:`~dimreturn.campaign.store.Store`)."""
    from dimreturn.campaign.costs import default_estimate
    from dimreturn.campaign.plan import hours, plan_deadline
    from dimreturn.campaign.store import Store
    from dimreturn.config import describe

    store, estimate = Store(results, read_only=read_only), estimate or default_estimate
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
    :func:`dimreturn.campaign.sweep.run_configs` (``deadline``, ``jobs``, ``executor``, ``estimate``,
    ``run_fn``, which runs as a page runs it: :class:`~dimreturn.book.page.QuietRun`). Prints
    and returns the summary."""
    from dimreturn.campaign.sweep import run_configs

    configs = {c.key: c for configs in grid_configs(budget, chapters).values() for c in configs}
    options["run_fn"] = QuietRun(options.get("run_fn"))
    return run_configs("book", budget, list(configs.values()), results=results, **options)


def execute(chapter: Chapter, budget: str, results: Path, output: Path, *, executor: str = "local", jobs: int = 1,
            figures: Path | None = None, log_output: bool = False, failed_dir: Path | None = None) -> Path:
    """Execute one notebook with papermill into ``output/<name>.ipynb`` (written only on success;
    a failing notebook is kept in ``failed_dir``, default :func:`~dimreturn.book.chapters.failed_notebooks_dir`,
    and the error re-raised)."""
    import papermill

    output.mkdir(parents=True, exist_ok=True)
    final = output / f"{chapter.name}.ipynb"
    partial = output / f".{chapter.name}.{os.getpid()}.partial.ipynb"
    parameters = dict(budget=budget, results=str(results), executor=executor, jobs=jobs,
                      figures=str(figures or figures_dir(budget)))

    def keep_failed() -> None:
        where = failed_dir or failed_notebooks_dir(budget)
        where.mkdir(parents=True, exist_ok=True)
        os.replace(partial, where / f"{chapter.name}.ipynb")

    kernels: list = []  # the kernel papermill starts, for stopping it with its workers on SIGINT/SIGTERM
    try:
        with _interrupts_stop(kernels):
            papermill.execute_notebook(str(chapter.source), str(partial), parameters=parameters,
                                       kernel_name="python3", cwd=str(root()), progress_bar=False,
                                       log_output=log_output, request_save_on_cell_execute=False, start_timeout=300,
                                       kernel_manager_class=_kernel_manager(
                                           log_dir(budget) / f"{chapter.name}.kernel.log", kernels))
    except BaseException:
        if partial.exists():
            keep_failed()
        raise
    problems = output_problems(partial)
    errors = [p for p in problems if ": stderr: " not in p]
    if errors:
        keep_failed()
        raise RuntimeError(f"notebook {chapter.name} has outputs a book must not show: {'; '.join(errors)}")
    for p in problems:  # shown on the page; the book's test (smoke) requires there are none
        print(f"\n  note: notebooks/{chapter.name}.ipynb printed on stderr, {p}", end="", flush=True)
    os.replace(partial, final)
    return final


def _kernel_manager(log: Path | None = None, started: list | None = None):
    """A kernel manager class whose kernels write their own stderr -- the kernel's log: 'running
    over TCP without encryption' at every start, 'KeyboardInterrupt caught in kernel' at every
    shutdown (jupyter_client interrupts before it asks a kernel to stop) -- to ``log`` instead of
    the terminal of ``make book``; each kernel it starts is appended to ``started`` (a
    ``psutil.Process``, for :func:`_interrupts_stop`)."""
    import psutil
    from jupyter_client.manager import AsyncKernelManager

    class QuietKernelManager(AsyncKernelManager):
        async def _async_launch_kernel(self, kernel_cmd, **kw):
            if log is None:
                info = await super()._async_launch_kernel(kernel_cmd, **kw)
            else:
                log.parent.mkdir(parents=True, exist_ok=True)
                with open(log, "ab") as stderr:  # the kernel process keeps its own descriptor
                    info = await super()._async_launch_kernel(kernel_cmd, **{**kw, "stderr": stderr})
            if started is not None and getattr(self.provisioner, "pid", None):
                started.append(psutil.Process(self.provisioner.pid))
            return info

    return QuietKernelManager


#: How long an interrupted kernel and its workers have to exit on SIGTERM before they are killed.
KERNEL_STOP_GRACE_S = 10.0


@contextlib.contextmanager
def _interrupts_stop(kernels: list) -> Iterator[None]:
    """Within: SIGINT and SIGTERM stop the ``kernels`` (``psutil.Process``) and everything they
    started, then raise :class:`~dimreturn.campaign.processes.Interrupted`, which leaves only once all of it
    has exited: no sweep worker outlives the build to store a record nobody waits for.

    jupyter_client starts each kernel in a session of its own, so a kernel's process group holds
    the kernel, its sweep's spawned workers and multiprocessing's resource tracker, and Ctrl-C
    in the terminal reaches none of them. Each group gets SIGTERM (a worker's default action:
    exit at once, a record it had not renamed into place is never stored); what is left after
    :data:`KERNEL_STOP_GRACE_S` gets SIGKILL, as do descendants that left the group."""
    import psutil

    from dimreturn.campaign.processes import signals_raise

    stopping: list[psutil.Process] = []

    def stop(signum: int) -> None:
        # What papermill was waiting for is abandoned, and would be logged below the one line the
        # interrupted command prints: nbclient's 'Kernel died while waiting for execute reply'
        # as its cleanup runs the event loop again, asyncio's 'Task exception was never
        # retrieved' and the cell's traceback at exit.
        for name in ("asyncio", "papermill", "traitlets"):
            logging.getLogger(name).disabled = True
        for kernel in kernels:
            with contextlib.suppress(psutil.Error):
                stopping.extend([kernel, *kernel.children(recursive=True)])
                os.killpg(os.getpgid(kernel.pid), signal.SIGTERM)
        for process in stopping:
            with contextlib.suppress(psutil.Error):
                process.terminate()

    try:
        with signals_raise(signal.SIGINT, signal.SIGTERM, before=stop):
            yield
    except KeyboardInterrupt:
        # A second Ctrl-C must not cut this short: the wait is bounded, and ends in SIGKILL.
        previous = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            for process in _still_running(stopping, KERNEL_STOP_GRACE_S):
                with contextlib.suppress(psutil.Error):
                    process.kill()
            _still_running(stopping, KERNEL_STOP_GRACE_S)
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
        raise


def _still_running(processes, timeout: float) -> list:
    """The ``psutil.Process`` es that have not exited within ``timeout`` seconds (a zombie has:
    it only waits to be reaped, by init if its parent is gone)."""
    import psutil

    def running(process) -> bool:
        try:
            return process.status() != psutil.STATUS_ZOMBIE
        except psutil.Error:  # gone (psutil also tells a reused pid from the process)
            return False

    deadline = time.monotonic() + timeout
    while (alive := [p for p in processes if running(p)]) and time.monotonic() < deadline:
        time.sleep(0.1)
    return alive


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


#: What :func:`make_book` does after printing the outlook, as the command's options name it.
MODES = ("dry-run", "train-only", "no-build", "build")


def make_book(budget: str, results: Path, chapters: Sequence[Chapter] = CHAPTERS, *, mode: str = "build",
              executor: str = "local", jobs: int = 2, log_output: bool = False, deadline: float | None = None,
              estimate=None, run_fn=None, now: float | None = None, preamble: Sequence[str] = ()) -> int:
    """``dimreturn book``, its options checked (:mod:`dimreturn.cli`): print the :func:`outlook`
    of ``chapters``, then by ``mode`` stop (``dry-run``), train what they lack in one pool
    (``train-only``, with ``deadline``, ``estimate`` and ``run_fn`` as in :func:`train_only`),
    execute their notebooks (``no-build``), or execute them and render the book (``build``).
    Returns the command's exit status: 0, 1 if a run, a notebook or the build failed, 130 if
    interrupted by SIGINT (Ctrl-C), 143 by SIGTERM -- each after stopping the kernel and the
    runs it had started (:func:`_interrupts_stop`), with one line on stderr. ``preamble``: lines
    printed below the header (the device and the cost, :func:`dimreturn.cli.device_and_cost`)."""
    from dimreturn.campaign.processes import signals_raise

    if mode not in MODES:
        raise ValueError(f"mode {mode!r} is not allowed; allowed: {', '.join(MODES)}")
    try:
        with signals_raise(signal.SIGINT, signal.SIGTERM):  # the jupyter-book subprocess is stopped too
            return _make_book(budget, results, chapters, mode, executor, jobs, log_output, deadline, estimate,
                              run_fn, now, preamble)
    except KeyboardInterrupt as interrupt:
        print(INTERRUPTED, file=sys.stderr)
        return getattr(interrupt, "status", 130)


#: The line an interrupted ``dimreturn book`` prints.
INTERRUPTED = "interrupted; what finished is stored, the same command resumes"


def _make_book(budget, results, chapters, mode, executor, jobs, log_output, deadline, estimate, run_fn, now,
               preamble=()) -> int:
    now = time.time() if now is None else now
    print(f"dimreturn book at budget '{budget}' ({budget_summary(budget)}); results store {results}", flush=True)
    for line in preamble:
        print(line, flush=True)
    print(outlook(budget, results, chapters, jobs=jobs, deadline=deadline, estimate=estimate, now=now,
                  read_only=mode == "dry-run"), flush=True)
    if mode == "dry-run":
        return 0
    if mode == "train-only":
        summary = train_only(budget, results, chapters, executor=executor, jobs=jobs, deadline=deadline,
                             estimate=estimate, run_fn=run_fn)
        return 0 if summary.ok else 1
    source = stage_dir(budget)
    executed = source / "notebooks"
    started = time.time()
    for i, chapter in enumerate(chapters, 1):
        t0 = time.time()
        print(f"[{i}/{len(chapters)}] notebooks/{chapter.name}.ipynb ...", end=" ", flush=True)
        try:
            execute(chapter, budget, results, executed, executor=executor, jobs=jobs, log_output=log_output)
        except Exception as error:
            print("FAILED", flush=True)
            print(f"\n{type(error).__name__}: {error}\n\nThe failed notebook is in "
                  f"{failed_notebooks_dir(budget)}; nothing was rendered.", file=sys.stderr)
            return 1
        print(f"{time.time() - t0:.0f} s", flush=True)
    if mode == "no-build":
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
