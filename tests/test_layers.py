"""The layers of docs/DESIGN.md ("Layers") hold in the code.

The table is read from docs/DESIGN.md itself, so the map a newcomer reads and the rule this
file enforces are one text. Every import of a jaxtrack module, at module level or inside a
function (``if TYPE_CHECKING:`` blocks excepted: they never run), must go to the importer's
own layer or to one its row names; every module of ``jaxtrack/`` must be in the table; the
import graph of all modules has no cycle; and at most three imports of jaxtrack modules sit
inside functions, each with a comment that says why. The detectors are tested on known-bad
input first.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "jaxtrack"
DESIGN = ROOT / "docs" / "DESIGN.md"
#: The most imports of jaxtrack modules inside functions (each with its reason).
MAX_INNER_IMPORTS = 3


def layer_table(text: str) -> tuple[dict[str, str], dict[str, set[str]]]:
    """``(module -> layer, layer -> the layers it may import)`` from the Markdown table
    under "## Layers"; "every layer" allows all of them."""
    section = text.split("\n## Layers\n", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| ")][1:]
    layer_of: dict[str, str] = {}
    allowed: dict[str, set[str]] = {}
    order: list[str] = []
    for row in rows:
        layer, modules, imports = (cell.strip() for cell in row.strip("|").split("|"))
        order.append(layer)
        for module in re.findall(r"`([\w.]+)`", modules):
            assert module not in layer_of, f"{module} is in two layers"
            layer_of[module] = layer
        allowed[layer] = (
            set(order) if imports == "every layer" else {x.strip() for x in imports.split(",")}
        )
    for layer in allowed:
        allowed[layer] = {x for x in allowed[layer] if x in order} | {layer}
    return layer_of, allowed


def module_names(package: Path) -> dict[str, Path]:
    """Dotted name (``jaxtrack.rl.td3``) -> file, for every module of the package."""
    out = {}
    for path in sorted(package.rglob("*.py")):
        parts = list(path.relative_to(package.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def imports(source: str, name: str, is_package: bool, known: set[str]) -> list[tuple]:
    """``(target module, line, inside a function, the line's text and the one above)`` for
    each import of a jaxtrack module in ``source`` (the module ``name``)."""
    tree = ast.parse(source)
    lines = source.splitlines()
    in_function = {
        id(node)
        for f in ast.walk(tree)
        if isinstance(f, ast.FunctionDef | ast.AsyncFunctionDef)
        for node in ast.walk(f)
    }
    type_checking = {
        id(node)
        for block in ast.walk(tree)
        if isinstance(block, ast.If) and "TYPE_CHECKING" in ast.unparse(block.test)
        for node in ast.walk(block)
    }

    def resolve(dotted: str) -> str | None:
        while dotted and dotted not in known:
            dotted = dotted.rpartition(".")[0]
        return dotted or None

    out = []
    for node in ast.walk(tree):
        if id(node) in type_checking:
            continue
        targets: list[str | None] = []
        if isinstance(node, ast.Import):
            targets = [resolve(a.name) for a in node.names if a.name.startswith("jaxtrack")]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = name.split(".") if is_package else name.split(".")[:-1]
                parts = parts[: len(parts) - (node.level - 1)]
                base = ".".join(parts + ([base] if base else []))
            if base.startswith("jaxtrack"):
                targets = [resolve(f"{base}.{a.name}") for a in node.names]
        if not targets:
            continue
        context = "\n".join(lines[max(0, node.lineno - 2) : node.lineno])
        for target in targets:
            if target and target != "jaxtrack" and target != name:
                out.append((target, node.lineno, id(node) in in_function, context))
    return out


def layer_key(dotted: str) -> str:
    """The name the table uses: the first part under ``jaxtrack`` (a package is one)."""
    return dotted.split(".")[1]


def violations(graph: dict[str, list[tuple]], layer_of: dict, allowed: dict) -> list[str]:
    """Every import that leaves its layer's allowed set."""
    bad = []
    for module, edges in graph.items():
        if module == "jaxtrack":  # the package's lazy door (PEP 562): it imports nothing
            continue
        mine = layer_of[layer_key(module)]
        for target, line, _, _ in edges:
            theirs = layer_of[layer_key(target)]
            if theirs not in allowed[mine]:
                bad.append(f"{module}:{line} ({mine}) imports {target} ({theirs})")
    return bad


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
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


def import_graph(package: Path) -> dict[str, list[tuple]]:
    names = module_names(package)
    return {
        name: imports(path.read_text(), name, path.name == "__init__.py", set(names))
        for name, path in names.items()
    }


def dependency_sets(graph: dict[str, list[tuple]]) -> dict[str, set[str]]:
    """Module -> the modules it imports. A package's ``__init__`` importing its own parts is
    not a cycle with them (they import the parts, not the package)."""
    return {
        m: {t for t, *_ in edges if not t.startswith(m + ".") and not m.startswith(t + ".")}
        for m, edges in graph.items()
    }


@pytest.fixture(scope="module")
def table() -> tuple[dict[str, str], dict[str, set[str]]]:
    return layer_table(DESIGN.read_text())


@pytest.fixture(scope="module")
def graph() -> dict[str, list[tuple]]:
    return import_graph(PACKAGE)


def test_the_detectors_find_known_bad_imports(tmp_path):
    text = (
        "# x\n\n## Layers\n\n| layer | modules | imports from |\n|---|---|---|\n"
        "| low | `a` | (nothing) |\n| high | `b` `c` | low |\n\n## Next\n"
    )
    layer_of, allowed = layer_table(text)
    assert layer_of == {"a": "low", "b": "high", "c": "high"}
    assert allowed == {"low": {"low"}, "high": {"low", "high"}}
    package = tmp_path / "jaxtrack"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("def f():\n    from jaxtrack import b\n")
    (package / "b.py").write_text("from . import c\nfrom jaxtrack.a import f\n")
    (package / "c.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from jaxtrack import a\n"
        "import jaxtrack.b\n"
    )
    g = import_graph(package)
    assert violations(g, layer_of, allowed) == ["jaxtrack.a:2 (low) imports jaxtrack.b (high)"]
    assert [e[:3] for e in g["jaxtrack.a"]] == [("jaxtrack.b", 2, True)]
    assert sorted(cycles(dependency_sets(g))) == [["jaxtrack.a", "jaxtrack.b", "jaxtrack.c"]]


def test_every_module_is_in_the_table(table):
    layer_of, _ = table
    present = {layer_key(m) for m in module_names(PACKAGE) if m != "jaxtrack"}
    assert sorted(present - set(layer_of)) == [], "modules missing from docs/DESIGN.md, Layers"
    assert sorted(set(layer_of) - present) == [], "docs/DESIGN.md, Layers names missing modules"


def test_every_import_keeps_to_its_layer(table, graph):
    assert violations(graph, *table) == []


def test_the_import_graph_has_no_cycle(graph):
    assert cycles(dependency_sets(graph)) == []


def test_few_imports_inside_functions_each_with_its_reason(graph):
    inner = [(m, line, context) for m, edges in graph.items() for _, line, i, context in edges if i]
    where = [f"{m}:{line}" for m, line, _ in inner]
    assert len(inner) <= MAX_INNER_IMPORTS, where
    unexplained = [f"{m}:{line}" for m, line, context in inner if "#" not in context]
    assert unexplained == [], "an import inside a function needs a comment saying why"
