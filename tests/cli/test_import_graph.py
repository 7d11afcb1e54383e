"""The import graph of prefeval/, service/, workers/ and cli/: no circle anywhere, and no
import from a lower layer to a higher one. Every import counts, at module level, inside a
function or under TYPE_CHECKING, since an import inside a function only hides a circle until
it runs."""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from tests.samples import ROOT

LAYERS = ("prefeval", "service", "workers", "cli")
"""Lowest first: a module imports its own layer or lower ones (docs/design.md)."""


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(path): path for layer in LAYERS for path in sorted((ROOT / layer).rglob("*.py"))}


def imported(name: str, path: Path, known: set[str]) -> set[str]:
    """The modules of ours that ``name`` (at ``path``) imports anywhere in its text."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package, one level up per extra dot
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            # ``from a import b`` imports the module a.b where there is one, else a's name b
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base for alias in node.names]
        else:
            continue
        for target in targets:
            while target and target not in known:  # ``import a.b.c`` of a name inside a module
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def import_graph() -> dict[str, set[str]]:
    found = modules()
    known = set(found)
    return {name: imported(name, path, known) for name, path in found.items()}


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One circle per strongly connected component of more than one module, as the path
    a → … → a, so a failure names the modules to untangle."""
    names = sorted(graph)
    index = {name: i for i, name in enumerate(names)}
    edges = [(index[a], index[b]) for a in names for b in graph[a]]
    rows, cols = (np.array(side, dtype=np.int64) for side in zip(*edges, strict=True)) if edges else ([], [])
    adjacency = csr_matrix((np.ones(len(edges)), (rows, cols)), shape=(len(names), len(names)))
    _count, labels = connected_components(adjacency, directed=True, connection="strong")
    components = {}
    for name in names:
        components.setdefault(labels[index[name]], set()).add(name)
    return [_circle_in(graph, c) for c in sorted(components.values(), key=min) if len(c) > 1]


def _circle_in(graph: dict[str, set[str]], component: set[str]) -> list[str]:
    """The shortest path from the component's first module back to itself, inside it."""
    start = min(component)
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for nxt in sorted(graph[node] & component):
                if nxt == start:
                    return [*paths[node], start]
                if nxt not in paths:
                    paths[nxt] = [*paths[node], nxt]
                    following.append(nxt)
        frontier = following
    raise AssertionError(f"{sorted(component)} is not strongly connected")


def test_no_import_circle_anywhere():
    found = circles(import_graph())
    assert not found, "import circles: " + "; ".join(" → ".join(c) for c in found)


def test_no_layer_imports_a_higher_one():
    rank = {layer: i for i, layer in enumerate(LAYERS)}
    upward = [
        f"{a} → {b}" for a, targets in sorted(import_graph().items()) for b in sorted(targets)
        if rank[b.split(".")[0]] > rank[a.split(".")[0]]
    ]
    assert not upward, "imports of a higher layer: " + "; ".join(upward)


FOUNDATION = ("service.settings", "service.errors", "service.vocabulary")
"""The rooms of service/ that every other may import; they import none (docs/design.md)."""


def _in(name: str, rooms: tuple[str, ...]) -> bool:
    """Whether module ``name`` is one of ``rooms`` or inside one (a room is a module or a package)."""
    return any(name == room or name.startswith(room + ".") for room in rooms)


def _outside(graph: dict[str, set[str]], room: str, allowed: tuple[str, ...]) -> list[str]:
    """The imports of service/ by the modules of ``room`` that are neither in it nor ``allowed``."""
    return sorted(
        f"{a} → {b}" for a in graph if _in(a, (room,)) for b in graph[a]
        if b.startswith("service.") and not _in(b, (room, *allowed))
    )


def test_the_rooms_of_service_keep_to_their_jobs():
    """store, render, tracking, queue, inputs < context, studies < read < the use cases < api."""
    graph = import_graph()
    for name in FOUNDATION:
        assert not _outside(graph, name, ()), f"{name} imports nothing of service/"
    assert not _outside(graph, "service.store", FOUNDATION), "the store imports nothing above it but the foundation"
    assert not _outside(graph, "service.render", FOUNDATION), "drawing reads no SQL and talks to no MLflow"
    assert not _outside(graph, "service.tracking", FOUNDATION), "the MLflow client draws nothing and reads no SQL"
    assert not _outside(graph, "service.queue", FOUNDATION), "the Celery app holds no SQL (service.dispatch does)"
    assert not _outside(graph, "service.inputs", FOUNDATION), "the input contract needs no MLflow client or store"
    # The read model reads the store, draws the report with render, and finds studies by name
    # and builds their worlds through service.studies; it writes nothing and serves nothing.
    read = _outside(graph, "service.read", (*FOUNDATION, "service.store", "service.render", "service.studies"))
    assert not read, f"the read model imports a use case, the MLflow client or the API: {read}"
    assert not _outside(graph, "service.studies", (*FOUNDATION, "service.store", "service.queue")), (
        "service.studies, which the read model uses, imports no other use case"
    )
    # What an entry point runs on: the store, and the queue and the MLflow client it opens.
    assert not _outside(graph, "service.context", (*FOUNDATION, "service.store", "service.queue", "service.tracking"))
    http = sorted(f"{a} → {b}" for a in graph if not _in(a, ("service.api",)) and a.startswith("service")
                  for b in graph[a] if _in(b, ("service.api",)))
    assert not http, f"only the API imports the API: {http}"


def test_a_room_that_imports_above_itself_is_named():
    graph = {"service.store.db": {"service.settings", "service.jobs"}, "service.store.models": {"service.store.db"}}
    assert _outside(graph, "service.store", FOUNDATION) == ["service.store.db → service.jobs"]


def test_the_graph_sees_function_level_imports_and_the_solution_layering():
    graph = import_graph()
    assert {"prefeval.planning", "prefeval.least_ideal"} <= graph["prefeval.solution"]
    assert "prefeval.planning" in graph["prefeval.least_ideal"]
    assert not {"prefeval.solution", "prefeval.least_ideal"} & graph["prefeval.planning"]
    assert "prefeval.kernels" in graph["prefeval.planning"]  # imported inside a function only


def _comments(source: str) -> tuple[dict[int, str], set[int]]:
    """(line → the text of its comment, the lines that hold nothing but a comment)."""
    comments: dict[int, str] = {}
    code: set[int] = set()
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            comments[token.start[0]] = token.string
        elif token.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT, tokenize.ENDMARKER):
            code.update(range(token.start[0], token.end[0] + 1))
    return comments, set(comments) - code


def _a_reason(comment: str) -> bool:
    """A comment that says something, not only ``noqa`` or ``type: ignore``."""
    text = re.sub(r"noqa(:\s*[A-Z]+[0-9]+(,\s*[A-Z]+[0-9]+)*)?|type:\s*ignore(\[[^]]*\])?", "", comment)
    return bool(re.search(r"\w", text))


def _type_checking(node: ast.AST) -> bool:
    """An ``if TYPE_CHECKING:`` (or ``typing.TYPE_CHECKING``) block."""
    if not isinstance(node, ast.If):
        return False
    test = node.test
    name = test.id if isinstance(test, ast.Name) else test.attr if isinstance(test, ast.Attribute) else None
    return name == "TYPE_CHECKING"


def unexplained_imports(source: str) -> list[int]:
    """The lines of imports inside functions (not under ``if TYPE_CHECKING:``) that give no
    reason: a comment on their line or a comment line right above. Adjacent imports share the
    reason of the first (one comment above a group of them)."""
    comments, comment_lines = _comments(source)

    def explained(node: ast.stmt) -> bool:
        above = node.lineno - 1
        return any(_a_reason(comments[line]) for line in (node.lineno, above)
                   if line in comments and (line == node.lineno or line in comment_lines))

    found: list[int] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        in_function = in_function or isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
        fields = ("orelse",) if _type_checking(node) else ("body", "orelse", "finalbody", "handlers")
        for field in fields:
            statements = getattr(node, field, None)
            if not isinstance(statements, list):
                continue
            reason = False  # the reason of the run of imports this statement continues
            for statement in statements:
                if in_function and isinstance(statement, ast.Import | ast.ImportFrom):
                    reason = reason or explained(statement)
                    if not reason:
                        found.append(statement.lineno)
                else:
                    reason = False
                visit(statement, in_function)

    visit(ast.parse(source), False)
    return found


def test_every_import_inside_a_function_says_why():
    """An import inside a function hides what a module needs; the only ones kept are lazy on
    purpose (torch, matplotlib, mlflow, scipy.stats, pyarrow out of processes that do not need
    them; `prefeval --help` fast), each with its reason."""
    bare = [
        f"{path.relative_to(ROOT)}:{line}"
        for layer in ("service", "workers", "cli") for path in sorted((ROOT / layer).rglob("*.py"))
        for line in unexplained_imports(path.read_text())
    ]
    assert not bare, "imports inside functions without a comment saying why: " + ", ".join(bare)


def test_the_import_check_finds_an_unexplained_import():
    source = (
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    import torch\n"
        "def f():\n    import json\n"
        "def g():\n    # torch: loaded on first use\n    import torch\n\n    import numpy\n"
        "def h():\n    import os  # noqa: F401\n"
        "def k():\n    import re  # re: lazy for a reason\n    x = 1\n    import io\n"
        "def m():\n    if TYPE_CHECKING:\n        import abc\n    else:\n        import csv\n"
    )
    assert unexplained_imports(source) == [5, 12, 16, 21]


def test_a_circle_is_named():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert circles(graph) == [["a", "b", "c", "a"]]
