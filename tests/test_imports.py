"""The package's import graph (every import, module-level or inside a function) has no cycle,
and nothing in the package imports its top: the training loop or the package root."""

import ast
from pathlib import Path

import jax_interp_drive

ROOT = Path(jax_interp_drive.__file__).parent
PACKAGE = "jax_interp_drive"


def _modules() -> dict[str, Path]:
    modules = {}
    for path in ROOT.rglob("*.py"):
        parts = (PACKAGE, *path.relative_to(ROOT).with_suffix("").parts)
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package modules ``name`` imports anywhere in its source."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            for alias in node.names:       # `from pkg import module` imports that module
                found.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base)
    return {module for module in found if module in modules and module != name}


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def test_the_import_graph_has_no_cycle():
    graph, state, stack = _graph(), {}, []
    assert len(graph) > 20 and f"{PACKAGE}.updater" in graph[f"{PACKAGE}.training"]

    def visit(module):
        state[module] = "open"
        stack.append(module)
        for target in sorted(graph[module]):
            assert state.get(target) != "open", "import cycle: " + " -> ".join(stack[stack.index(target):] + [target])
            if target not in state:
                visit(target)
        stack.pop()
        state[module] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module)


def test_nothing_in_the_package_imports_its_top():
    graph = _graph()
    for top in (f"{PACKAGE}.training", PACKAGE):
        importers = sorted(name for name, targets in graph.items() if top in targets)
        assert importers == [], (top, importers)
