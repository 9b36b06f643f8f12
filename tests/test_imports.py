"""The package's modules: each imports on its own, and no two import each other (not even lazily, inside a
function; imports under ``if TYPE_CHECKING:`` are for annotations only and do not count)."""

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "scemos_jax"


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(PACKAGE.rglob("*.py")):
        parts = p.relative_to(PACKAGE.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


def _imports(path: Path, modules: dict) -> set[str]:
    """The package modules ``path`` imports anywhere in its code (top level or inside functions)."""
    found: set[str] = set()

    class Visitor(ast.NodeVisitor):
        def visit_If(self, node):
            test = node.test
            if getattr(test, "id", getattr(test, "attr", None)) == "TYPE_CHECKING":
                for n in node.orelse:
                    self.visit(n)
                return
            self.generic_visit(node)

        def visit_Import(self, node):
            found.update(a.name for a in node.names)

        def visit_ImportFrom(self, node):
            if node.module and node.level == 0:
                found.add(node.module)
                found.update(f"{node.module}.{a.name}" for a in node.names)

    Visitor().visit(ast.parse(path.read_text()))
    return {m for m in found if m in modules and m != "scemos_jax"}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    modules = _modules()
    graph = {m: _imports(p, modules) - {m} for m, p in modules.items()}
    assert "scemos_jax.data.windows" in graph["scemos_jax.data.format"]  # the graph sees real imports
    assert _cycles(graph) == []
    # and the check does find a cycle when there is one
    assert _cycles({**graph, "scemos_jax.data.windows": graph["scemos_jax.data.windows"] | {"scemos_jax.data.format"}})


def test_every_module_imports_on_its_own():
    """Each module imported into an interpreter that holds no other module of the package."""
    names = sorted(m for m in _modules() if m != "scemos_jax")
    script = (
        f"import importlib, sys\nnames = {names!r}\nfor name in names:\n"
        "    for m in [m for m in sys.modules if m == 'scemos_jax' or m.startswith('scemos_jax.')]:\n"
        "        del sys.modules[m]\n"
        "    importlib.import_module(name)\n"
        "print('imported', len(names))\n"
    )
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"imported {len(names)}" in res.stdout
