"""The physics package's imports: no circles, nothing from the floors above, and a face without JAX."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PHYSICS = Path(__file__).resolve().parents[1] / "physics"
UPPER = ("profiles", "author", "runtime")


def _module_name(path: Path) -> str:
    return "physics" if path.name == "__init__.py" else f"physics.{path.stem}"


def _is_type_checking(node: ast.If) -> bool:
    return isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"


def _imports(tree: ast.Module, top_level: bool) -> set[str]:
    """The physics modules and upper packages a module's `tree` imports (at module level only, or anywhere)."""
    package = "physics"
    found: set[str] = set()
    nodes = list(tree.body) if top_level else list(ast.walk(tree))
    while nodes:
        node = nodes.pop()
        if top_level and isinstance(node, ast.If) and not _is_type_checking(node):
            nodes.extend([*node.body, *node.orelse])
        elif top_level and isinstance(node, ast.Try):
            nodes.extend([*node.body, *node.orelse, *node.finalbody, *(s for h in node.handlers for s in h.body)])
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = f"{package}.{base}" if base else package
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                # `from physics import x`: the submodule x where there is one, else a name of the face.
                found.add(sub if base == package and (PHYSICS / f"{alias.name}.py").exists() else base)
    return {n for n in found if n.split(".")[0] in ("physics", *UPPER)}


def _graph(top_level: bool) -> dict[str, set[str]]:
    graph = {}
    for path in sorted(PHYSICS.glob("*.py")):
        graph[_module_name(path)] = _imports(ast.parse(path.read_text()), top_level)
    return graph


def assert_no_circles(graph: dict[str, set[str]]) -> None:
    """Depth-first search of a module -> imported modules graph; raises naming the first circle found."""
    done: set[str] = set()

    def visit(name: str, path: tuple[str, ...]) -> None:
        if name in path:
            raise AssertionError("import circle: " + " -> ".join((*path[path.index(name) :], name)))
        if name in done:
            return
        for dep in sorted(graph.get(name, ())):
            visit(dep, (*path, name))
        done.add(name)

    for name in sorted(graph):
        visit(name, ())


def test_physics_has_no_import_circles():
    graph = _graph(top_level=True)
    assert_no_circles(graph)


def test_physics_imports_nothing_above_it():
    upward = {
        name: sorted(d for d in deps if d.split(".")[0] in UPPER) for name, deps in _graph(top_level=False).items()
    }
    assert {name: deps for name, deps in upward.items() if deps} == {}


def test_the_face_and_the_registry_load_no_jax():
    code = (
        "import sys, physics, physics.registry, physics.kind, physics.errors;print(physics.KINDS, 'jax' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split()[-1] == "False", out


AUTHOR = PHYSICS.parent / "author"


def _author_module(path: Path) -> tuple[str, str]:
    """`(module name, its package)` of a file under author/."""
    parts = path.relative_to(AUTHOR.parent).with_suffix("").parts
    if parts[-1] == "__init__":
        return ".".join(parts[:-1]), ".".join(parts[:-1])
    return ".".join(parts), ".".join(parts[:-1])


def _author_imports(tree: ast.Module, package: str, modules: set[str]) -> set[str]:
    """The author modules a module imports anywhere (lazy imports in functions included), except under
    `if TYPE_CHECKING:`."""
    found: set[str] = set()
    nodes: list[ast.AST] = [tree]
    while nodes:
        node = nodes.pop()
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*up, base]) if base else ".".join(up)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.add(sub if sub in modules else base)
        nodes.extend(ast.iter_child_nodes(node))
    return {n for n in found if n in modules}


def test_author_has_no_import_circles():
    """Not even through lazy imports: a circle held together by an import inside a function is still one."""
    paths = sorted(AUTHOR.rglob("*.py"))
    names = {p: _author_module(p) for p in paths}
    modules = {name for name, _ in names.values()}
    graph = {name: _author_imports(ast.parse(p.read_text()), pkg, modules) - {name} for p, (name, pkg) in names.items()}
    # A package's face importing its own modules is how a face works, not a circle.
    graph = {name: {d for d in deps if not name.startswith(d + ".")} for name, deps in graph.items()}
    assert_no_circles(graph)
