"""`coverage.ply`: the tube model as a binary PLY mesh with per-vertex colours and an
`observed` property (uint8 0/1) that viewers show as a scalar field; open3d reads its
geometry and colours."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from endomd_batch.atomic import atomic_path
from endomd_batch.errors import InputError

SEEN_RGB = (64, 170, 90)
UNSEEN_RGB = (215, 40, 40)
_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                    ("blue", "u1"), ("observed", "u1")])
_FACE = np.dtype([("n", "u1"), ("v", "<i4", (3,))])


def write_coverage_ply(path: Path, vertices: np.ndarray, faces: np.ndarray,
                       observed: np.ndarray) -> None:
    v = np.zeros(len(vertices), _VERTEX)
    for i, k in enumerate("xyz"):
        v[k] = vertices[:, i]
    obs = np.asarray(observed, bool)
    for i, k in enumerate(("red", "green", "blue")):
        v[k] = np.where(obs, SEEN_RGB[i], UNSEEN_RGB[i])
    v["observed"] = obs
    f = np.zeros(len(faces), _FACE)
    f["n"] = 3
    f["v"] = faces
    header = ("ply\nformat binary_little_endian 1.0\ncomment endomd-batch coverage: observed "
              "1 = a reliable frame saw this wall\n"
              f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              "property uchar observed\n"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(v.tobytes())
        fh.write(f.tobytes())


def read_coverage_ply(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices (V, 3), faces (F, 3), observed (V,) bool) of a file `write_coverage_ply` wrote."""
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise InputError("not a PLY file", path)
    head = data[:end].decode("ascii", "replace").splitlines()
    try:
        nv = int(next(x for x in head if x.startswith("element vertex")).split()[2])
        nf = int(next(x for x in head if x.startswith("element face")).split()[2])
    except (StopIteration, ValueError, IndexError):
        raise InputError("no vertex or face count in the PLY header", path) from None
    body = data[end + len(b"end_header\n"):]
    if len(body) != nv * _VERTEX.itemsize + nf * _FACE.itemsize:
        raise InputError("truncated or not a coverage PLY", path)
    v = np.frombuffer(body, _VERTEX, nv)
    f = np.frombuffer(body, _FACE, nf, offset=nv * _VERTEX.itemsize)
    xyz = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
    return xyz, f["v"].astype(np.int64), v["observed"].astype(bool)
