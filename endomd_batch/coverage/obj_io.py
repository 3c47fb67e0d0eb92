"""`coverage_mesh.obj` in C3VDv2's convention: `v` lines in mm, two texture coordinates
(`vt 0 0`, `vt 1 1`), and every face referencing texture coordinate 1 when it was observed and
2 when not (the dataset's RenderingModule writeOBJ)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from endomd_batch.atomic import write_text_atomic
from endomd_batch.errors import InputError


def write_coverage_obj(path: Path, vertices: np.ndarray, faces: np.ndarray,
                       observed: np.ndarray) -> None:
    """Write the mesh (vertices (V, 3) mm, faces (F, 3) 0-based) with per-face `observed`."""
    buf = io.StringIO()
    buf.write("# coverage mesh (endomd-batch): vt 1 = observed, vt 2 = not observed\n")
    np.savetxt(buf, np.asarray(vertices, np.float64), fmt="v %.5f %.5f %.5f")
    buf.write("vt 0 0\nvt 1 1\n")
    f = np.asarray(faces, np.int64) + 1
    t = np.where(np.asarray(observed, bool), 1, 2)[:, None]
    rows = np.concatenate([f[:, :1], t, f[:, 1:2], t, f[:, 2:3], t], axis=1)
    np.savetxt(buf, rows, fmt="f %d/%d %d/%d %d/%d")
    write_text_atomic(Path(path), buf.getvalue())


def read_coverage_obj(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices (V, 3), triangles (F, 3) 0-based, observed (F,) bool) of a coverage mesh;
    polygons are split into fans. InputError when a face has no coverage flag."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputError(f"cannot read the coverage mesh ({exc.strerror})", path) from None
    verts: list[str] = []
    tris: list[tuple[int, int, int]] = []
    flags: list[bool] = []
    n_vt = 0
    for lineno, line in enumerate(text.splitlines(), 1):
        if line.startswith("v "):
            verts.append(line[2:])
        elif line.startswith("vt"):
            n_vt += 1
        elif line.startswith("f "):
            refs = line[2:].split()
            try:
                vi = [int(r.split("/")[0]) for r in refs]
                ti = {int(r.split("/")[1]) for r in refs}
            except (IndexError, ValueError):
                raise InputError(f"line {lineno}: a face without a coverage texture index",
                                 path) from None
            if len(ti) != 1 or not ti <= {1, 2} or len(vi) < 3:
                raise InputError(f"line {lineno}: a face must reference vt 1 (observed) or 2 "
                                 "(not observed) at every corner", path)
            vi = [v - 1 if v > 0 else len(verts) + v for v in vi]
            obs = ti == {1}
            for k in range(1, len(vi) - 1):
                tris.append((vi[0], vi[k], vi[k + 1]))
                flags.append(obs)
    if not verts or not tris:
        raise InputError("no vertices or no faces: not a coverage mesh", path)
    try:
        v = np.loadtxt(io.StringIO("\n".join(verts)), dtype=np.float64, ndmin=2)[:, :3]
    except ValueError:
        raise InputError("a vertex line is not three numbers", path) from None
    f = np.asarray(tris, np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise InputError("a face references a vertex that does not exist", path)
    return v, f, np.asarray(flags, bool)
