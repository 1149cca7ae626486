"""The package's layers (docs/ARCHITECTURE.md): imports run one way, engine -> formats -> blender
(-> tools, outside the package), with no circles, and what ships is only what users run.

The imports are read from the source (ast), module-level and inside functions alike: a lazy
import is still a dependency."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "addon"
# Lower layers never import higher ones. The package's top modules (register, the API, the CLI)
# belong to the Blender layer: they start it.
LAYERS = {"addon.engine": 0, "addon.formats": 1, "addon.blender": 2, "addon": 2}
LAYER_NAMES = {0: "engine", 1: "formats", 2: "blender"}
MAX_MODULE_LINES = 700


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def layer(name: str) -> int:
    for prefix in ("addon.engine", "addon.formats", "addon.blender"):
        if name == prefix or name.startswith(prefix + "."):
            return LAYERS[prefix]
    return LAYERS["addon"]


def imports(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The modules `name` imports: package modules resolved to their file's module name, others
    by their top-level name."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            for alias in node.names:
                # `from .x import y`: y is a module when such a file exists, else a name in x.
                candidate = f"{target}.{alias.name}"
                out.add(candidate if candidate in known else target)
    return out


def graph() -> dict[str, set[str]]:
    known = modules()
    return {name: {m for m in imports(name, path, known) if m in known and m != name} for name, path in known.items()}


def test_imports_run_from_engine_to_formats_to_blender():
    wrong = []
    known = modules()
    for name, path in known.items():
        for target in imports(name, path, known):
            if target in known and layer(target) > layer(name):
                wrong.append(f"{name} ({LAYER_NAMES[layer(name)]}) imports {target} ({LAYER_NAMES[layer(target)]})")
            if target.split(".")[0] == "tools":
                wrong.append(f"{name} imports the developer tool {target}")
            if target.split(".")[0] in ("bpy", "mathutils", "bmesh") and layer(name) < LAYERS["addon.blender"]:
                wrong.append(f"{name} ({LAYER_NAMES[layer(name)]}) imports {target}: only the Blender layer may")
    assert not wrong, "\n".join(wrong)


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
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


def test_no_import_circles():
    assert cycles(graph()) == []


def test_the_cycle_finder_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


@pytest.mark.parametrize("name", sorted(modules()))
def test_every_module_is_under_700_lines(name):
    lines = len(modules()[name].read_text().splitlines())
    assert lines < MAX_MODULE_LINES, f"{name} has {lines} lines: a module that long does several jobs (split it)"
