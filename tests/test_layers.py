"""The house's rules, read from the code itself: no import circle, nothing upward.

Every module of ``service``, ``models`` and ``ocp`` is parsed (not imported) and every import it
makes — at the top, inside a function, inside ``if TYPE_CHECKING`` — is an edge to the module it
names. The layers point one way: ``service → models → ocp``; a circle of modules is refused
whatever its length, and so is an edge from a lower layer to a higher one.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("service", "models", "ocp")
LAYER = {"service": 2, "models": 1, "ocp": 0}
MAX_LOOSE = 8
MAX_LINES = 600


def _modules(root: Path) -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in (root / package).rglob("*.py"):
            parts = path.relative_to(root).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            found[name] = path
    return found


def _resolve(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join([*base, node.module] if node.module else base)


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """module → the project's modules it imports (a ``from P import n`` names ``P.n`` where that
    is a module, else ``P``), and the packages whose ``__init__`` such an import runs."""
    modules = _modules(root)
    graph: dict[str, set[str]] = {m: set() for m in modules}

    def known(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    for module, path in modules.items():
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                source = _resolve(node, module, path.name == "__init__.py")
                targets = [f"{source}.{a.name}" if f"{source}.{a.name}" in modules else source for a in node.names]
            for target in targets:
                hit = known(target)
                if hit is None:
                    continue
                # importing a.b.c runs a.b's __init__ too, unless the importer is inside a.b already
                parts = hit.split(".")
                for n in range(2, len(parts) + 1):
                    step = ".".join(parts[:n])
                    if step in modules and step != module and not module.startswith(step + "."):
                        graph[module].add(step)
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def upward(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    return sorted(
        (a, b) for a, targets in graph.items() for b in targets if LAYER[b.split(".")[0]] > LAYER[a.split(".")[0]]
    )


def test_no_import_circle():
    assert circles(import_graph()) == []


def test_nothing_imports_upward():
    assert upward(import_graph()) == []


def test_the_check_sees_a_circle_through_a_function_level_import(tmp_path):
    # the test's own reference: a tree with a circle that only an import inside a function closes
    for package in PACKAGES:
        (tmp_path / package).mkdir()
        (tmp_path / package / "__init__.py").write_text("")
    (tmp_path / "ocp" / "a.py").write_text("from . import b\n")
    (tmp_path / "ocp" / "b.py").write_text("def f():\n    from ocp.a import x\n")
    (tmp_path / "models" / "m.py").write_text("def g():\n    import service.app\n")
    (tmp_path / "service" / "app.py").write_text("")
    # and one closed by a package's __init__: importing ocp.p.q runs ocp/p/__init__, which imports ocp.r
    (tmp_path / "ocp" / "p").mkdir()
    (tmp_path / "ocp" / "p" / "__init__.py").write_text("from ..r import y\n")
    (tmp_path / "ocp" / "p" / "q.py").write_text("")
    (tmp_path / "ocp" / "r.py").write_text("def h():\n    from .p.q import z\n")
    graph = import_graph(tmp_path)
    assert circles(graph) == [["ocp.a", "ocp.b"], ["ocp.p", "ocp.r"]]
    assert upward(graph) == [("models.m", "service.app")]


@pytest.mark.parametrize("package", ["service", "ocp"])
def test_few_loose_modules(package):
    loose = sorted(p.name for p in (ROOT / package).glob("*.py"))
    assert len(loose) <= MAX_LOOSE, loose


def test_no_module_is_too_long():
    long = {
        str(p.relative_to(ROOT)): n
        for p in _modules(ROOT).values()
        if (n := len(p.read_text().splitlines())) > MAX_LINES
    }
    assert long == {}
