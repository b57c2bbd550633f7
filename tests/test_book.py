"""The book at the smoke budget: every notebook executes, the built HTML has every figure the
chapters promise and no error output, and every page loads in a headless Chromium.

The notebooks share one results store for the whole session, across pytest-xdist workers, so a
config two pages need is trained once (the store's per-key lock makes the second page wait for
the record and read it). ``xdist_group`` keeps each half of the book on one worker, ordered so
that the grids one half reuses are trained by the other half first; run with
``-n 3 --dist loadgroup`` (``make test``: the third worker takes unit tests). Without xdist
everything runs in order.
"""

from __future__ import annotations

import contextlib
import fcntl
import html
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from html.parser import HTMLParser
from pathlib import Path

import nbformat
import pytest

from dimreturn import book
from dimreturn.book import driver

BUDGET = "smoke"

#: Two halves of about equal training work at smoke: (notebook, xdist group), in execution order.
#: Half "a" starts on sac_main, half "b" on dqn_main; where both need a grid (sac_main for
#: diminishing_returns and discount, ddpg_main for gradients and target_variance) they split its
#: runs, each training what the other is not (dimreturn.campaign.plan.Queue); "a" adds the Q3 run, "b"
#: the particle runs.
ORDER = [("diminishing_returns", "a"), ("budgets", "b"), ("preliminaries", "b"), ("gradients", "a"),
         ("discrete", "b"), ("target_distributions", "a"), ("discount", "b"), ("model_error", "a"),
         ("target_variance", "b"), ("appendix", "b")]
BUILD_GROUP = "a"


def test_order_covers_every_chapter():
    assert sorted(n for n, _ in ORDER) == sorted(c.name for c in book.CHAPTERS)


def test_toc_lists_every_chapter_and_only_existing_notebooks():
    files = driver.toc_files()
    notebooks = [f.split("/", 1)[1] for f in files if f.startswith("notebooks/")]
    assert notebooks == [c.name for c in book.CHAPTERS]
    for c in book.CHAPTERS:
        nb = nbformat.read(str(c.source), as_version=4)
        tagged = [cell for cell in nb.cells if "parameters" in cell.get("metadata", {}).get("tags", [])]
        assert len(tagged) == 1, f"{c.name}: one cell tagged 'parameters'"
        for name in ("budget", "results", "executor", "jobs", "figures", "envs", "horizons", "seeds"):
            assert re.search(rf"^{name} = ", tagged[0].source, re.M), f"{c.name}: parameter {name}"
        assert not any(cell.get("outputs") for cell in nb.cells), f"{c.name}: source notebooks carry no outputs"


# ----- the pieces, without training anything ------------------------------------------------------


def test_no_paragraph_of_prose_is_written_in_two_notebooks():
    """Text several pages share lives once, in dimreturn.book.prose; a notebook's markdown cells
    hold only their own (a paragraph of three lines or more, compared whitespace-blind)."""
    seen: dict[str, str] = {}
    for path in sorted((book.root() / "notebooks").glob("*.ipynb")):
        for cell in nbformat.read(path, as_version=4).cells:
            if cell.cell_type != "markdown":
                continue
            for para in cell.source.split("\n\n"):
                if para.count("\n") < 2:
                    continue
                text = " ".join(para.split())
                assert seen.setdefault(text, path.name) == path.name, (path.name, seen[text], text[:80])


def test_the_probes_prose_reads_when_they_measure_from_the_budgets_config():
    from dimreturn.config import Probes

    for budget in ("smoke", "quick", "paper"):
        every, text = Probes.for_budget(budget).every, book.prose.probes(budget)
        assert f"At the {budget} budget" in text
        assert (f"every {book.prose._ordinal(every)} checkpoint of a plain run and at its last" in text
                if every > 1 else "every checkpoint of a plain run" in text)
    assert [book.prose._ordinal(i) for i in (1, 2, 3, 4, 5, 11, 12, 13, 21, 22, 23)] == \
        ["1st", "2nd", "3rd", "4th", "5th", "11th", "12th", "13th", "21st", "22nd", "23rd"]


@pytest.mark.parametrize("agent", ["sac", "ddpg", "dqn"])
def test_shared_prose_names_the_agents_baseline_and_refuses_what_it_lacks(agent):
    assert f"the {agent.upper()} baseline's best IQM" in " ".join(book.prose.beyond("profiles", agent).split())
    assert ("MinAtar" in book.prose.beyond("cost", agent)) == (agent == "dqn")
    with pytest.raises(ValueError, match="allowed: intro, improvement, profiles, cost, saturation"):
        book.prose.beyond("ablation", agent)
    with pytest.raises(ValueError, match="allowed: sac, ddpg, dqn"):
        book.prose.beyond("intro", "ppo")


def test_page_runs_what_is_missing_and_reads_the_rest(tmp_path):
    from sweep_fakes import FakeRun

    fake = FakeRun(str(tmp_path / "marks"))
    page = book.Page("diminishing_returns", budget=BUDGET, results=tmp_path / "results", run_fn=fake,
                     figures=tmp_path / "figures")
    curves = page.runs("sac_main")
    configs = page.grid_configs["sac_main"]
    assert set(curves["key"]) == {c.key for c in configs} and page.computed == len(configs)
    again = book.Page("diminishing_returns", budget=BUDGET, results=tmp_path / "results", run_fn=fake)
    again.runs("sac_main")
    assert again.computed == 0 and len(list((tmp_path / "marks").glob("*.start"))) == len(configs)
    text = again.header().data
    assert "Budget: `smoke`" in text and "none trained while this page ran" in text
    assert "sac_main at smoke: 2 seeds per run (the paper has 9)" in text  # Grid.dropped, verbatim


def test_page_narrows_overrides_to_each_grid_and_refuses_unpromised_figures(tmp_path):
    from sweep_fakes import quick_run

    page = book.Page("discount", budget=BUDGET, results=tmp_path, run_fn=quick_run,
                     envs=["inverted_pendulum", "hopper"], horizons=[0, 3, 7])
    assert page.overrides_for(__import__("dimreturn.campaign.grids").campaign.grids.GRIDS["discount"]) == dict(
        envs=["inverted_pendulum"], horizons=[0, 3], seeds=None)
    with pytest.raises(ValueError, match="promises"):
        page.show(None, "not_a_figure")
    with pytest.raises(RuntimeError, match="did not show"):
        page.finish()


def test_a_failed_run_stops_the_page(tmp_path):
    from sweep_fakes import FakeRun

    page = book.Page("discount", budget=BUDGET, results=tmp_path, run_fn=FakeRun(str(tmp_path / "m"), fail_horizons=(3,)))
    with pytest.raises(book.RunsFailed, match="FAILED"):
        page.runs("discount")


def test_a_record_trained_from_a_page_is_written_once(tmp_path, monkeypatch):
    from sweep_fakes import FakeRun

    from dimreturn.campaign.store import Store

    saved, save = [], Store.save

    def counted(self, result, provenance=None):
        saved.append(result.config.key)
        return save(self, result, provenance)

    monkeypatch.setattr(Store, "save", counted)
    page = book.Page("discount", budget=BUDGET, results=tmp_path / "r", run_fn=FakeRun(str(tmp_path / "m")))
    page.runs("discount")
    keys = sorted(c.key for c in page.grid_configs["discount"])
    assert sorted(saved) == keys and page.computed == len(keys)
    store = Store(tmp_path / "r")
    assert all("load_before" in store.provenance(c) for c in page.grid_configs["discount"])  # run_and_store's write
    assert list((tmp_path / "r" / ".tmp").iterdir()) == []  # no staged copy left behind


def test_the_notebook_api_does_not_import_the_build_driver():
    import sys

    code = ("import sys; from dimreturn import book; book.Page, book.setup, book.budget_table; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('papermill', 'jupyter_book', 'nbformat', "
            "'jupyter_client') or m == 'dimreturn.book.driver'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_target_table_from_the_records_wide_columns():
    import numpy as np
    import pandas as pd

    from dimreturn.analysis.tidy import target_horizons, target_summary, target_table

    rows = []
    for seed in (0, 1):
        for i, step in enumerate((100, 200, 300)):
            row = dict(env="inverted_pendulum", seed=seed, step=step, eval_return=10.0 * i + seed,
                       mc_return_mean=5.0, mc_return_var=1.0)
            for h in (0, 1, 3):
                row.update({f"wasserstein_h{h}": 3.0 - h + seed, f"target_mean_h{h}": float(i),
                            f"target_var_h{h}": 0.1 * h})
            rows.append(row)
    curves = pd.DataFrame(rows)
    assert target_horizons(curves) == [0, 1, 3]
    t = target_table(curves)
    assert len(t) == 3 * 3 and set(t["seed"]) == {0}
    assert list(t.loc[t["horizon"] == 3, "wasserstein"]) == [0.0, 0.0, 0.0]
    assert list(t.loc[t["horizon"] == 1, "return"]) == [0.0, 10.0, 20.0]
    assert np.array_equal(t.loc[t["horizon"] == 1, "checkpoint"], [0, 1, 2])
    summary = target_summary(t)  # over the checkpoints of seed 0: target means 0, 1, 2
    assert summary.loc[("inverted_pendulum", 1), "target_mean"] == 1.0
    assert summary.loc[("inverted_pendulum", 3), "target_var"] == pytest.approx(0.3)
    assert summary.loc[("inverted_pendulum", 0), "wasserstein"] == 3.0


def test_narrative_names_the_best_horizon_of_each_method():
    from dimreturn.analysis import aggregate as ag, narrative, synthetic

    table = synthetic.learning_curves(envs=("inverted_pendulum",), seeds=3, num_evals=8, horizons=(0, 1, 3))
    stats = ag.final_performance(table)
    text = narrative.final_performance(stats)
    for method, d in stats[stats["horizon"] > 0].groupby("method"):
        best = int(d.loc[d["estimate"].idxmax(), "horizon"])
        label = __import__("dimreturn.analysis.figures").analysis.figures.method_label(method, agent=False)
        assert f"**{label}**: best at H={best} with" in text


def test_narrative_states_the_particles_of_the_runs_or_that_there_are_none():
    import pandas as pd

    from dimreturn.analysis import narrative

    runs = pd.DataFrame({"method": ["sac", "sac-ce-oracle", "sac-ce-oracle", "sac-ae-oracle"],
                         "horizon": [0, 1, 5, 3], "particles": [1, 5, 5, 10]})
    assert narrative.particle_counts(runs) == ("5 particles per target for CE (oracle) at H = 1, 5; "
                                               "10 particles per target for AE (oracle) at H = 3.")
    assert "no runs with more than one particle" in narrative.particle_counts(runs[runs["horizon"] == 0])


def test_a_dry_run_of_the_book_reports_a_corrupt_record_and_moves_nothing(tmp_path, capsys):
    from sweep_fakes import fake_result

    from dimreturn.cli import main
    from dimreturn.campaign.store import CorruptRecordWarning, Store

    store = tmp_path / "results"
    config = driver.grid_configs("quick")["sac_main"][0]
    Store(store).save(fake_result(config))
    metrics = store / config.key / "metrics.parquet"
    metrics.write_bytes(metrics.read_bytes()[:100])
    before = {p: p.read_bytes() if p.is_file() else None for p in sorted(store.rglob("*"))}
    with pytest.warns(CorruptRecordWarning, match=f"{config.key} is invalid.*left in place"):
        assert main(["book", "--budget", "quick", "--dry-run", "--results", str(store)]) == 0
    runs = len(driver.grid_configs("quick")["sac_main"])
    assert f"  sac_main: {runs} runs, 0 stored, {runs} missing" in capsys.readouterr().out  # counted missing
    assert {p: p.read_bytes() if p.is_file() else None for p in sorted(store.rglob("*"))} == before


@pytest.mark.parametrize("budget", ["smoke", "quick"])
def test_the_dry_run_header_states_the_steps_each_env_runs(tmp_path, capsys, budget):
    from dimreturn.cli import main
    from dimreturn.config import DISCRETE_ENVS, ENVS, Config

    assert main(["book", "--budget", budget, "--dry-run", "--results", str(tmp_path / "r")]) == 0
    header = capsys.readouterr().out.splitlines()[0]
    caps = re.search(r"env steps capped at (.*?)(, \d+ checkpoints per run|\); results store)", header).group(1)
    stated = {}
    if re.fullmatch(r"[\d,]+", caps):  # one cap for every env
        stated = {env: int(caps.replace(",", "")) for env in ENVS}
    for count, envs in re.findall(r"([\d,]+) \(([^)]*)\)", caps):
        stated.update({env: int(count.replace(",", "")) for env in envs.split(", ")})
    for env, count in re.findall(r"; (\w+) the paper's ([\d,]+)", caps):
        stated[env] = int(count.replace(",", ""))
    runs = {env: Config(env=env, agent="dqn" if env in DISCRETE_ENVS else "sac", budget=budget).total_steps
            for env in ENVS}
    assert stated == runs, header


def test_stage_leaves_out_missing_prose_pages_but_never_a_notebook(tmp_path):
    executed_dir = tmp_path / "executed"
    executed_dir.mkdir()
    for c in book.CHAPTERS:
        shutil.copy2(c.source, executed_dir / f"{c.name}.ipynb")
    source, left_out = driver.stage(BUDGET, executed_dir, tmp_path / "source")
    expected = [f for f in driver.toc_files() if not f.startswith("notebooks/")
                and not (book.root() / f"{f}.md").is_file()]
    assert left_out == expected
    assert set(driver.toc_files(source / "_toc.yml")) == set(driver.toc_files()) - set(left_out)
    assert "[smoke]" in (source / "_config.yml").read_text()
    (executed_dir / "discount.ipynb").unlink()
    with pytest.raises(FileNotFoundError, match="discount"):
        driver.stage(BUDGET, executed_dir, tmp_path / "again")


# ----- an interrupted build ----------------------------------------------------------------------

INTERRUPTED_LINE = "interrupted; what finished is stored, the same command resumes"


def book_root(where: Path) -> Path:
    """A repository root for a build of its own: the sources linked, ``_build`` its own."""
    where.mkdir()
    for name in ("_toc.yml", "_config.yml", "notebooks", "book"):
        (where / name).symlink_to(book.root() / name)
    return where


def records(store: Path) -> dict[str, bytes]:
    """key -> provenance.json of each record directory in ``store``."""
    return {p.parent.name: p.read_bytes() for p in store.glob("*/provenance.json")}


@pytest.mark.book
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_an_interrupted_book_stops_its_kernel_and_workers_and_says_so_in_one_line(tmp_path, signum):
    # The first page trains sac_main in two spawned workers of its kernel; once both exist the
    # driver alone gets the signal (as `kill PID` sends it; Ctrl-C reaches the driver and not the
    # kernel, which jupyter_client starts in a session of its own).
    import psutil

    if signal.getsignal(signum) is signal.SIG_IGN:
        pytest.skip(f"{signum.name} is ignored here, so in the build too")
    root, store = book_root(tmp_path / "repo"), tmp_path / "store"
    cmd = [sys.executable, "-m", "dimreturn.book", "--budget", BUDGET, "--only", "diminishing_returns",
           "--results", str(store)]
    driver_process = subprocess.Popen(cmd, cwd=root, start_new_session=True, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True)
    seen: dict[int, psutil.Process] = {}

    def descendants() -> list[psutil.Process]:
        with contextlib.suppress(psutil.NoSuchProcess):
            for process in psutil.Process(driver_process.pid).children(recursive=True):
                seen.setdefault(process.pid, process)
        return list(seen.values())

    def workers() -> int:
        count = 0
        for process in descendants():
            with contextlib.suppress(psutil.Error):
                count += "multiprocessing.spawn" in " ".join(process.cmdline())
        return count

    try:
        deadline = time.monotonic() + 300  # a loaded 2-core machine starts a kernel and two workers slowly
        while workers() < 2:
            assert driver_process.poll() is None, f"the build exited early:\n{driver_process.stdout.read()}"
            assert time.monotonic() < deadline, "no two sweep workers within 300 s"
            time.sleep(0.2)
        time.sleep(3)  # the workers are importing JAX or training
        stored = records(store)
        os.kill(driver_process.pid, signum)
        output, _ = driver_process.communicate(timeout=120)
        assert driver_process.returncode == 128 + signum, output
        lines = output.splitlines()
        assert lines[-1] == f"[1/1] notebooks/diminishing_returns.ipynb ... {INTERRUPTED_LINE}", output
        assert "Traceback" not in output, output
        left = []
        for process in descendants():  # all of them: the kernel, both workers, the resource tracker
            with contextlib.suppress(psutil.NoSuchProcess):
                if process.status() != psutil.STATUS_ZOMBIE:
                    left.append(" ".join(process.cmdline())[:100])
        assert left == [], f"left running after the build exited: {left}"
        assert records(store) == stored  # nothing stored after the signal, nothing rewritten
    finally:  # a failing test must not leave its processes running
        for process in descendants():
            with contextlib.suppress(psutil.Error):
                process.kill()
        if driver_process.poll() is None:
            driver_process.kill()
        driver_process.wait()


# ----- the shared session state -------------------------------------------------------------------


@pytest.fixture(scope="session")
def shared(tmp_path_factory, worker_id) -> Path:
    """One directory for the whole session, whatever the xdist worker."""
    base = tmp_path_factory.getbasetemp()
    if worker_id != "master":
        base = base.parent
    where = base / f"book-{BUDGET}"
    where.mkdir(exist_ok=True)
    return where


@contextlib.contextmanager
def _lock(path: Path):
    with open(path, "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def executed(shared: Path, name: str) -> Path:
    """The executed copy of a notebook, executing it first if no one has (under a lock, so the
    notebook runs once per session whichever test asks first)."""
    chapter = book.CHAPTER_BY_NAME[name]
    out = shared / "source" / "notebooks"
    path, error = out / f"{name}.ipynb", shared / f"{name}.error"
    with _lock(shared / f".{name}.lock"):
        if path.exists():
            return path
        if error.exists():
            pytest.fail(f"notebook {name} failed earlier in this session:\n{error.read_text()}")
        try:
            driver.execute(chapter, BUDGET, shared / "results", out, figures=shared / "figures",
                           failed_dir=shared / "failed")
        except Exception as exc:
            error.write_text(f"{type(exc).__name__}: {exc}")
            raise
    return path


@pytest.mark.book
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.xdist_group(g)) for n, g in ORDER])
def test_notebook_executes_at_smoke(shared, name):
    chapter = book.CHAPTER_BY_NAME[name]
    path = executed(shared, name)
    assert driver.output_problems(path) == []
    nb = nbformat.read(str(path), as_version=4)
    pngs = [o for c in nb.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(pngs) >= len(chapter.figures)
    for figure in chapter.figures:
        for ext in ("png", "pdf"):
            file = shared / "figures" / f"{figure}.{ext}"
            assert file.is_file() and file.stat().st_size > 0, f"{name}: {file} missing or empty"
    text = "\n".join(str(o.get("data", {}).get("text/markdown", "")) for c in nb.cells for o in c.get("outputs", []))
    assert f"**Budget: `{BUDGET}`**" in text, f"{name}: the page states its budget"
    assert "**Code:**" in text and "**Machine:**" in text, f"{name}: the page states its provenance"


# ----- the built book --------------------------------------------------------------------------


class _Page(HTMLParser):
    """The images and the output containers of a rendered page."""

    def __init__(self):
        super().__init__()
        self.images: list[str] = []
        self.bad_outputs: list[str] = []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "img" and attrs.get("src"):
            self.images.append(attrs["src"])
        classes = set((attrs.get("class") or "").split())
        if {"output"} <= classes and classes & {"error", "traceback", "stderr"}:
            self.bad_outputs.append(" ".join(sorted(classes)))


@pytest.fixture(scope="session")
def built(shared) -> Path:
    """The book built from every notebook's executed copy (executing any that no test has yet)."""
    with _lock(shared / ".build.lock"):
        index = shared / "source" / "_build" / "html" / "index.html"
        if not index.exists():
            for chapter in book.CHAPTERS:
                executed(shared, chapter.name)
            source, _ = driver.stage(BUDGET, shared / "source" / "notebooks", shared / "source")
            driver.build(source)
        return index.parent


def _pages(html_dir: Path) -> dict[str, Path]:
    """TOC file -> its HTML page, for the pages the staged TOC kept."""
    kept = driver.toc_files(html_dir.parent.parent / "_toc.yml")
    return {f: html_dir / f"{f}.html" for f in kept}


@pytest.mark.book
@pytest.mark.xdist_group(BUILD_GROUP)
def test_book_has_every_promised_figure_and_no_error_output(built):
    pages = _pages(built)
    assert (built / "index.html").is_file()
    for chapter in book.CHAPTERS:
        assert f"notebooks/{chapter.name}" in pages, f"the built TOC lost notebooks/{chapter.name}"
    for file, page in pages.items():
        assert page.is_file(), f"{file}: no page {page}"
        text = page.read_text()
        parser = _Page()
        parser.feed(text)
        assert "Traceback (most recent call last)" not in html.unescape(text), f"{file}: a traceback"
        assert parser.bad_outputs == [], f"{file}: error or stderr outputs {parser.bad_outputs}"
        local = [src for src in parser.images if not re.match(r"^(https?:|data:)", src)]
        for src in local:
            target = (page.parent / src.split("#")[0]).resolve()
            assert target.is_file() and target.stat().st_size > 0, f"{file}: image {src} missing or empty"
        if file.startswith("notebooks/"):
            chapter = book.CHAPTER_BY_NAME[file.split("/", 1)[1]]
            assert len(local) >= len(chapter.figures), \
                f"{file}: {len(local)} images for {len(chapter.figures)} promised figures"
            assert "Budget:" in text and BUDGET in text


# ----- a real browser ----------------------------------------------------------------------------

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run",
                  "--allow-file-access-from-files"]

#: Loads each page in an iframe; once everything has loaded, reports per page its title, its
#: images and whether each decoded, and the text that would signal an error.
_CHECKER = """<!doctype html><html><head><meta charset="utf-8"></head><body><pre id="report">pending</pre>
FRAMES
<script>
window.addEventListener('load', () => {
  const report = [...document.querySelectorAll('iframe')].map(f => {
    const r = {page: f.getAttribute('src')};
    try {
      const d = f.contentDocument, images = [...d.querySelectorAll('img')];
      r.title = d.title;
      r.images = images.length;
      r.broken = images.filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.getAttribute('src'));
      r.text = d.body ? d.body.innerText.length : 0;
      r.traceback = d.body ? d.body.innerText.includes('Traceback (most recent call last)') : false;
      r.error_outputs = d.querySelectorAll('.output.error, .output.traceback, .output.stderr').length;
    } catch (e) { r.error = String(e); }
    return r;
  });
  document.getElementById('report').textContent = JSON.stringify(report);
});
</script></body></html>"""


def chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def browse(html_dir: Path, pages: list[str], profile: Path) -> list[dict]:
    """Open ``pages`` (paths relative to ``html_dir``) in headless Chromium; their reports."""
    frames = "\n".join(f'<iframe src="{html.escape(p)}" width="1280" height="900"></iframe>' for p in pages)
    checker = html_dir / "_browser_check.html"
    checker.write_text(_CHECKER.replace("FRAMES", frames))
    done = subprocess.run([chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--dump-dom",
                           checker.as_uri()], capture_output=True, text=True, timeout=300)
    found = re.search(r'<pre id="report">(.*?)</pre>', done.stdout, re.S)
    assert found, f"chromium printed no report (exit {done.returncode}):\n{done.stderr[-3000:]}"
    report = html.unescape(found.group(1))
    assert report != "pending", "chromium dumped the page before it finished loading"
    return json.loads(report)


def _need_chromium():
    if chromium() is None:
        if os.environ.get("CI"):
            pytest.fail("CI needs chromium for the browser check (.ci/run installs it)")
        pytest.skip("chromium is not installed (apt-get install -y chromium)")


@pytest.mark.book
def test_browser_check_detects_a_broken_image(tmp_path):
    _need_chromium()
    from PIL import Image

    Image.new("RGB", (4, 4), "white").save(tmp_path / "good.png")
    (tmp_path / "page.html").write_text('<html><head><title>t</title></head><body>'
                                        '<img src="good.png"><img src="missing.png"></body></html>')
    [r] = browse(tmp_path, ["page.html"], tmp_path / "profile")
    assert r["images"] == 2 and r["broken"] == ["missing.png"], r


@pytest.mark.book
@pytest.mark.xdist_group(BUILD_GROUP)
def test_every_page_loads_in_chromium_with_its_figures(built, tmp_path):
    _need_chromium()
    pages = {f: p.relative_to(built).as_posix() for f, p in _pages(built).items()}
    report = {r["page"]: r for r in browse(built, list(pages.values()), tmp_path / "profile")}
    for file, page in pages.items():
        r = report[page]
        assert "error" not in r, f"{file}: {r['error']}"
        assert r["title"] and r["text"] > 200, f"{file}: an empty page ({r})"
        assert r["broken"] == [], f"{file}: images that did not load: {r['broken']}"
        assert not r["traceback"] and r["error_outputs"] == 0, f"{file}: error output ({r})"
        if file.startswith("notebooks/"):
            chapter = book.CHAPTER_BY_NAME[file.split("/", 1)[1]]
            assert r["images"] >= len(chapter.figures), f"{file}: {r['images']} images, {len(chapter.figures)} promised"



def test_gradient_lists_leave_out_an_env_with_only_the_baseline():
    """The H = 0 baseline belongs to every method's family: an env where a method ran no H > 0
    gets no line of that method (it would list the baseline's gradient as the method's)."""
    from dimreturn.analysis import narrative, synthetic

    table = synthetic.learning_curves(envs=("inverted_pendulum", "hopper"), methods=("sac-ae-oracle",),
                                      horizons=(0, 1, 5), seeds=3, num_evals=6, diverge=False)
    table = table[(table["env"] == "inverted_pendulum") | (table["horizon"] == 0)]
    text = narrative.gradients(table, "actor", ["sac-ae-oracle"])
    assert "InvertedPendulum: peak actor-gradient std H=0:" in text and "H=5:" in text
    assert "Hopper" not in text
    only_baseline = narrative.gradients(table[table["horizon"] == 0], "actor", ["sac-ae-oracle"])
    assert only_baseline == "No actor-gradient statistics in these runs."
