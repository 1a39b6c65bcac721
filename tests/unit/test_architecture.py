"""The layout is the architecture: the maths and the protocol logic never import the I/O layer,
the schema is a leaf, and no two modules import each other (at run time; ``if TYPE_CHECKING:``
imports are for the type checker only and do not count)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = (("mavguide", "mavguide"), ("sim", "mavguide_sim"))


def _modules() -> dict[str, Path]:
    mods: dict[str, Path] = {}
    for folder, pkg in PACKAGES:
        for p in (ROOT / folder).rglob("*.py"):
            rel = p.relative_to(ROOT / folder).with_suffix("")
            mods[".".join([pkg, *rel.parts]).removesuffix(".__init__")] = p
    return mods


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST) -> set[str]:
    """Every module named by an import at any depth, except under ``if TYPE_CHECKING:``."""
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return found


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {m: {d for d in _imports(ast.parse(p.read_text())) if d in mods and d != m}
            for m, p in mods.items()}


def test_graph_sees_the_package() -> None:
    g = _graph()
    assert "mavguide.control.nmpc" in g
    assert "mavguide.control.plan" in g["mavguide.control.nmpc"]
    assert "mavguide.link.loop" in g["mavguide.app.service"]


def test_no_import_cycles() -> None:
    g = _graph()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []

    def strong(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in g[v]:
            if w not in index:
                strong(w)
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
                cycles.append(sorted(comp))

    for v in g:
        if v not in index:
            strong(v)
    assert not cycles, f"modules that import each other: {cycles}"


def test_pure_layers_import_no_io_layer() -> None:
    g = _graph()
    mods = _modules()
    for m, deps in g.items():
        if m.startswith(("mavguide.control", "mavguide.link")):
            bad = sorted(d for d in deps if d.startswith(("mavguide.app", "mavguide_sim")))
            assert not bad, f"{m} imports {bad}"
            assert "asyncio" not in _imports(ast.parse(mods[m].read_text())), f"{m} imports asyncio"
    leaf = {d for d in g["mavguide.config"] if d not in ("mavguide.errors", "mavguide.configs")}
    assert not leaf, f"mavguide.config imports {leaf}"


def test_no_sleep_in_the_daemon() -> None:
    """The daemon's code never sleeps a thread (faults that slow a solve are the tests' wrapper
    around the worker's controller, tests/faults.py): no ``time.sleep`` in the pure loop, the
    companion or the asyncio service (which awaits deadlines)."""
    mods = _modules()
    daemon = [m for m in mods if m.startswith("mavguide.link") or m == "mavguide.app.service"]
    assert "mavguide.app.service" in daemon
    for m in daemon:
        tree = ast.parse(mods[m].read_text())
        calls = [n for n in ast.walk(tree) if isinstance(n, ast.Attribute) and n.attr == "sleep"
                 and isinstance(n.value, ast.Name) and n.value.id == "time"]
        assert not calls, f"{m}: time.sleep at line {calls[0].lineno}"
