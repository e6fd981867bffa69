"""What a module imports, read from its source (every `import`, also those inside functions), for the wall tests."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def module_name(path: Path) -> str:
    """The dotted name of a source file under the repository root (ldm_core/x/y.py → ldm_core.x.y)."""
    parts = path.resolve().relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path, eager_only: bool = False) -> set[str]:
    """The absolute names of every module `path` imports (relative imports resolved; `from a import b` gives `a`
    and `a.b`, which may name an attribute rather than a module). `eager_only`: only the imports that run when the
    module is imported (not those inside functions or under `if TYPE_CHECKING:`)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module_name(path).rsplit(".", 1)[0] if path.name != "__init__.py" else module_name(path)
    out: set[str] = set()
    for node in _eager_nodes(tree.body) if eager_only else ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            out.add(base)
            out.update(f"{base}.{alias.name}" for alias in node.names)
    return out


def sources(folder: str) -> list[Path]:
    """The Python files under `folder` (relative to the repository root)."""
    return sorted((ROOT / folder).rglob("*.py"))


def _eager_nodes(body: list[ast.stmt]) -> list[ast.AST]:
    """The statements of a module body that run at import time, descending into try/if blocks (but not into
    `if TYPE_CHECKING:`), functions and classes excluded (a class body runs, but imports nothing here)."""
    out: list[ast.AST] = []
    for node in body:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            continue
        if isinstance(node, (ast.If, ast.Try)):
            blocks = [node.body, node.orelse] + (
                [h.body for h in node.handlers] + [node.finalbody] if isinstance(node, ast.Try) else []
            )
            for block in blocks:
                out += _eager_nodes(block)
        else:
            out.append(node)
    return out


def import_graph(folder: str) -> dict[str, set[str]]:
    """module → the modules of `folder` it imports (every import, also inside functions), by dotted name."""
    mods = {module_name(p): p for p in sources(folder)}
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        for imported in imports_of(path):
            target = imported if imported in mods else imported.rpartition(".")[0]
            if target in mods and target != name and not name.startswith(target + "."):  # not its own package
                graph[name].add(target)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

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
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out
