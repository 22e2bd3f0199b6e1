"""The seam between the framework and its domains, checked on the source itself.

- No file in toil/ names a domain, in code or in comments and docstrings: what a domain
  offers comes through toil/domain.py, so toil/ never needs to.
- No domain imports `toil.algorithms` (domains build on the seam, not on an algorithm).
- toil/domain.py imports nothing from toil but the records and errors.
- The project's modules (toil, domains, scripts) import each other one way: no cycle, counting
  imports inside functions too (a lazy import still ties the two modules together).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("toil", "domains", "scripts")
# whole words, so "handler" or "handle" are not a hand
DOMAIN_WORDS = re.compile(r"airplane|quadrotor|\bmanip|\bhands?\b", re.IGNORECASE)


def module_files() -> dict[str, Path]:
    mods = {}
    for top in PACKAGES:
        for path in sorted((ROOT / top).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = path
    return mods


MODULES = module_files()


def _owner(name: str) -> str | None:
    """The project module a dotted import name refers to (its longest known prefix)."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def imports_of(name: str) -> set[str]:
    """Project modules `name` imports anywhere in its file (top level, functions, branches)."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            # `from pkg import mod` imports the submodule; `from mod import name` the module
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        else:
            continue
        found |= {owner for t in targets if (owner := _owner(t)) is not None}
    found.discard(name)
    return found


def import_graph() -> dict[str, set[str]]:
    return {name: imports_of(name) for name in MODULES}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), or a self-import."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_graph_sees_function_level_and_relative_imports():
    graph = import_graph()
    assert "toil.domain" in graph["toil.settings"]  # a top-level import
    lazy = [m for m, deps in graph.items() for node in ast.walk(ast.parse(MODULES[m].read_text()))
            if isinstance(node, ast.FunctionDef) for inner in ast.walk(node)
            if isinstance(inner, ast.ImportFrom) and inner.module == "toil.oracle_store" and m != "toil.oracle_store"]
    assert lazy and all("toil.oracle_store" in graph[m] for m in lazy)  # imports inside functions count


def test_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_among_the_projects_modules():
    graph = import_graph()
    found = cycles(graph)
    detail = [" <-> ".join(c) + ": " + ", ".join(f"{a} -> {b}" for a in c for b in sorted(graph[a]) if b in c)
              for c in found]
    assert not found, "import cycles:\n" + "\n".join(detail)


def test_no_domain_imports_the_algorithms():
    graph = import_graph()
    bad = {m: sorted(d for d in deps if d.startswith("toil.algorithms")) for m, deps in graph.items()
           if m.startswith("domains.")}
    assert not {m: d for m, d in bad.items() if d}


def test_the_seam_imports_only_records_and_errors():
    assert imports_of("toil.domain") <= {"toil.types", "toil.errors"}


@pytest.mark.parametrize("path", sorted((ROOT / "toil").rglob("*.py")), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_file_in_toil_names_a_domain(path):
    hits = [f"{path.relative_to(ROOT)}:{i}: {line.strip()}"
            for i, line in enumerate(path.read_text().splitlines(), 1) if DOMAIN_WORDS.search(line)]
    assert not hits, "domain knowledge in toil/ (say it generically, or move it to domains/):\n" + "\n".join(hits)


def test_the_domain_word_check_is_whole_words():
    assert DOMAIN_WORDS.search("the Airplane's NLP") and DOMAIN_WORDS.search("the hand's features")
    assert DOMAIN_WORDS.search("domains.manip.oracle") and DOMAIN_WORDS.search("a QUADROTOR")
    assert not DOMAIN_WORDS.search("signal handlers handle it") and not DOMAIN_WORDS.search("shandy")
