"""One-way dependencies, read from the source with `ast` (nothing is imported, so it is cheap):
no import circle anywhere in mjxlab, mjxlab.tasks and mjxlab.export, not even one hidden behind
an import inside a function; the framework imports no task and no exporter; tasks import no
exporter (export -> tasks -> mjxlab). Imports of third-party packages are not looked at."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = {"mjxlab": REPO / "mjxlab", "mjxlab.tasks": REPO / "tasks", "mjxlab.export": REPO / "export"}


def modules() -> dict[str, Path]:
    found = {}
    for package, root in PACKAGES.items():
        for path in root.rglob("*.py"):
            if "build" in path.relative_to(root).parts:
                continue
            parts = [package, *path.relative_to(root).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


def _is_type_checking(node: ast.If) -> bool:
    return "TYPE_CHECKING" in ast.unparse(node.test)


def imports_of(name: str, path: Path, known: dict[str, Path]) -> list[tuple[str, str, int, bool]]:
    """(importer, imported module, line, inside a function) of each import of a module of ours."""
    is_package = path.name == "__init__.py"
    package = name if is_package else name.rsplit(".", 1)[0]
    edges = []

    def resolve(module: str | None, level: int) -> str:
        if not level:
            return module or ""
        base = package.split(".")
        base = base[: len(base) - (level - 1)]
        return ".".join(base + ([module] if module else []))

    def visit(node: ast.AST, in_function: bool) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            return
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = resolve(node.module, node.level)
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            targets = []
        for target in targets:
            while target and target not in known:  # `import mjxlab.run.loop as x` -> that module
                target = target.rsplit(".", 1)[0] if "." in target else ""
            if target and target != name:
                edges.append((name, target, node.lineno, in_function))
        inner = in_function or isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
        for child in ast.iter_child_nodes(node):
            visit(child, inner)

    visit(ast.parse(path.read_text(), str(path)), False)
    return edges


def import_graph() -> tuple[dict[str, Path], list[tuple[str, str, int, bool]]]:
    known = modules()
    return known, [e for name, path in known.items() for e in imports_of(name, path, known)]


def cycles(edges) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    graph: dict[str, set[str]] = {}
    for a, b, *_ in edges:
        graph.setdefault(a, set()).add(b)
        graph.setdefault(b, set())
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def strongconnect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                strongconnect(w)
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
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return out


def test_the_checker_sees_a_cycle_and_a_function_local_import(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg import b\n")
    (pkg / "b.py").write_text("def f():\n    from . import a\n")
    known = {"pkg": pkg / "__init__.py", "pkg.a": pkg / "a.py", "pkg.b": pkg / "b.py"}
    edges = [e for name, path in known.items() for e in imports_of(name, path, known)]
    assert ("pkg.a", "pkg.b", 1, False) in edges and ("pkg.b", "pkg.a", 2, True) in edges
    assert cycles(edges) == [["pkg.a", "pkg.b"]]


def test_no_import_circle_not_even_behind_a_function_local_import():
    known, edges = import_graph()
    assert len(known) > 50  # the checker found the packages
    found = cycles(edges)
    detail = [f"  {known[a].relative_to(REPO)}:{line} imports {b}{' (inside a function)' if local else ''}"
              for component in found for a, b, line, local in edges if a in component and b in component]
    assert not found, "import circles (make one side stop importing the other; a function-local import only hides it):\n" + "\n".join(detail)


def test_the_framework_imports_no_task_and_tasks_import_no_exporter():
    known, edges = import_graph()

    def layer(module: str) -> str:
        return "export" if module.startswith("mjxlab.export") else "tasks" if module.startswith("mjxlab.tasks") else "mjxlab"

    allowed = {"mjxlab": {"mjxlab"}, "tasks": {"mjxlab", "tasks"}, "export": {"mjxlab", "tasks", "export"}}
    wrong = [f"  {known[a].relative_to(REPO)}:{line} ({layer(a)}) imports {b} ({layer(b)})"
             for a, b, line, _ in edges if layer(b) not in allowed[layer(a)]]
    assert not wrong, ("dependencies point export -> tasks -> mjxlab; the framework finds tasks and exporters by name "
                       "(mjxlab/registry.py):\n" + "\n".join(wrong))
