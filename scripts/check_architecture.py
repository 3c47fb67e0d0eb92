"""Architecture limits of the package, as a table: import cycles (function-local imports
included), modules over --max-lines lines, functions over --max-function-lines lines.

    .venv/bin/python scripts/check_architecture.py            # exit 1 if a limit is broken
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "endomd_batch"
MAX_MODULE_LINES = 350  # issue 23 (400 before)
MAX_FUNCTION_LINES = 60


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(tree: ast.AST, this: str, modules: set[str]) -> set[str]:
    """Package modules this module imports anywhere (module level or inside functions). An
    `import a.b.c` or `from a.b import c` names the deepest existing module; a package's
    __init__ counts only when imported itself."""
    out: set[str] = set()
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = this.split(".")[: -node.level]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            names = [f"{mod}.{a.name}" for a in node.names] + [mod]
        for n in names:
            if not n.startswith(PACKAGE):
                continue
            while n and n not in modules:
                n = n.rpartition(".")[0]
            if n and n != this:
                out.add(n)
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []
    sys.setrecursionlimit(10000)

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def scan(max_lines: int = MAX_MODULE_LINES, max_function_lines: int = MAX_FUNCTION_LINES
         ) -> tuple[int, list[list[str]], list[tuple[int, str]], list[tuple[int, str]]]:
    """(modules read, import cycles, modules over max_lines, functions over max_function_lines)."""
    files = sorted((ROOT / PACKAGE).rglob("*.py"))
    modules = {module_name(p) for p in files}
    graph: dict[str, set[str]] = {}
    long_modules, long_functions = [], []
    for p in files:
        text = p.read_text(encoding="utf-8")
        tree = ast.parse(text)
        name = module_name(p)
        # a package's __init__ importing its own submodules is not a cycle of concern
        graph[name] = {m for m in imported_modules(tree, name, modules)
                       if not (p.name == "__init__.py" and m.startswith(name + "."))}
        n_lines = len(text.splitlines())
        if n_lines > max_lines:
            long_modules.append((n_lines, str(p.relative_to(ROOT))))
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > max_function_lines:
                    long_functions.append((length, f"{p.relative_to(ROOT)}:{node.lineno} {node.name}"))
    return len(files), cycles(graph), long_modules, long_functions


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-lines", type=int, default=MAX_MODULE_LINES)
    ap.add_argument("--max-function-lines", type=int, default=MAX_FUNCTION_LINES)
    args = ap.parse_args()
    n_files, found, long_modules, long_functions = scan(args.max_lines, args.max_function_lines)
    print(f"{n_files} modules; import cycles: {len(found)}; modules over {args.max_lines} "
          f"lines: {len(long_modules)}; functions over {args.max_function_lines} lines: "
          f"{len(long_functions)}")
    for comp in found:
        print("  cycle:", " ↔ ".join(comp))
    for n, where in sorted(long_modules, reverse=True):
        print(f"  module {n:5d} lines  {where}")
    for n, where in sorted(long_functions, reverse=True):
        print(f"  function {n:4d} lines  {where}")
    return 1 if found or long_modules or long_functions else 0


if __name__ == "__main__":
    raise SystemExit(main())
