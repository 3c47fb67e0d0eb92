"""The layout's limits hold (issue 13): no import cycle among the package's modules, counting
imports inside functions; no module over 350 lines (issue 23; 400 before); no function over 60.
And the checker itself sees a cycle when there is one."""

import ast
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("check_architecture",
                                               ROOT / "scripts" / "check_architecture.py")
arch = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(arch)


def test_no_import_cycle_no_long_module_no_long_function():
    n_files, found, long_modules, long_functions = arch.scan()
    assert n_files > 50
    assert found == []
    assert long_modules == []
    assert long_functions == []


def test_a_function_local_import_that_closes_a_loop_is_a_cycle():
    modules = {"endomd_batch.a", "endomd_batch.b", "endomd_batch.c"}
    a = ast.parse("from endomd_batch.b import x\n")
    b = ast.parse("def f():\n    from endomd_batch import c\n")
    c = ast.parse("import endomd_batch.a.sub\n")  # resolves to the deepest existing module
    graph = {"endomd_batch.a": arch.imported_modules(a, "endomd_batch.a", modules),
             "endomd_batch.b": arch.imported_modules(b, "endomd_batch.b", modules),
             "endomd_batch.c": arch.imported_modules(c, "endomd_batch.c", modules)}
    assert graph["endomd_batch.b"] == {"endomd_batch.c"}
    assert arch.cycles(graph) == [sorted(modules)]
    graph["endomd_batch.c"] = set()
    assert arch.cycles(graph) == []
