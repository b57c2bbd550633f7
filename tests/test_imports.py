"""The package's modules import one another without a cycle: an arrow may point down a floor,
never back up (a cycle means two modules that cannot be understood, tested or moved apart).
Every import counts, also those inside functions and under ``TYPE_CHECKING``."""

from __future__ import annotations

import os
import subprocess
import sys

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "dimreturn"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports (``from pkg import mod`` names the module)."""
    files = {module_name(f): f for f in PACKAGE.rglob("*.py")}
    graph = {m: set() for m in files}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                graph[name] |= {a.name for a in node.names if a.name in files}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                if base in files:
                    graph[name] |= {f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names}
        graph[name].discard(name)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle():
    # The control: a known knot and a chain.
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_sees_lazy_imports():
    graph = import_graph()
    assert "dimreturn.campaign.plan" in graph["dimreturn.campaign.costs"]  # inside a function
    assert "dimreturn.config" in graph["dimreturn.analysis.labels"]


def test_no_import_cycle_inside_the_package():
    found = cycles(import_graph())
    assert found == [], "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


def test_the_verdicts_need_no_plotting_library():
    graph = import_graph()
    for module in ("dimreturn.analysis.findings", "dimreturn.analysis.narrative", "dimreturn.analysis.beyond"):
        assert "dimreturn.analysis.figures" not in graph[module], module


def test_training_and_sweeping_import_no_analysis_library(tmp_path):
    """The command line's sweep (its every parser mounted) and the training loop load neither
    rliable nor matplotlib: a GPU image that lacks them, or whose pandas breaks rliable's arch,
    still trains (benchmarks/device_check.sh)."""
    code = ("import sys\n"
            "from dimreturn import cli\n"
            f"cli.main(['sweep', 'sac_main', '--budget', 'smoke', '--envs', 'inverted_pendulum', '--horizons', '0', "
            f"'--dry-run', '--results', {str(tmp_path / 'store')!r}])\n"
            "import dimreturn.rl.train, dimreturn.campaign.costs\n"
            "print(sorted(m for m in ('rliable', 'arch', 'matplotlib') if m in sys.modules))\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "[]", done.stdout


#: The floors, bottom first: a module may import its own floor and the floors below.
FLOORS = (("dimreturn.config", "dimreturn.files", "dimreturn.machine", "dimreturn.compile_cache", "dimreturn.envs"),
          ("dimreturn.rl",), ("dimreturn.campaign",), ("dimreturn.analysis",), ("dimreturn.book", "dimreturn.cli"))


def floor(module: str) -> int:
    for i, prefixes in enumerate(FLOORS):
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return i
    raise AssertionError(f"{module} is on no floor: add it to FLOORS")


def test_no_arrow_points_up_a_floor():
    """config and envs, then rl (what trains), campaign (what plans, runs and stores many runs),
    analysis, then the book and the command line: each imports only its floor and those below."""
    up = [f"{m} -> {d}" for m, deps in import_graph().items() if m != "dimreturn"
          for d in deps if floor(d) > floor(m)]
    assert up == [], "imports up a floor: " + "; ".join(sorted(up))
    # The control: the test sees an arrow up.
    assert floor("dimreturn.campaign.sweep") > floor("dimreturn.rl.train")
