"""The layering docs/architecture.md draws, as a test: every import of every module of the project (at
the top of a file or inside a function) points down the layers, never up or across, and no
import cycle runs through two packages (directories), however far round. Modules of one package
may import each other in a loop (a lazy import inside a function breaks it at run time); a loop
between packages would make neither the lower one.

    benchmarks -> experiments, deploy -> trainer -> sim_worker -> services -> agentic_exec

`agentic_exec/cli.py`, the program's entry, names each command's module as a string and imports
it only when that command runs (`importlib`), which is no import statement: it is the one place
that knows every layer, and the only one.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

#: Top-level packages from the bottom layer up; packages in one layer do not import each other.
LAYERS: tuple[frozenset[str], ...] = (
    frozenset({"agentic_exec"}),
    frozenset({"services"}),
    frozenset({"sim_worker"}),
    frozenset({"trainer"}),
    frozenset({"experiments", "deploy"}),
    frozenset({"benchmarks"}),
)
LEVEL = {package: level for level, layer in enumerate(LAYERS) for package in layer}


def _modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the layered packages (the generated
    stubs included: they import nothing of ours but each other)."""
    out = {}
    for package in LEVEL:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _imports(name: str, path: Path) -> set[str]:
    """The dotted names `name` imports, anywhere in the file; relative imports resolved."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return {imported for imported in found if imported.split(".")[0] in LEVEL}


def _package_of(module: str, modules: dict[str, Path]) -> str:
    """The package (directory) a module lives in: `services.supervisor` for
    `services.supervisor.sessions`, `agentic_exec` for `agentic_exec.contract`."""
    path = modules[module]
    return ".".join(path.relative_to(ROOT).parent.parts)


def _known(imported: str, modules: dict[str, Path]) -> str | None:
    """The module an imported name belongs to (`a.b.c` may be a name `c` in module `a.b`)."""
    while imported and imported not in modules:
        imported = imported.rpartition(".")[0]
    return imported or None


def test_no_module_imports_a_higher_layer_or_a_neighbour_in_its_own():
    modules = _modules()
    wrong = []
    for name, path in modules.items():
        top = name.split(".")[0]
        for imported in sorted(_imports(name, path)):
            target = imported.split(".")[0]
            if target != top and LEVEL[target] >= LEVEL[top]:
                wrong.append(f"{path.relative_to(ROOT)} imports {imported}")
    assert not wrong, "imports against the layering:\n" + "\n".join(wrong)


def test_no_import_cycle_runs_through_two_packages():
    modules = _modules()
    edges = {
        name: {m for i in _imports(name, path) if (m := _known(i, modules)) not in (None, name)}
        for name, path in modules.items()
    }
    crossing = [c for c in _cycles(edges) if len({_package_of(m, modules) for m in c}) > 1]
    assert not crossing, "import cycles through packages: " + "; ".join(" -> ".join(sorted(c)) for c in crossing)


def _cycles(edges: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components with more than one node (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[set[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for succ in sorted(edges.get(node, ())):
            if succ not in index:
                visit(succ)
                low[node] = min(low[node], low[succ])
            elif succ in on_stack:
                low[node] = min(low[node], index[succ])
        if low[node] == index[node]:
            component = set()
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.add(member)
                if member == node:
                    break
            if len(component) > 1:
                out.append(component)

    for node in sorted(edges):
        if node not in index:
            visit(node)
    return out


def test_the_checks_see_what_they_must():
    """The parser finds imports inside functions and resolves relative ones, and the cycle
    search finds a loop of three."""
    modules = _modules()
    assert "agentic_exec.scene" in _imports(
        "services.backends.scripted.phases", modules["services.backends.scripted.phases"]
    )
    relative = _imports("services.backends.scripted.control", modules["services.backends.scripted.control"])
    assert "services.backends.scripted.phases.Decision" in relative
    inside = _imports("sim_worker.oracle", modules["sim_worker.oracle"])  # imported in FactTracker._progress
    assert "agentic_exec.scene.subgoal_satisfied" in inside
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]
