"""The package's shape as tests: the public names, the direction of imports, module sizes.

The import graph is read from the source (every ``import`` and ``from ... import`` of the
package, function-level ones included), so a circle or an upward arrow fails here before a
reader meets it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import perfect_control

PACKAGE = Path(perfect_control.__file__).resolve().parent

#: The public API: other code (comparison programs, users' notebooks) relies on these names.
PUBLIC_NAMES = {
    "Plant",
    "h_inverse",
    "sigma_inverse",
    "least_squares_inverse",
    "control_zeros",
    "place_control_zeros",
    "ZeroPlacement",
    "stabilising_inverse",
    "StabilisingInverse",
    "ZeroPlacementError",
    "steady_state",
    "SteadyState",
    "minimum_energy",
    "MinimumEnergy",
    "MinimumEnergyControl",
    "PerfectControl",
    "OneStepQP",
    "MPC",
    "MPCPlan",
    "PredictionModel",
    "make_solver",
    "available_solvers",
    "QPProblem",
    "SolveRecord",
    "QPSolution",
    "simulate",
    "Trajectory",
    "simulate_batch",
    "BatchTrajectory",
    "paper_example",
    "quadruple_tank",
    "PAPER_EXAMPLES",
    "Diagnosis",
    "diagnose",
    "numerical_rank",
    "rank_factorization",
    "pinv",
    "min_norm_right_inverse",
    "least_squares_left_inverse",
    "load_plant",
    "PlantSpec",
    "PlantFileError",
    "write_trajectory",
    "read_trajectory",
    "compare_runs",
    "compare_at_states",
    "AgreementReport",
    "AgreementRow",
    "AgreementTolerance",
    "PerfectControlError",
    "DimensionError",
    "NonFiniteError",
    "InvalidParameterError",
    "InvalidTypeError",
    "RankConditionError",
    "SolverError",
    "InfeasibleError",
    "__version__",
}

#: The one circle allowed: ``Plant.diagnose()`` is a method of the plant that calls the diagnosis,
#: which itself takes a plant (imported inside the method).
ALLOWED_CIRCLES = [{"perfect_control.core.plant", "perfect_control.core.diagnosis"}]

#: The largest a module may grow before it holds more than one concept.
MAX_MODULE_LINES = 600

#: Sub-packages from the bottom up: a module may import from its own layer and the ones below.
LAYERS = ["core", "solvers", "qp", "mpc", "io", "plotting", "analysis", "cli"]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The package's modules that ``name`` imports (``from .x import y`` counts ``.x.y`` when it is a module)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                if sub in known:
                    found.add(sub)
                elif target in known:
                    found.add(target)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name in known)
    found.discard(name)
    return found


def import_graph() -> dict[str, set[str]]:
    """Edges module -> imported module within the package."""
    modules = _modules()
    known = set(modules)
    return {name: _imports(name, path, known) for name, path in modules.items()}


def circles(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(component)

    for v in graph:
        if v not in index:
            visit(v)
    return found


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 1 and parts[1] in LAYERS else None


def test_public_names_are_the_documented_api():
    assert set(perfect_control.__all__) == PUBLIC_NAMES
    assert len(perfect_control.__all__) == len(PUBLIC_NAMES)  # no name listed twice
    for name in perfect_control.__all__:
        assert getattr(perfect_control, name) is not None


def test_no_import_circles_but_the_plant_and_its_diagnosis():
    found = circles(import_graph())
    assert [c for c in found if c not in ALLOWED_CIRCLES] == []


def test_no_module_imports_a_layer_above_it():
    upward = [
        (a, b)
        for a, targets in import_graph().items()
        for b in targets
        if _layer(a) is not None and _layer(b) is not None and _layer(b) > _layer(a)
    ]
    assert upward == []


def test_no_module_is_over_the_size_of_one_concept():
    sizes = {name: len(path.read_text(encoding="utf-8").splitlines()) for name, path in _modules().items()}
    assert {name: lines for name, lines in sizes.items() if lines > MAX_MODULE_LINES} == {}


def test_the_graph_reader_sees_a_circle_and_a_function_level_import(tmp_path):
    """The checks above can fail: the reader finds an import inside a function, and Tarjan finds a circle."""
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert circles(graph) == [{"a", "b", "c"}]
    source = tmp_path / "m.py"
    source.write_text("def f():\n    from .plant import Plant\n")
    assert _imports("perfect_control.core.m", source, {"perfect_control.core.plant"}) == {"perfect_control.core.plant"}
