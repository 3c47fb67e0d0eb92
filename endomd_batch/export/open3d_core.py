"""open3d's compiled core (geometry, pipelines, io, core, t.geometry), without the Python layers
the exports and the report never use.

`import open3d` runs `open3d/__init__.py`, which always imports `open3d.visualization` (dash,
pandas, plotly) and `open3d.ml` (its bundled datasets import scikit-learn and scipy.stats):
measured 1.6–2.5 s of CPU per process on this project's 2-core machine, of which loading the
compiled module itself is ~0.6 s. Every worker process pays it once, at its first mesh export.
The exports use only the compiled `open3d.cpu.pybind` module (the same classes `open3d.geometry`
etc. are: the package re-exports them), so it is loaded directly, under its own name: a later
`import open3d` in the same process (the synthetic-data generator's) then finds it in
`sys.modules` and gets the very same module objects. Anything unusual — open3d already imported, a CUDA build
(whose package picks the CUDA module at import; loading the CPU one beside it would register
the same classes twice), a layout this does not know — takes the ordinary `import open3d`.
"""

from __future__ import annotations

import ast
import importlib.machinery
import importlib.util
import os
import sys
import threading
import time
from pathlib import Path

_CPU_MODULE = "open3d.cpu.pybind"
_lock = threading.Lock()
_loaded = None
_load_times = (0.0, 0.0)  # (wall, CPU) seconds the load took


def _cpu_only_build(package_dir: Path) -> bool:
    """Whether the installed open3d was built without its CUDA module (read from its
    `_build_config.py`, a dict literal, without importing the package)."""
    try:
        tree = ast.parse((package_dir / "_build_config.py").read_text())
        for node in tree.body:
            if isinstance(node, ast.Assign) and any(
                    getattr(t, "id", None) == "_build_config" for t in node.targets):
                return ast.literal_eval(node.value).get("BUILD_CUDA_MODULE") is False
    except (OSError, SyntaxError, ValueError, AttributeError):
        pass
    return False


def _load_compiled_module():
    """The compiled CPU module loaded on its own, or None where that is not known to be safe."""
    spec = importlib.util.find_spec("open3d")  # finds the package without running it
    if spec is None or spec.origin is None:
        return None
    package_dir = Path(spec.origin).parent
    candidates = sorted((package_dir / "cpu").glob("pybind*.so"))
    if len(candidates) != 1 or not _cpu_only_build(package_dir):
        return None
    # what open3d/__init__.py sets before it loads the module (duplicate OpenMP / TBB runtimes)
    os.environ["KMP_DUPLICATE_LIB_OK"] = "True"
    os.environ["TCM_ENABLE"] = "1"
    loader = importlib.machinery.ExtensionFileLoader(_CPU_MODULE, str(candidates[0]))
    module_spec = importlib.util.spec_from_file_location(_CPU_MODULE, candidates[0],
                                                         loader=loader)
    try:
        module = importlib.util.module_from_spec(module_spec)
        loader.exec_module(module)
    except ImportError:
        return None  # the package import below reports it (or copes) in its own words
    sys.modules[_CPU_MODULE] = module
    return module


def open3d_core():
    """The module to call open3d through (`.geometry`, `.pipelines`, `.camera`, `.utility`,
    `.io`): the compiled core where it can be loaded alone, else the `open3d` package."""
    global _loaded, _load_times
    with _lock:
        if _loaded is None:
            t0, c0 = time.perf_counter(), time.process_time()
            module = None
            if "open3d" not in sys.modules:
                module = sys.modules.get(_CPU_MODULE) or _load_compiled_module()
            if module is None:
                import open3d as module
            _loaded = module
            _load_times = (time.perf_counter() - t0, time.process_time() - c0)
        return _loaded


def load_times() -> tuple[float, float]:
    """(wall, CPU) seconds this process spent loading open3d: a once-per-process cost, which
    the queue benchmark counts apart from the per-job export work; (0, 0) before the first
    `open3d_core()` call."""
    return _load_times
