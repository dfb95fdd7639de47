"""The packages are floors: a module imports only from its own floor and those below it.

    geometry < scenes < sim < perception < tasks

Every import counts, function-local ones and those under `if TYPE_CHECKING` included: each
module of the five packages is parsed with `ast`, not imported. `benchmarks/`, `examples/`
and `tests/` stand outside the floors and may import anything.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FLOORS = ("geometry", "scenes", "sim", "perception", "tasks")


def _modules() -> list[Path]:
    return sorted(p for pkg in FLOORS for p in (ROOT / pkg).rglob("*.py"))


def _imported(path: Path) -> list[tuple[int, str]]:
    """(line, absolute dotted name) of every module `path` imports, anywhere in it."""
    rel = path.relative_to(ROOT).with_suffix("")
    package = list(rel.parts[:-1])  # a package __init__ is in its own package too
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the module's package
                base = package[: len(package) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.append((node.lineno, name))
            out += [(node.lineno, f"{name}.{alias.name}") for alias in node.names]
    return out


def test_every_floor_is_a_package_that_the_parser_finds() -> None:
    for pkg in FLOORS:
        assert (ROOT / pkg / "__init__.py").is_file(), pkg
    assert len(_modules()) > 50


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_imports_from_a_floor_above_its_own(path: Path) -> None:
    own = FLOORS.index(path.relative_to(ROOT).parts[0])
    above = [
        f"line {line}: {name}"
        for line, name in _imported(path)
        if name.split(".")[0] in FLOORS and FLOORS.index(name.split(".")[0]) > own
    ]
    assert not above, (
        f"{path.relative_to(ROOT)} is on floor {FLOORS[own]!r} of {' < '.join(FLOORS)} and "
        f"imports from above it: {above}; move the shared code down a floor (often to geometry)"
    )


def test_the_parser_sees_function_local_and_relative_imports(tmp_path: Path) -> None:
    pkg = tmp_path / "scenes"
    pkg.mkdir()
    mod = pkg / "m.py"
    mod.write_text("def f():\n    import tasks.cli\n    from . import builder\n")
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        names = [name for _, name in _imported(mod)]
    finally:
        ROOT = saved
    assert "tasks.cli" in names and "scenes.builder" in names


def _module_of(name: str) -> str | None:
    """The project file (relative path) that dotted `name` is, or is a name inside; None if none."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        base = ROOT.joinpath(*parts[:n])
        for candidate in (base.with_suffix(".py"), base / "__init__.py"):
            if candidate.is_file():
                return str(candidate.relative_to(ROOT))
    return None


def _import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it names in an import (a package's own __init__ aside)."""
    graph = {}
    for path in _modules():
        rel = str(path.relative_to(ROOT))
        targets = {_module_of(name) for _, name in _imported(path)}
        graph[rel] = {t for t in targets if t is not None and t != rel}
    return graph


def _circles(graph: dict[str, set[str]]) -> list[tuple[str, ...]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(tuple(sorted(component)))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def test_no_import_circles_among_modules() -> None:
    circles = sorted(_circles(_import_graph()))
    assert not circles, (
        f"modules that import each other (function-local imports included): {circles}; move "
        "what both need into a third module that both import"
    )


def test_the_circle_finder_finds_a_circle_and_only_it() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert _circles(graph) == [("a", "b", "c")]
