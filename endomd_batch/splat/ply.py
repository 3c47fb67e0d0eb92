"""3DGS PLY files: the standard layout that 3DGS viewers, plyfile and open3d read.

Columns (float32, binary little-endian), one row per Gaussian:
  x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 opacity scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3
with f_dc = (rgb - 0.5) / C0 (the degree-0 spherical-harmonic band, C0 = 0.28209479), opacity
as a logit, log scales (an isotropic field writes three equal columns and the identity rotation)
and w-first quaternions. Normals are the field's per-Gaussian surface normals when it has them
(Lambert shading), else zeros, read back as none. Rows with a non-finite value are dropped
with a warning, on writing and on reading.
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import numpy as np
import torch

from endomd_batch.atomic import atomic_path
from endomd_batch.errors import InputError
from endomd_batch.splat.field import Gaussians

log = logging.getLogger(__name__)

SH_C0 = 0.28209479177387814
COLUMNS = ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
           "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")
_DTYPE = np.dtype([(c, "<f4") for c in COLUMNS])


def _np64(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(device="cpu", dtype=torch.float64).numpy()


def _warn_dropped(n_bad: int, n: int, path: Path, verb: str) -> None:
    msg = f"{path}: {verb} {n_bad} of {n} Gaussians with non-finite values dropped"
    log.warning(msg)
    warnings.warn(msg, RuntimeWarning, stacklevel=3)


def gaussians_to_rows(gaussians) -> np.ndarray:
    """The PLY rows (structured float32 array) of a field or a Gaussians snapshot."""
    means = _np64(gaussians.means)
    n = means.shape[0]
    log_scales = _np64(gaussians.log_scales)
    if means.ndim != 2 or means.shape[1] != 3 or log_scales.shape not in ((n, 1), (n, 3)):
        raise InputError(f"Gaussians to write have means {means.shape}, log_scales {log_scales.shape}")
    rows = np.zeros(n, dtype=_DTYPE)
    rows["x"], rows["y"], rows["z"] = means.T
    f_dc = (_np64(gaussians.colors) - 0.5) / SH_C0
    rows["f_dc_0"], rows["f_dc_1"], rows["f_dc_2"] = f_dc.T
    rows["opacity"] = _np64(gaussians.logit_opacities).reshape(n)
    scales = np.broadcast_to(log_scales, (n, 3))
    rows["scale_0"], rows["scale_1"], rows["scale_2"] = scales.T
    normals = getattr(gaussians, "normals", None)
    if normals is not None:
        rows["nx"], rows["ny"], rows["nz"] = _np64(normals).T
    if gaussians.quats is None:
        rows["rot_0"] = 1.0
    else:
        q = _np64(gaussians.quats)
        rows["rot_0"], rows["rot_1"], rows["rot_2"], rows["rot_3"] = q.T
    return rows


def _finite_rows(rows: np.ndarray) -> np.ndarray:
    return np.all(np.isfinite(rows.view(np.float32).reshape(len(rows), -1)), axis=1)


def write_ply(path: str | Path, gaussians) -> int:
    """Write a field (or Gaussians) as a 3DGS PLY, atomically; returns the rows written."""
    from plyfile import PlyData, PlyElement

    path = Path(path)
    rows = gaussians_to_rows(gaussians)
    ok = _finite_rows(rows)
    if not ok.all():
        _warn_dropped(int((~ok).sum()), len(rows), path, "writing:")
        rows = rows[ok]
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(rows, "vertex")], text=False, byte_order="<").write(str(tmp))
    return len(rows)


def read_ply(path: str | Path, *, isotropic: bool = False,
             device: torch.device | str = "cpu") -> Gaussians:
    """Read a 3DGS PLY into float32 Gaussians.

    isotropic=True returns (N, 1) log-scales and no quaternions, and requires the three scale
    columns to be equal (what `write_ply` writes for an isotropic field).
    """
    from plyfile import PlyData

    path = Path(path)
    if not path.is_file():
        raise InputError("PLY file not found", path)
    try:
        ply = PlyData.read(str(path))
        vertex = ply["vertex"]
    except Exception as exc:  # plyfile raises several types on malformed files
        raise InputError(f"not a readable PLY with a vertex element ({exc})", path) from exc
    names = {p.name for p in vertex.properties}
    missing = [c for c in COLUMNS if c not in names and c not in ("nx", "ny", "nz")]
    if missing:
        raise InputError(f"not a 3DGS PLY: missing properties {missing}", path)
    data = vertex.data
    cols = {c: np.asarray(data[c], dtype=np.float32) for c in COLUMNS if c in names}
    n = len(data)
    ok = np.ones(n, dtype=bool)
    for c in cols.values():
        ok &= np.isfinite(c)
    if not ok.all():
        _warn_dropped(int((~ok).sum()), n, path, "reading:")
        cols = {k: v[ok] for k, v in cols.items()}

    def stack(*names_):
        return np.stack([cols[c] for c in names_], axis=1)

    f_dc = stack("f_dc_0", "f_dc_1", "f_dc_2").astype(np.float64)
    colors = (f_dc * SH_C0 + 0.5).astype(np.float32)
    scales = stack("scale_0", "scale_1", "scale_2")
    quats = stack("rot_0", "rot_1", "rot_2", "rot_3")
    if isotropic:
        if not (np.array_equal(scales[:, 0], scales[:, 1])
                and np.array_equal(scales[:, 0], scales[:, 2])):
            raise InputError("isotropic read requested but the scale columns differ", path)
        scales = scales[:, :1]

    def t(a):
        return torch.from_numpy(np.ascontiguousarray(a)).to(device)

    normals = None
    if all(c in cols for c in ("nx", "ny", "nz")):
        nrm = stack("nx", "ny", "nz")
        normals = nrm if np.any(nrm != 0) else None  # all zero: a field without normals

    return Gaussians(
        means=t(stack("x", "y", "z")),
        log_scales=t(scales),
        logit_opacities=t(cols["opacity"]),
        colors=t(colors),
        quats=None if isotropic else t(quats),
        normals=None if normals is None else t(normals),
    )
