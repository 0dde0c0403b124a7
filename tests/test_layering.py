"""The one-way data flow of the package, held by its imports (function-local ones included)."""

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).parents[1] / "src" / "roboflow4d"


def _module_name(path: Path) -> str:
    parts = path.relative_to(SRC.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports() -> dict[str, set[str]]:
    """Every roboflow4d module -> the roboflow4d modules it imports anywhere in its file."""
    modules = {_module_name(p): p for p in SRC.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the package, up node.level - 1 levels
                    parts = package.split(".")
                    base = ".".join(parts[:len(parts) - node.level + 1] + ([base] if base else []))
                targets = [f"{base}.{alias.name}" for alias in node.names] + [base]
            else:
                continue
            found |= {t for t in targets if t in modules and t != name}
        graph[name] = found
    return graph


GRAPH = _imports()


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, result, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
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
                result.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return result


def test_the_package_has_no_import_cycles():
    # a package's __init__ that re-exports its modules is not a cycle of theirs
    graph = {m: {t for t in targets if not m.startswith(t + ".")} for m, targets in GRAPH.items()}
    assert _cycles(graph) == []


@pytest.mark.parametrize(("importer", "forbidden"), [
    ("roboflow4d.envs", ("roboflow4d.data", "roboflow4d.model", "roboflow4d.policy", "roboflow4d.loop")),
    ("roboflow4d.model", ("roboflow4d.envs", "roboflow4d.policy", "roboflow4d.loop", "roboflow4d.cli")),
    ("roboflow4d.policy", ("roboflow4d.envs", "roboflow4d.loop", "roboflow4d.cli")),
    ("roboflow4d.data", ("roboflow4d.model", "roboflow4d.policy", "roboflow4d.loop", "roboflow4d.cli")),
    ("roboflow4d", ("roboflow4d.cli",)),
])
def test_the_layers_import_only_downstream(importer, forbidden):
    broken = sorted(f"{m} imports {t}" for m, targets in GRAPH.items()
                    if (m == importer or m.startswith(importer + "."))
                    and m != "roboflow4d.cli" and not m.startswith("roboflow4d.cli.")
                    for t in targets if any(t == f or t.startswith(f + ".") for f in forbidden))
    assert broken == []


def test_the_walk_sees_function_local_imports():
    assert "roboflow4d.model.config" in GRAPH["roboflow4d.cli.train"]  # imported inside a command's function
