"""No import cycles between the project's modules, counting imports inside functions.

The graph is read from the source (every ``import`` and ``from … import`` anywhere in a module,
except under ``if TYPE_CHECKING:``), with the installed names of the repository's folders:
``drivers/`` is ``spray_hil.drivers``, ``virtual_bus/`` is ``spray_hil.virtual_bus``.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOTS = {"spray_hil": REPO / "spray_hil", "spray_hil.drivers": REPO / "drivers",
         "spray_hil.virtual_bus": REPO / "virtual_bus", "spray_hil.configs": REPO / "configs"}


def project_modules() -> dict[str, Path]:
    mods: dict[str, Path] = {}
    for prefix, root in ROOTS.items():
        for path in root.rglob("*.py"):
            rel = path.relative_to(root).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            mods[".".join([prefix, *parts])] = path
    return mods


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imports_of(name: str, path: Path, mods: dict[str, Path]) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]
    found: set[str] = set()

    def resolve(target: str) -> None:
        while target and target not in mods:
            target = target.rpartition(".")[0]
        if target and target != name:
            found.add(target)

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            for alias in node.names:
                resolve(alias.name)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            for alias in node.names:
                full = f"{base}.{alias.name}"
                resolve(full if full in mods else base)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return found


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def test_graph_sees_function_level_imports(tmp_path: Path) -> None:
    assert find_cycles({"a": {"b"}, "b": {"a"}, "c": set()}) == [["a", "b"]]
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from spray_hil.errors import ConfigError\n"
                     "if TYPE_CHECKING:\n    import spray_hil.config\n")
    mods = {"probe": probe, "spray_hil.errors": probe, "spray_hil.config": probe}
    assert imports_of("probe", probe, mods) == {"spray_hil.errors"}


def test_no_import_cycles_between_project_modules() -> None:
    mods = project_modules()
    graph = {name: imports_of(name, path, mods) for name, path in mods.items()}
    assert find_cycles(graph) == []


def test_the_tests_import_the_real_package_not_a_namespace() -> None:
    """tests/spray_hil has no __init__.py: without pytest's ``pythonpath`` it shadowed the package's __init__."""
    import spray_hil

    assert spray_hil.__file__ is not None and spray_hil.__file__.endswith("__init__.py")
    assert spray_hil.__version__
