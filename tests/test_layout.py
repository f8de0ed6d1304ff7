"""The package layout: dytact_nodes' layers import downwards only, and no import circle comes back.

The import graph is read from the source (ast), with the imports inside
functions as well as those at the top of a module: a circle that only
closes inside a function still makes the layers depend on each other.
Imports by name at run time (``importlib.import_module``) are not seen.
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# dytact_nodes' subpackages (and the watchdog and batch modules), lowest first: a module imports
# from its own layer and the layers before it, never from one after it.
LAYERS = ("msg", "bag", "stages", "nodes", "watchdog", "batch", "cli")


def _modules(package: str) -> dict[str, Path]:
    """Dotted module name -> source file, for every module of `package` under ROOT."""
    out = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def import_graph(*packages: str) -> dict[str, set[str]]:
    """Module -> the modules of `packages` its import statements name, anywhere in its body.

    ``from a.b import c`` names ``a.b`` and, when it is a module, ``a.b.c``;
    a name that is not a module counts as the deepest module above it.
    """
    modules: dict[str, Path] = {}
    for package in packages:
        modules.update(_modules(package))
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        named = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                named.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([node.module] if node.module else []))
                named.add(base)
                named.update(f"{base}.{alias.name}" for alias in node.names)
        targets = set()
        for target in named:
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name:
                targets.add(target)
        graph[name] = targets
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    """Every module `start` imports, directly or through others."""
    seen: set[str] = set()
    todo = [start]
    while todo:
        for w in graph[todo.pop()] - seen:
            seen.add(w)
            todo.append(w)
    return seen


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 1 and parts[1] in LAYERS else None


def test_the_graph_sees_imports_inside_functions():
    graph = import_graph("dytact_nodes")
    # Both only inside functions: the nodes load rclpy when they run, not at import.
    assert "dytact_nodes.nodes.fit" in graph["dytact_nodes.nodes.replay"]
    assert "dytact_nodes.stages.fit" in graph["dytact_nodes.nodes.fit"]


def test_every_dytact_nodes_module_has_a_layer():
    for module in import_graph("dytact_nodes"):
        assert module == "dytact_nodes" or _layer(module) is not None, f"{module}: not in a layer of {LAYERS}"


def test_dytact_nodes_layers_import_only_themselves_and_the_layers_before():
    graph = import_graph("dytact_nodes")
    upward = [f"{a} imports {b}" for a in sorted(graph) for b in sorted(graph[a])
              if _layer(a) is not None and _layer(b) is not None and _layer(b) > _layer(a)]
    assert not upward, f"layers {LAYERS} import downwards only: " + "; ".join(upward)


def test_no_import_cycle_in_dytact_nodes():
    found = cycles(import_graph("dytact_nodes"))
    assert not found, f"import cycles: {found}"


def test_no_stage_reaches_a_node():
    graph = import_graph("dytact_nodes")
    for stage in (m for m in graph if m.startswith("dytact_nodes.stages")):
        nodes = sorted(m for m in reachable(graph, stage) if m.startswith("dytact_nodes.nodes"))
        assert not nodes, f"{stage} imports node modules {nodes}"


def test_benchmark_and_fit_are_not_in_an_import_cycle():
    graph = import_graph("dytact_core")
    assert "dytact_core.fit" in graph["dytact_core.benchmark"]  # the benchmark fits
    back = sorted(m for m in graph if (m == "dytact_core.fit" or m.startswith("dytact_core.fit."))
                  and "dytact_core.benchmark" in reachable(graph, m))
    assert not back, f"{back} import dytact_core.benchmark, which imports dytact_core.fit"
