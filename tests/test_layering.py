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

# `perception/geometry.py` re-exports from `geometry` only for these modules, which others
# were changing when the package moved (issue 20). Point them at `geometry` and delete both
# the re-export module and this list; nothing new may be added to it.
STILL_ON_PERCEPTION_GEOMETRY = {
    "tasks/evaluation/episode.py",
    "tasks/wrappers.py",
    "perception/estimators/rgbd.py",
}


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


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_geometry_is_imported_from_the_geometry_package(path: Path) -> None:
    rel = str(path.relative_to(ROOT))
    if rel in STILL_ON_PERCEPTION_GEOMETRY or rel == "perception/geometry.py":
        return
    old = [
        f"line {line}"
        for line, name in _imported(path)
        if name == "perception.geometry" or name.startswith("perception.geometry.")
    ]
    assert not old, f"{rel} imports perception.geometry ({old}); import from geometry instead"


def test_the_allow_list_holds_only_modules_that_still_need_it() -> None:
    for rel in sorted(STILL_ON_PERCEPTION_GEOMETRY):
        names = [name for _, name in _imported(ROOT / rel)]
        assert "perception.geometry" in names, (
            f"{rel} no longer imports perception.geometry: take it off the allow-list "
            "(and delete perception/geometry.py once the list is empty)"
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
