"""Who imports whom (README, "Layout"): checked on the source with ``ast``, nothing imported.

- The simulator's modules form no import cycle (imports inside functions count: a lazy
  import hides a cycle, it does not remove it).
- The service imports no private module or name of ``orbitgrasp.model``.
- The client imports nothing of ours and no torch, and its copy of the request limits
  equals :mod:`orbitgrasp.model.limits`.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import orbitgrasp_client._constants as client_constants
from orbitgrasp.model import limits

ROOT = Path(__file__).resolve().parents[1]


def imported_modules(path: Path, package: str) -> Iterator[tuple[str, list[str]]]:
    """``(absolute module, names taken from it)`` for every import statement of ``path``.

    ``package`` is the dotted package the file belongs to (relative imports resolve
    against it).
    """
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, []
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                if node.level > 1:
                    base = base[: -(node.level - 1)]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            yield module, [alias.name for alias in node.names]


def simulator_graph() -> dict[str, set[str]]:
    """Module name (``planners``, ``baseline``, ...) -> the simulator modules it imports."""
    package = "orbitgrasp.simulator"
    names = {p.stem for p in (ROOT / "simulator").glob("*.py") if p.stem != "__init__"}
    graph: dict[str, set[str]] = {}
    for name in sorted(names):
        targets: set[str] = set()
        for module, taken in imported_modules(ROOT / "simulator" / f"{name}.py", package):
            if module == package:  # from . import x
                targets.update(t for t in taken if t in names)
            elif module.startswith(package + "."):
                targets.add(module[len(package) + 1 :].split(".")[0])
        graph[name] = targets - {name}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as a path ``[a, b, ..., a]``, or ``None``."""
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (cycle := visit(start)):
            return cycle
    return None


def test_find_cycle_sees_a_cycle_and_its_absence():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_simulator_modules_form_no_import_cycle():
    graph = simulator_graph()
    assert {"planners", "baseline", "plan_types"} <= set(graph)
    assert find_cycle(graph) is None, f"import cycle in simulator/: {' -> '.join(find_cycle(graph))}"


def test_planner_modules_stand_on_the_planner_types_only():
    graph = simulator_graph()
    assert "planners" not in graph["baseline"]
    assert "plan_types" in graph["baseline"] and "plan_types" in graph["planners"]
    assert not graph["plan_types"], "plan_types imports no other simulator module"


def test_the_service_imports_no_private_module_of_the_model():
    offenders = []
    for path in sorted((ROOT / "service").rglob("*.py")):
        package = ".".join(["orbitgrasp", *path.relative_to(ROOT).parent.parts])
        for module, taken in imported_modules(path, package):
            if module != "orbitgrasp.model" and not module.startswith("orbitgrasp.model."):
                continue
            private = [part for part in module.split(".") if part.startswith("_")]
            private += [name for name in taken if name.startswith("_")]
            if private:
                offenders.append(f"{path.relative_to(ROOT)}: {module} ({', '.join(private)})")
    assert not offenders, "service/ imports private parts of model/:\n" + "\n".join(offenders)


def test_the_client_imports_nothing_of_ours_and_no_torch():
    offenders = []
    for path in sorted((ROOT / "client" / "orbitgrasp_client").rglob("*.py")):
        for module, _ in imported_modules(path, "orbitgrasp_client"):
            top = module.split(".")[0]
            if top in ("orbitgrasp", "torch"):
                offenders.append(f"{path.relative_to(ROOT)}: {module}")
    assert not offenders, "\n".join(offenders)


def test_the_clients_request_limits_equal_the_servers():
    assert limits.__all__
    for name in limits.__all__:
        assert getattr(client_constants, name) == getattr(limits, name), name
