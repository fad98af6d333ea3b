"""The package graph: each layer imports only the layers below it, and there is no cycle, between
packages or between the modules of one package.

    core (model's numpy kinematics: skeleton, rotations, kinematics, bvh, pose, sensor, angles, records)
      -> formats (wire protocol, recordings, session file, sensor profiles, SOURCE strings, queues)
        -> sim -> calibration          model (the network, runtime, smoothing, IK, metrics)
           sim -> sensors (device and file drivers, movin send)
             -> tracker (LiveTracker: calibration + model)
                  -> evaluation (infer, evaluate, bench, the dataset builder)    server (app, sessions, outputs)

Every ``import`` counts, the lazy ones inside functions and those under ``TYPE_CHECKING`` too
(read with ``ast``, nothing is imported). ``server.cli`` names the commands' modules as strings for
``importlib``: the command table, not an import. No module is exempt.
"""

from __future__ import annotations

import ast
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("model", "formats", "sim", "calibration", "sensors", "tracker", "evaluation", "server")
CORE = {"model.skeleton", "model.rotations", "model.kinematics", "model.bvh", "model.pose", "model.sensor",
        "model.angles", "model.records"}

# unit -> the units it may import (itself included)
ALLOWED: dict[str, set[str]] = {
    "core": {"core"},
    "formats": {"core", "formats"},
    "sim": {"core", "formats", "sim"},
    "calibration": {"core", "formats", "sim", "calibration"},  # calibration's own evaluation simulates scenes
    "model": {"core", "formats", "model"},
    "sensors": {"core", "formats", "sim", "sensors"},  # the virtual sensor plays the simulator
    "tracker": {"core", "formats", "calibration", "model", "tracker"},
    "evaluation": {"core", "formats", "sim", "calibration", "model", "sensors", "tracker", "evaluation"},
    "server": {"core", "formats", "sim", "calibration", "model", "sensors", "tracker", "server"},
}


def unit(module: str) -> str | None:
    """The layer a dotted module name belongs to, or None for third-party ones."""
    top = module.split(".")[0]
    if top not in PACKAGES:
        return None
    if top == "model" and ".".join(module.split(".")[:2]) in CORE:
        return "core"
    return top


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> set[str]:
    """Every module ``path`` imports, absolute dotted names (relative imports resolved)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = module_name(path).split(".")
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here if is_pkg else here[:-1]
                base = base[: len(base) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            out.add(prefix)
            out.update(f"{prefix}.{alias.name}" for alias in node.names)  # `from pkg import module`
    return out


def graph() -> dict[str, dict[str, set[str]]]:
    """{module: {unit it imports: the imported modules}} over every module of the packages."""
    g: dict[str, dict[str, set[str]]] = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            name = module_name(path)
            edges: dict[str, set[str]] = defaultdict(set)
            for target in imports(path):
                u = unit(target)
                if u is not None:
                    edges[u].add(target)
            g[name] = dict(edges)
    return g


def test_each_package_imports_only_downward():
    bad = []
    for module, edges in graph().items():
        own = unit(module)
        for target_unit, targets in edges.items():
            if target_unit not in ALLOWED[own]:
                bad.append(f"{module} ({own}) imports {sorted(targets)} ({target_unit})")
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def test_the_unit_graph_has_no_cycle():
    edges: dict[str, set[str]] = defaultdict(set)
    for module, targets in graph().items():
        for target_unit in targets:
            if unit(module) != target_unit:
                edges[unit(module)].add(target_unit)
    order, state = [], {}

    def visit(u: str, path: tuple[str, ...]) -> None:
        assert state.get(u) != "open", f"import cycle: {' -> '.join(path + (u,))}"
        if state.get(u) == "done":
            return
        state[u] = "open"
        for v in sorted(edges[u]):
            visit(v, path + (u,))
        state[u] = "done"
        order.append(u)

    for u in ALLOWED:
        visit(u, ())
    assert order.index("core") < order.index("formats") < order.index("tracker") < order.index("server")


def module_graph() -> dict[str, set[str]]:
    """{module: the modules of the same package it imports} (``from pkg import module`` included)."""
    modules = {module_name(path): path for package in PACKAGES for path in sorted((ROOT / package).rglob("*.py"))}
    return {name: {t for t in imports(path) if t in modules and t != name and t.split(".")[0] == name.split(".")[0]}
            for name, path in modules.items()}


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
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
                found.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycle_between_the_modules_of_a_package():
    found = cycles(module_graph())
    assert not found, "modules that import each other (round a circle):\n" + "\n".join(" <-> ".join(c) for c in found)


def test_the_cycle_check_finds_a_circle_of_three_and_none_in_a_chain():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


def test_the_rule_sees_lazy_and_relative_imports(tmp_path, monkeypatch):
    """The checker itself: a lazy import inside a function and a relative import both count."""
    pkg = tmp_path / "tracker"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from .live import x\n")
    (pkg / "live.py").write_text("def f():\n    from server.app import create_app\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert imports(pkg / "live.py") >= {"server.app"}
    assert "tracker.live" in imports(pkg / "__init__.py")
    assert unit("server.app") == "server" not in ALLOWED["tracker"]
    assert unit("model.pose") == "core" and unit("model.runtime") == "model" and unit("numpy") is None


def test_the_tracker_core_imports_no_server_framework():
    for path in (ROOT / "tracker").rglob("*.py"):
        for target in imports(path):
            assert target.split(".")[0] not in ("fastapi", "starlette", "uvicorn", "server"), (path, target)
