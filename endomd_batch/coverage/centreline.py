"""The colon's centreline from the trajectory, and tube coordinates (s, clock angle, radius).

The scope looks down the lumen whether it advances or withdraws, so the camera's progress along
the colon is the path integral of its motion along its own viewing axis: s(t) = Σ Δc·z. Camera
centres regressed on s (locally linear, Gaussian weights) give a curve that follows the lumen,
with one point per s even where the recording went back over a segment. Clock angle: 0° is the first frame's image "up",
90° its "right" (clockwise as the scope sees it), carried along the curve by parallel transport.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

STEP_MM = 0.25  # centreline sampling: a quarter of the finest useful cell


@dataclass(frozen=True)
class Centreline:
    """Samples of the centreline at uniform arc length `s` (mm, map frame)."""

    s: np.ndarray  # (K,)
    points: np.ndarray  # (K, 3)
    tangent: np.ndarray  # (K, 3) unit, towards increasing s
    normal: np.ndarray  # (K, 3) unit, clock 12
    binormal: np.ndarray  # (K, 3) unit, clock 3 (tangent × normal)

    def locate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s mm, clock angle deg in [0, 360), distance from the centreline mm) of points x
        (N, 3), each taken in the normal plane of its nearest centreline sample."""
        x = np.asarray(x, np.float64).reshape(-1, 3)
        k = nearest_sample(self.points, x)
        v = x - self.points[k]
        along = np.einsum("ij,ij->i", v, self.tangent[k])
        w = v - along[:, None] * self.tangent[k]
        angle = np.degrees(np.arctan2(np.einsum("ij,ij->i", w, self.binormal[k]),
                                      np.einsum("ij,ij->i", w, self.normal[k]))) % 360.0
        return self.s[k] + along, angle, np.linalg.norm(w, axis=1)

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(point, normal, binormal) interpolated at arc lengths s (…,)."""
        s = np.asarray(s, np.float64)
        out = [np.stack([np.interp(s, self.s, a[:, i]) for i in range(3)], axis=-1)
               for a in (self.points, self.normal, self.binormal)]
        return out[0], out[1], out[2]


def nearest_sample(points: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Index of the nearest of `points` (K, 3) for each x (N, 3) (open3d's exact k-NN)."""
    import open3d as o3d

    if len(x) == 0:
        return np.zeros(0, np.int64)
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(points.astype(np.float32)))
    nns.knn_index()
    idx, _ = nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(x, np.float32)), 1)
    return idx.numpy().reshape(-1).astype(np.int64)


def camera_progress(c2w: np.ndarray) -> np.ndarray:
    """(N,) progress s of each camera along the lumen (mm, 0 at the first frame): the motion
    integrated along the mean viewing axis of each step."""
    c2w = np.asarray(c2w, np.float64)
    if len(c2w) < 2:
        return np.zeros(len(c2w))
    step = np.diff(c2w[:, :3, 3], axis=0)
    z = c2w[:-1, :3, 2] + c2w[1:, :3, 2]
    z /= np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)
    return np.concatenate([[0.0], np.cumsum(np.einsum("ij,ij->i", step, z))])


def centreline_from_poses(c2w: np.ndarray, smoothing_mm: float, pad_mm: float = 0.0
                          ) -> Centreline:
    """The centreline through camera poses c2w (N, 4, 4), over their progress range widened by
    `pad_mm` at both ends (extrapolated along the end tangents)."""
    c2w = np.asarray(c2w, np.float64)
    s_cam = camera_progress(c2w)
    centres = c2w[:, :3, 3]
    lo, hi = float(s_cam.min()), float(s_cam.max())
    if hi - lo < 4 * STEP_MM:  # a camera that did not travel: a short straight piece along z
        axis = c2w[:, :3, 2].mean(axis=0)
        axis /= np.linalg.norm(axis)
        s = np.arange(-pad_mm - 1.0, pad_mm + 1.0 + STEP_MM / 2, STEP_MM)
        pts = centres.mean(axis=0) + s[:, None] * axis
        return _framed(s, pts, c2w[0])
    s = np.arange(lo, hi + STEP_MM / 2, STEP_MM)
    pts = local_linear(s_cam, centres, s, smoothing_mm)
    # parametrise by the smoothed curve's own arc length, so that a point's s (`locate`) is its
    # distance along the curve
    s = s[0] + np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    if pad_mm > 0:
        n_pad = int(np.ceil(pad_mm / STEP_MM))
        t0 = pts[min(4, len(pts) - 1)] - pts[0]
        t1 = pts[-1] - pts[max(len(pts) - 5, 0)]
        t0 /= np.linalg.norm(t0)
        t1 /= np.linalg.norm(t1)
        k = np.arange(1, n_pad + 1) * STEP_MM
        pts = np.concatenate([pts[0] - k[::-1, None] * t0, pts, pts[-1] + k[:, None] * t1])
        s = np.concatenate([s[0] - k[::-1], s, s[-1] + k])
    return _framed(s, pts, c2w[0])


def local_linear(x: np.ndarray, y: np.ndarray, at: np.ndarray, sigma: float,
                 chunk: int = 256) -> np.ndarray:
    """Gaussian-weighted local linear regression of y (N, D) on x (N,), evaluated at `at` (K,):
    exact on straight pieces and unbiased at the ends (a plain moving average pulls the ends of
    a curve inwards). Memory O(chunk · N)."""
    out = np.empty((len(at), y.shape[1]))
    for i in range(0, len(at), chunk):
        a = at[i:i + chunk, None]
        q = ((a - x[None, :]) / sigma) ** 2
        w = np.exp(-0.5 * (q - q.min(axis=1, keepdims=True)))  # the nearest sample weighs 1
        sw = w.sum(axis=1, keepdims=True)
        mx = (w * x[None, :]).sum(axis=1, keepdims=True) / sw
        dx = x[None, :] - mx
        var = (w * dx * dx).sum(axis=1, keepdims=True) / sw
        slope = np.where(var > 1e-9, ((w * dx) @ y) / sw / np.maximum(var, 1e-9), 0.0)
        out[i:i + chunk] = (w @ y) / sw + slope * (a - mx)
    return out


def _framed(s: np.ndarray, pts: np.ndarray, first_c2w: np.ndarray) -> Centreline:
    """Tangents and a parallel-transported frame whose clock 12 is the first frame's image up."""
    t = np.gradient(pts, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    up = -first_c2w[:3, 1]  # image up is −y in the camera frame
    n = np.empty_like(t)
    v = up - up.dot(t[0]) * t[0]
    if np.linalg.norm(v) < 1e-6:  # looking straight along the lumen's normal: any perpendicular
        v = np.cross(t[0], [1.0, 0.0, 0.0] if abs(t[0][0]) < 0.9 else [0.0, 1.0, 0.0])
    n[0] = v / np.linalg.norm(v)
    for i in range(1, len(t)):
        v = n[i - 1] - n[i - 1].dot(t[i]) * t[i]
        n[i] = v / np.linalg.norm(v)
    return Centreline(s=s, points=pts, tangent=t, normal=n, binormal=np.cross(t, n))
