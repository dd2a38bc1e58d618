"""The package layout holds: no import cycles, no upward imports, short import chains.

The import graph is read from the source (every `import` and `from ... import`, function-local
ones included, since they run too); a package's `__init__` counts as a module of its own.
"""
from __future__ import annotations

import ast
import importlib
import re
from functools import lru_cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("slam", "loopclosure", "verification")
MAX_CHAIN = 9  # modules in the longest chain of imports (kiss-icp's whole package: 5)

# Layers, lowest first: a module may import its own layer (no cycle) or lower ones, never higher.
# A prefix ending in "/" stands for a package and everything under it.
LAYERS = [
    # `slam` itself is a leaf: its public names are loaded when first used, it imports nothing up front
    ("leaves", ["slam", "slam.errors", "slam.geometry", "slam.timing", "slam.config", "slam.registry",
                "loopclosure.types", "verification.types"]),
    ("libraries and readers", ["loopclosure/", "verification/", "slam.datasets/"]),
    ("odometry, local maps, evaluation, simulation", ["slam.odometry/", "slam.local_maps/", "slam.evaluation/",
                                                       "slam.simulation/", "slam.noise_fit"]),
    ("the algorithm", ["slam.keyframes", "slam.loops", "slam.pose_graph", "slam.loop_closer", "slam.consistency",
                       "slam.session", "slam.pipeline", "slam.backend", "slam.relocalize", "slam.describe"]),
    ("results, report, viewer", ["slam.results/", "slam.report/", "slam.viewer/"]),
    ("the runner", ["slam.runner"]),
    ("training", ["slam.training/"]),
    ("benchmarks", ["slam.bench/"]),
    ("the command line", ["slam.cli/"]),
]
# what loopclosure/ and verification/ may take from slam: leaf modules only
LIBRARY_MAY_IMPORT = {"slam.errors", "slam.geometry", "slam.config", "slam.registry"}


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


MODULES = _modules()


def _resolve(name: str) -> str | None:
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str, path: Path) -> set[str]:
    """Our modules that `module` imports; `from pkg import name` counts as pkg.name when that is a module."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {_resolve(a.name) for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module
            for a in node.names:
                full = f"{source}.{a.name}"
                found.add(full if full in MODULES else _resolve(source))
    found.discard(None)
    found.discard(module)
    return found


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def _layer(module: str) -> int:
    for rank, (_, members) in enumerate(LAYERS):
        for m in members:
            if module == m or (m.endswith("/") and (module == m[:-1] or module.startswith(m[:-1] + "."))):
                return rank
    raise AssertionError(f"{module} is in no layer of tests/test_layers.py: add it where it belongs")


def _cycles() -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in GRAPH:
        if v not in index:
            visit(v)
    return out


def test_the_graph_is_read_from_the_source():
    # the reader itself: it sees a known edge, a function-local import and a package __init__
    assert "slam.pose_graph" in GRAPH["slam.pipeline"]
    assert "slam.report.html" in GRAPH["slam.runner"]  # imported inside a function
    assert "slam.cli.app" in GRAPH["slam.cli.main"]
    assert {"slam", "slam.cli", "loopclosure.semantics"} <= set(GRAPH)


def test_no_import_cycles():
    assert _cycles() == []


def test_every_module_is_in_a_layer_and_no_import_goes_up():
    upward = [f"{m} ({LAYERS[_layer(m)][0]}) imports {d} ({LAYERS[_layer(d)][0]})"
              for m, deps in GRAPH.items() for d in deps if _layer(d) > _layer(m)]
    assert upward == []


def test_libraries_import_only_leaf_modules_of_slam():
    bad = [f"{m} imports {d}" for m, deps in GRAPH.items() if not m.startswith("slam")
           for d in deps if d.startswith("slam") and d not in LIBRARY_MAY_IMPORT]
    assert bad == []


def test_import_chains_are_short():
    assert not _cycles()

    @lru_cache(maxsize=None)
    def chain(v: str) -> tuple[str, ...]:
        return (v,) + max((chain(w) for w in GRAPH[v]), key=len, default=())

    longest = max((chain(m) for m in GRAPH), key=len)
    assert len(longest) <= MAX_CHAIN, " -> ".join(longest)


@pytest.mark.parametrize("folder", [*PACKAGES, "tests", "examples"])
def test_nothing_patches_sys_path(folder):
    patched = [str(p.relative_to(ROOT)) for p in (ROOT / folder).rglob("*.py")
               if p.name != "test_layers.py" and re.search(r"sys\.path\.(insert|append)", p.read_text())]
    assert patched == []


def test_every_module_imports():
    # a name a move left behind (an import dropped, a constant renamed) fails here, not at a user's run
    failed = []
    for module in sorted(MODULES):
        try:
            importlib.import_module(module)
        except Exception as e:  # noqa: BLE001 - every failure is reported at once
            failed.append(f"{module}: {type(e).__name__}: {e}")
    assert failed == []
