"""The layers, read from the source's imports (ast, nothing imported):

- learning/ reaches the hardware only through the gymnasium layer (robot_app.env) and the HAL
  registry: no module under robot_app/learning/ imports robot_app.hal* or robot_app.hil, at
  module level or inside a function;
- robot_app's modules import one another without a loop (module-level imports; those under
  `if TYPE_CHECKING:` do not run, so they do not count).
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[2] / "robot_app"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _absolute(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    """The module an ImportFrom names, relative imports resolved against `module`."""
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imported_names(path: Path, *, module_level_only: bool, source: str | None = None) -> set[str]:
    """Every name an import in `path` (or in `source`, read as if it were that file) brings
    in: "a.b" for `import a.b`; for `from a import b`, "a.b" when a/b is a module, else "a".
    module_level_only: skip imports inside functions and classes, and those under
    `if TYPE_CHECKING:`."""
    module = module_name(path)
    is_package = path.name == "__init__.py"
    found: set[str] = set()

    def visit(nodes: list[ast.stmt]) -> None:
        for node in nodes:
            if isinstance(node, ast.Import):
                found.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                source = _absolute(node, module, is_package)
                for alias in node.names:
                    name = f"{source}.{alias.name}"
                    found.add(name if name in MODULES else source)
            elif isinstance(node, ast.If) and _is_type_checking(node.test):
                if module_level_only:
                    visit(node.orelse)
                else:
                    visit(node.body + node.orelse)
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                if not module_level_only:
                    visit(node.body)
            else:  # if / try / with / for blocks at this level run with the module
                for field in ("body", "orelse", "finalbody", "handlers"):
                    children = getattr(node, field, None) or []
                    visit([c for c in children if isinstance(c, ast.stmt)] +
                          [s for h in children if isinstance(h, ast.ExceptHandler)
                           for s in h.body])

    visit(ast.parse(path.read_text() if source is None else source, str(path)).body)
    return found


def test_learning_imports_nothing_from_the_hardware_layer():
    forbidden = ("robot_app.hal", "robot_app.hil")
    offenders = sorted(
        f"{module} imports {name}"
        for module, path in MODULES.items() if module.startswith("robot_app.learning")
        for name in imported_names(path, module_level_only=False)
        if any(name == f or name.startswith(f + ".") for f in forbidden))
    assert not offenders, ("learning/ must build arms through robot_app.env (make_arm) and the "
                           "HAL registry, not import the hardware layer:\n" + "\n".join(offenders))


def test_the_checker_sees_function_level_relative_and_type_checking_imports():
    # The check above is only as good as its parser: a nested import must be found.
    probe = PACKAGE / "learning" / "probe.py"  # read from `source`, never written
    source = ("import os\n"
              "def f():\n    from robot_app.hal.can.simulated import simulated_can_arm\n"
              "class C:\n    def g(self):\n        from ..hil import run_hil_session\n"
              "if TYPE_CHECKING:\n    import robot_app.hal.base\n"
              "try:\n    from . import workers\nexcept ImportError:\n    pass\n")
    names = imported_names(probe, module_level_only=False, source=source)
    assert {"robot_app.hal.can.simulated", "robot_app.hil", "robot_app.hal.base",
            "robot_app.learning.workers"} <= names
    assert imported_names(probe, module_level_only=True, source=source) == {
        "os", "robot_app.learning.workers"}


def module_graph() -> dict[str, set[str]]:
    """module -> the robot_app modules its module-level imports run (a name is resolved to the
    deepest module it names; a package's own children are not edges of their parent)."""
    graph: dict[str, set[str]] = {}
    for module, path in MODULES.items():
        edges = set()
        for name in imported_names(path, module_level_only=True):
            while name and name not in MODULES:
                name = name.rpartition(".")[0]
            if name and name != module:
                edges.add(name)
        graph[module] = edges
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str]:
    """One import loop in graph (as a path a -> ... -> a), or [] when there is none."""
    done: set[str] = set()
    stack: list[str] = []
    on_stack: set[str] = set()

    def visit(node: str) -> list[str]:
        stack.append(node)
        on_stack.add(node)
        for target in sorted(graph.get(node, ())):
            if target in on_stack:
                return stack[stack.index(target):] + [target]
            if target not in done:
                found = visit(target)
                if found:
                    return found
        stack.pop()
        on_stack.discard(node)
        done.add(node)
        return []

    for node in sorted(graph):
        if node not in done:
            cycle = visit(node)
            if cycle:
                return cycle
    return []


def test_robot_app_has_no_import_loop():
    cycle = find_cycle(module_graph())
    assert not cycle, "import loop: " + " -> ".join(cycle)


def test_the_loop_finder_finds_a_loop_and_accepts_a_tree():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) == []
