"""No import circles among ``geoworld_cli`` modules (a static walk over the source, no imports).

An edge A -> B is an ``import`` / ``from ... import`` in A naming module B (``from pkg import
mod`` names the submodule ``pkg.mod``; ``from pkg import name`` names ``pkg``). Imports under
``if TYPE_CHECKING:`` are not edges. The parent packages Python runs before a submodule are not
edges either: a package ``__init__`` that re-exports its submodules is the usual layout, not a
circle. Two graphs are checked: module-level imports only (what runs at import time), and all
imports, the lazy ones inside functions too (a lazy import that closes a circle still ties the
two modules together: the circle ``data/loader.py`` <-> ``coin.py`` / ``crosstask.py`` was one).
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

PACKAGE_ROOT = Path(__file__).resolve().parents[1]

#: Lazy edges that close a circle on purpose: ``geoworld sweep`` runs the app's own commands
#: in-process for each grid point, so it imports the app that registers it (the composition
#: root). Anything else is a circle to break.
ALLOWED_LAZY_EDGES = {("geoworld_cli.cli.sweep", "geoworld_cli.cli.app")}


def module_files(root: Path, package: str = "geoworld_cli") -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` under ``root/package``."""
    out = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def imported_modules(
    tree: ast.Module, name: str, is_package: bool, modules: set[str], lazy: bool
) -> set[str]:
    """The modules of ``modules`` that module ``name`` imports (``lazy``: in functions too)."""
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                for stmt in child.orelse:
                    visit_stmt(stmt)
                continue
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
                if lazy:
                    visit(child)
                continue
            visit_stmt(child)

    def visit_stmt(child: ast.AST) -> None:
        if isinstance(child, ast.Import):
            found.update(a.name for a in child.names if a.name in modules)
        elif isinstance(child, ast.ImportFrom):
            base = child.module or ""
            if child.level:  # relative: resolve against this module's package
                here = name.split(".") if is_package else name.split(".")[:-1]
                here = here[: len(here) - (child.level - 1)]
                base = ".".join(here + ([base] if base else []))
            for alias in child.names:
                sub = f"{base}.{alias.name}"
                if sub in modules:
                    found.add(sub)
                elif base in modules:
                    found.add(base)
        else:
            visit(child)

    visit(tree)
    found.discard(name)
    return found


@functools.cache
def _parse(path: Path, mtime_ns: int) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"))


def import_graph(root: Path, lazy: bool, package: str = "geoworld_cli") -> dict[str, set[str]]:
    files = module_files(root, package)
    names = set(files)
    graph = {}
    for name, path in files.items():
        tree = _parse(path, path.stat().st_mtime_ns)
        graph[name] = imported_modules(tree, name, path.name == "__init__.py", names, lazy)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One circle ``[a, b, ..., a]`` of ``graph``, or None (iterative depth-first search)."""
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    for start in sorted(graph):
        if state.get(start):
            continue
        path = [start]
        stack = [iter(sorted(graph[start]))]
        state[start] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph.get(nxt, ()))))
    return None


def test_the_walk_finds_a_planted_circle_lazy_or_not(tmp_path):
    pkg = tmp_path / "geoworld_cli"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from geoworld_cli.sub.a import f\n")
    (pkg / "sub" / "a.py").write_text("from geoworld_cli.sub import b\n\ndef f():\n    pass\n")
    (pkg / "sub" / "b.py").write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from geoworld_cli.sub.a import f\n"
        "def g():\n    from . import a\n"
    )
    assert find_cycle(import_graph(tmp_path, lazy=False)) is None
    assert import_graph(tmp_path, lazy=True)["geoworld_cli.sub.b"] == {"geoworld_cli.sub.a"}
    assert find_cycle(import_graph(tmp_path, lazy=True)) == [
        "geoworld_cli.sub.a",
        "geoworld_cli.sub.b",
        "geoworld_cli.sub.a",
    ]


def test_no_import_circle_at_module_level():
    graph = import_graph(PACKAGE_ROOT, lazy=False)
    assert len(graph) > 50 and "geoworld_cli.data.loader" in graph
    assert find_cycle(graph) is None


def test_no_import_circle_counting_lazy_imports():
    graph = import_graph(PACKAGE_ROOT, lazy=True)
    assert {"geoworld_cli.data.coin", "geoworld_cli.data.crosstask"} <= graph[
        "geoworld_cli.data.loader"
    ]
    for src, dst in ALLOWED_LAZY_EDGES:
        graph.get(src, set()).discard(dst)
    assert find_cycle(graph) is None
