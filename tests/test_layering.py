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


# --- the modules that decide from what the robot senses read no simulator ---------------------

# Pose estimators, detectors and the grasp planner: what they decide must come from the
# sensors and the registration, so that it holds for a real robot (docs/architecture.md,
# "The truth that is left").
SENSING = ("perception/estimators", "perception/detectors", "tasks/grasp_planner")
# What of the simulator's floors they may import, per module, and why: the robot's own body.
ROBOT_IMPORTS = {
    "sim.arm": "the arm's kinematics and IK (the robot knows its own arm)",
    "sim.motions": "the gripper's half-turn symmetry (closer_flip), pure geometry",
    "scenes.panda": "the Panda's dimensions and home pose",
}
# The labelled truth ablations inside them: module -> {scope: (why, its switch)}. A scope is a
# class or a Class.method; only there may the simulator be imported or read.
TRUTH_ABLATIONS = {
    "perception/estimators/oracle.py": {
        "OracleEstimator": ("the oracle reads Query.truth", "--estimators oracle"),
    },
    "tasks/grasp_planner/planner.py": {
        "GraspPlanner.__init__": ("holds the scene for the truth clearance", "--obstacles truth"),
        "GraspPlanner._feasible": ("the target's geoms left out of it", "--obstacles truth"),
        "GraspPlanner._collision": ("the open hand against the true scene", "--obstacles truth"),
        "OracleGraspPlanner": ("the true pose and mesh", "the oracle's planner"),
        # Not an ablation: the robot's own body. ArmShape reads only the arm's geoms
        # ("panda/" prefix) and joints of the compiled model, as a robot knows its URDF.
        "GraspPlanner.arm_shape": ("the arm's own geometry and kinematics", "none (its body)"),
    },
    "tasks/grasp_planner/points.py": {
        "surface_points": ("the true mesh's points, for the oracle", "OracleGraspPlanner"),
    },
}
# Imports that only a truth ablation needs, allowed in the modules that hold one.
TRUTH_IMPORTS = {
    "tasks/grasp_planner/planner.py": {"sim.simulation", "mujoco"},
    # MuJoCo as the arm's kinematics and its geoms' shapes (ArmShape), never the scene's state.
    "tasks/grasp_planner/occupancy.py": {"mujoco"},
    "tasks/grasp_planner/points.py": {"scenes.asset"},
}
SIMULATOR_ROOTS = ("sim", "scenes", "mujoco")
# Names by which a module reaches the simulator's state: the simulation handle, and the true
# pose a simulated query carries.
SIMULATOR_NAMES = {"sim", "Simulation", "truth"}


def _sensing_modules(root: Path) -> list[Path]:
    return sorted(p for d in SENSING for p in (root / d).rglob("*.py"))


def _simulator_imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of each import of sim, scenes, mujoco or perception.sim_query."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level:
            names = [node.module or ""]
        else:
            continue
        for name in names:
            if name.split(".")[0] in SIMULATOR_ROOTS or name == "perception.sim_query":
                out.append((node.lineno, name))
    return out


def _simulator_reads(path: Path) -> list[tuple[int, str, str]]:
    """(line, scope, name) of each use of a `SIMULATOR_NAMES` name or attribute, with the
    dotted class / function scope it is in ("" at module level)."""
    out = []

    def visit(node: ast.AST, scope: list[str]) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                visit(child, [*scope, child.name])
                continue
            name = None
            if isinstance(child, ast.Attribute) and child.attr in SIMULATOR_NAMES:
                name = child.attr
            elif isinstance(child, ast.Name) and child.id in SIMULATOR_NAMES:
                name = child.id
            elif isinstance(child, ast.arg) and child.arg in SIMULATOR_NAMES:
                name = child.arg
            if name is not None:
                out.append((child.lineno, ".".join(scope), name))
            visit(child, scope)

    visit(ast.parse(path.read_text(), filename=str(path)), [])
    return out


def _in_ablation(rel: str, scope: str) -> bool:
    return any(
        scope == allowed or scope.startswith(allowed + ".")
        for allowed in TRUTH_ABLATIONS.get(rel, {})
    )


def _truth_violations(root: Path) -> list[str]:
    found = []
    for path in _sensing_modules(root):
        rel = str(path.relative_to(root))
        allowed = set(ROBOT_IMPORTS) | TRUTH_IMPORTS.get(rel, set())
        for line, name in _simulator_imports(path):
            if not any(name == a or name.startswith(a + ".") for a in allowed):
                found.append(f"{rel}:{line} imports {name}")
        for line, scope, name in _simulator_reads(path):
            if not _in_ablation(rel, scope):
                found.append(f"{rel}:{line} reads {name!r} in {scope or 'the module'}")
    return found


def test_no_estimator_detector_or_planner_module_reads_the_simulator() -> None:
    found = _truth_violations(ROOT)
    assert not found, (
        f"{found}: an estimator, detector or planner module must decide from the sensors and "
        "the registration only; truth is for labelled ablations, each listed in "
        "TRUTH_ABLATIONS here and in docs/architecture.md's table 'The truth that is left'"
    )


def _scopes(path: Path) -> set[str]:
    """The dotted names of every class and function defined in `path`."""
    out: set[str] = set()

    def visit(node: ast.AST, scope: list[str]) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                out.add(".".join([*scope, child.name]))
                visit(child, [*scope, child.name])

    visit(ast.parse(path.read_text(), filename=str(path)), [])
    return out


def test_every_listed_ablation_still_exists() -> None:
    for rel, scopes in TRUTH_ABLATIONS.items():
        assert (ROOT / rel).is_file(), rel
        missing = set(scopes) - _scopes(ROOT / rel)
        assert not missing, f"{rel}: TRUTH_ABLATIONS names {missing}, which it no longer defines"


def test_the_truth_check_catches_an_estimator_and_a_planner_that_read_the_simulator(
    tmp_path: Path,
) -> None:
    (tmp_path / "perception" / "estimators").mkdir(parents=True)
    (tmp_path / "tasks" / "grasp_planner").mkdir(parents=True)
    (tmp_path / "perception" / "estimators" / "peek.py").write_text(
        "class Peek:\n    def estimate(self, query, record):\n        return query.truth\n"
    )
    (tmp_path / "tasks" / "grasp_planner" / "planner.py").write_text(
        "from sim.simulation import Simulation\n\n"
        "class GraspPlanner:\n"
        "    def _collision(self):\n        return self.sim.data\n"
        "    def plan(self, T):\n        return self.sim.T_world_obj('mug')\n"
    )
    (tmp_path / "tasks" / "grasp_planner" / "candidates.py").write_text("import sim.render\n")
    found = _truth_violations(tmp_path)
    assert any("peek.py:3 reads 'truth' in Peek.estimate" in f for f in found), found
    assert any("planner.py:7 reads 'sim' in GraspPlanner.plan" in f for f in found), found
    assert any("candidates.py:1 imports sim.render" in f for f in found), found
    assert not any("_collision" in f or "planner.py:1 " in f for f in found), found
