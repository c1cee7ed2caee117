"""The layout keeps its layers: read every import of the package (and of apps/) with ``ast``.

Layers, lowest first (a module may import its own layer or lower ones, never higher; the graph of
imports between modules and between subpackages has no cycle):

0. ``errors``, ``_version``
1. ``geometry``, ``io``, ``models``, ``imaging``
2. ``camera``, ``rig``, ``targets``
3. ``detect``, ``calibrate``, ``rectify``, ``lines``, ``synthetic``
4. ``measure``, ``interop``, ``compare``
5. ``cli`` — and ``apps/``: only the public namespace (``stereo_fisheye``, ``stereo_fisheye.synthetic``,
   ``stereo_fisheye.lines``)
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "stereo_fisheye"
LAYER = {
    "errors": 0, "_version": 0,
    "geometry": 1, "io": 1, "models": 1, "imaging": 1,
    "camera": 2, "rig": 2, "targets": 2,
    "detect": 3, "calibrate": 3, "rectify": 3, "lines": 3, "synthetic": 3,
    "measure": 4, "interop": 4, "compare": 4,
    "cli": 5,
}
BOTTOM = ("errors", "geometry", "io", "models")  # import nothing above them (errors only)
PUBLIC = {"stereo_fisheye", "stereo_fisheye.synthetic", "stereo_fisheye.lines"}
MAX_LINES = 700


def _modules() -> dict[str, Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        parts = list(p.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> list[tuple[str, int]]:
    """Absolute names of the package modules ``name`` imports (any depth: function-level too)."""
    tree = ast.parse(path.read_text())
    is_pkg = path.name == "__init__.py"
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                if node.level > 1:
                    base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not mod.startswith("stereo_fisheye"):
                continue
            # "from pkg import sub" imports the submodule when one exists
            targets = [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in MODULES] or [mod]
            found += [(t, node.lineno) for t in targets]
        elif isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names if a.name.startswith("stereo_fisheye")]
    return found


def _top(mod: str) -> str:
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else ""


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def test_every_module_is_in_a_layer():
    unknown = sorted({_top(m) for m in MODULES if _top(m) and _top(m) not in LAYER})
    assert not unknown, f"subpackages or modules without a layer: {unknown} (add them to LAYER and the README)"


def test_no_import_runs_up_a_layer():
    bad = []
    for m, deps in GRAPH.items():
        top = _top(m)
        if not top:
            continue  # the namespace itself (lazy, imports nothing eagerly)
        for d, line in deps:
            dt = _top(d)
            if top == "cli":
                if d != "stereo_fisheye" and d not in PUBLIC and not d.startswith("stereo_fisheye.cli"):
                    bad.append(f"{m}:{line} imports {d} (the CLI uses only the public namespace)")
                continue
            if not dt:
                bad.append(f"{m}:{line} imports the top-level namespace (import the defining module)")
            elif LAYER[dt] > LAYER[top]:
                bad.append(f"{m}:{line} (layer {LAYER[top]}) imports {d} (layer {LAYER[dt]})")
            elif top in BOTTOM and dt not in ("errors", top):
                bad.append(f"{m}:{line} imports {d}: {top} may import only errors")
    assert not bad, "\n".join(bad)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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

    for v in list(graph):
        if v not in index:
            visit(v)
    return out


def test_no_cycle_between_modules():
    g = {m: {d for d, _ in deps if d in MODULES and d != m and not m.startswith(d + ".")} for m, deps in GRAPH.items()}
    assert not _cycles(g)


@pytest.mark.parametrize("depth", [2, 3])
def test_no_cycle_between_subpackages(depth):
    def group(m):
        return ".".join(m.split(".")[:depth])

    g: dict[str, set[str]] = defaultdict(set)
    for m, deps in GRAPH.items():
        for d, _ in deps:
            a, b = group(m), group(d)
            if a != b and not a.startswith(b + ".") and not b.startswith(a + ".") and b in MODULES:
                g[a].add(b)
    assert not _cycles(g)


def test_no_library_module_is_too_long():
    long = {m: n for m, p in MODULES.items() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: {long}"


def test_every_subpackage_says_what_it_owns_and_may_import():
    for m, p in MODULES.items():
        if p.name != "__init__.py" or m == "stereo_fisheye":
            continue
        doc = ast.get_docstring(ast.parse(p.read_text())) or ""
        assert doc and ("May import" in doc or m.count(".") > 1 or m.endswith(".cli")), f"{m}: no docstring with 'May import'"


def test_apps_use_only_the_public_namespace():
    bad = []
    for p in sorted((ROOT / "apps").glob("*.py")):
        for node in ast.walk(ast.parse(p.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("stereo_fisheye"):
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names if a.name.startswith("stereo_fisheye")]
            bad += [f"{p.name}:{node.lineno} imports {n}" for n in names if n not in PUBLIC]
    assert not bad, "\n".join(bad)


def test_the_layer_check_itself_sees_a_violation(tmp_path):
    """A synthetic upward import is caught (the test above cannot pass vacuously)."""
    name = "stereo_fisheye.models.fake"
    p = tmp_path / "fake.py"
    p.write_text("from ..measure.pair import measure_pair\n")
    deps = _imports(name, p)
    assert deps == [("stereo_fisheye.measure.pair", 1)]
    assert LAYER[_top(deps[0][0])] > LAYER["models"]
