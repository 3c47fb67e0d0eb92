"""open3d_core: the exports load open3d's compiled module alone (not the package's visualization
and ML layers), get the same classes a later `import open3d` sees, and write the same bytes."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _run(code: str) -> dict:
    """Run `code` in a fresh interpreter (sys.modules as a worker process starts with); it prints
    one JSON line."""
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _cpu_only_build() -> bool:
    import importlib.util

    from endomd_batch.export.open3d_core import _cpu_only_build

    return _cpu_only_build(Path(importlib.util.find_spec("open3d").origin).parent)


def test_the_compiled_module_is_loaded_alone_and_shared_with_a_later_package_import():
    if not _cpu_only_build():
        pytest.skip("a CUDA build of open3d: open3d_core takes the package import")
    got = _run("""
        import json, sys
        from endomd_batch.export.open3d_core import load_times, open3d_core
        before = load_times()
        o3d = open3d_core()
        heavy = sorted(m for m in ("open3d", "open3d.ml", "open3d.visualization", "sklearn",
                                   "dash", "pandas") if m in sys.modules)
        mesh = o3d.geometry.TriangleMesh()
        import open3d
        print(json.dumps({"before": before, "after": load_times(), "heavy": heavy,
                          "name": o3d.__name__, "again": open3d_core() is o3d,
                          "same_classes": open3d.geometry.TriangleMesh is type(mesh)
                          and open3d.pipelines is o3d.pipelines}))
    """)
    assert got["before"] == [0.0, 0.0] and got["after"][0] > 0 and got["after"][1] > 0
    assert got["heavy"] == [] and got["name"] == "open3d.cpu.pybind"
    assert got["again"] and got["same_classes"]


def test_an_open3d_already_imported_is_used_as_it_is():
    got = _run("""
        import json
        import open3d
        from endomd_batch.export.open3d_core import open3d_core
        print(json.dumps({"package": open3d_core() is open3d}))
    """)
    assert got["package"]


@pytest.mark.slow
def test_a_mesh_fused_through_either_module_has_the_same_bytes(tmp_path):
    """The same views fused and written through the compiled module alone and through the
    package (open3d imported first) give byte-identical mesh files."""
    script = """
        import json, sys
        from pathlib import Path
        import numpy as np
        if sys.argv[2] == "package":
            import open3d  # noqa: F401
        from endomd_batch.export.mesh import RGBDView, canonical_mesh, fuse_tsdf, write_mesh
        from endomd_batch.export.settings import ExportSettings
        W, H = 64, 48
        K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
        yy, xx = np.mgrid[0:H, 0:W]
        views = []
        for dx in (-1.0, 0.0, 1.0):
            depth = (30.0 + 0.05 * (xx - W / 2) + 0.02 * yy).astype(np.float32)
            rgb = np.stack([xx * 3, yy * 5, np.full_like(xx, 90)], -1).astype(np.uint8)
            c2w = np.eye(4)
            c2w[0, 3] = dx
            views.append(RGBDView(rgb, depth, K, c2w))
        mesh = canonical_mesh(fuse_tsdf(views, ExportSettings()))
        write_mesh(Path(sys.argv[1]), mesh)
        print(json.dumps({"triangles": len(mesh.triangles)}))
    """
    out = {}
    for how in ("core", "package"):
        path = tmp_path / f"{how}.ply"
        proc = subprocess.run([sys.executable, "-c", textwrap.dedent(script), str(path), how],
                              cwd=REPO, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert json.loads(proc.stdout.strip().splitlines()[-1])["triangles"] > 100
        out[how] = path.read_bytes()
    assert out["core"] == out["package"]
