"""Scaramuzza (OCamCalib) omnidirectional camera, as C3VD's renderer uses it.

Conventions (../shared/docs/c3vdv2-format.md §5): pixel (u = column, v = row) at integer pixel
centres; q = A⁻¹·(u − cx, v − cy) with the renderer's stretch matrix A = [[c, e], [d, 1]];
ρ = |q|; the ray is (q_x, q_y, a0 + a2ρ² + a3ρ³ + a4ρ⁴) with +z forward (a1 is ignored).
Projection inverts the polynomial for the smallest positive root.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from endomd_batch.errors import InputError

_KEYS = ("width", "height", "cx", "cy", "a0", "a1", "a2", "a3", "a4", "c", "d", "e")


@dataclass(frozen=True)
class OmniIntrinsics:
    width: int
    height: int
    cx: float
    cy: float
    a0: float
    a1: float
    a2: float
    a3: float
    a4: float
    c: float = 1.0
    d: float = 0.0
    e: float = 0.0

    @property
    def stretch(self) -> np.ndarray:
        """The renderer's 2×2 stretch matrix [[c, e], [d, 1]]."""
        return np.array([[self.c, self.e], [self.d, 1.0]], dtype=np.float64)

    def poly(self, rho: np.ndarray) -> np.ndarray:
        """z component of the ray at radius ρ (a1 is ignored, as in the renderer)."""
        return self.a0 + rho**2 * (self.a2 + rho * (self.a3 + rho * self.a4))

    def scaled(self, width: int, height: int) -> OmniIntrinsics:
        """The same camera imaged at width×height (pixel-area convention for the centre)."""
        sx = width / self.width
        sy = height / self.height
        if not math.isclose(sx, sy, rel_tol=2e-3):
            raise InputError(
                f"cannot scale omni intrinsics {self.width}x{self.height} to {width}x{height}: "
                "aspect ratio differs"
            )
        s = sx
        return replace(
            self,
            width=int(width),
            height=int(height),
            cx=(self.cx + 0.5) * s - 0.5,
            cy=(self.cy + 0.5) * s - 0.5,
            a0=self.a0 * s,
            a2=self.a2 / s,
            a3=self.a3 / s**2,
            a4=self.a4 / s**3,
        )

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


# The C3VDv2 release's camera (dataset root camera_intrinsics.txt, 1350×1080).
C3VDV2_INTRINSICS = OmniIntrinsics(
    width=1350,
    height=1080,
    cx=677.739464094188,
    cy=543.057997844875,
    a0=767.733695862103,
    a1=0.0,
    a2=-0.000592506426558248,
    a3=-2.69440266600040e-07,
    a4=-2.16380341010063e-10,
    c=0.9999,
    d=1.10e-4,
    e=-1.83e-4,
)


def read_intrinsics(path: str | Path) -> OmniIntrinsics:
    """Parse a C3VDv2 `camera_intrinsics.txt` (`; comment` lines, then `key = value` lines)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputError(f"cannot read camera intrinsics ({exc.strerror})", path) from None
    values: dict[str, float] = {}
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split(";", 1)[0].split("#", 1)[0].strip()
        if not line:
            continue
        if "=" not in line:
            raise InputError(f"line {lineno}: expected 'key = value', got {raw.strip()!r}", path)
        key, val = (s.strip() for s in line.split("=", 1))
        key = key.lower()
        try:
            values[key] = float(val)
        except ValueError:
            raise InputError(f"line {lineno}: {key} is not a number ({val!r})", path) from None
    missing = [k for k in _KEYS if k not in values and k not in ("a1", "c", "d", "e")]
    if missing:
        raise InputError(f"missing intrinsics keys: {', '.join(missing)}", path)
    intr = OmniIntrinsics(
        width=int(values["width"]),
        height=int(values["height"]),
        cx=values["cx"],
        cy=values["cy"],
        a0=values["a0"],
        a1=values.get("a1", 0.0),
        a2=values["a2"],
        a3=values["a3"],
        a4=values["a4"],
        c=values.get("c", 1.0),
        d=values.get("d", 0.0),
        e=values.get("e", 0.0),
    )
    if intr.width <= 0 or intr.height <= 0 or intr.a0 <= 0:
        raise InputError("width, height and a0 must be positive", path)
    return intr


def format_intrinsics(intr: OmniIntrinsics) -> str:
    """The `camera_intrinsics.txt` text for `intr` (the dataset root's layout)."""
    lines = ["; omnidirectional camera intrinsics"]
    for key in _KEYS:
        val = getattr(intr, key)
        lines.append(f"{key} = {val:d}" if isinstance(val, int) else f"{key} = {val!r}")
    return "\n".join(lines) + "\n"


def unproject(intr: OmniIntrinsics, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rays (…, 3) for pixel coordinates u (column), v (row); not normalised, z = poly(ρ)."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    inv = np.linalg.inv(intr.stretch)
    du = u - intr.cx
    dv = v - intr.cy
    qx = inv[0, 0] * du + inv[0, 1] * dv
    qy = inv[1, 0] * du + inv[1, 1] * dv
    rho = np.hypot(qx, qy)
    return np.stack([qx, qy, intr.poly(rho)], axis=-1)


@functools.lru_cache(maxsize=16)
def _rho_table(intr: OmniIntrinsics, n: int = 8192) -> tuple[np.ndarray, np.ndarray]:
    """Samples of ρ and the matching elevation angle atan2(r, z) along the valid monotone range
    (read-only; made once per intrinsics: fit_pinhole projects 61 times with the same ones)."""
    rho_max = 1.5 * math.hypot(intr.width, intr.height)
    rho = np.linspace(0.0, rho_max, n)
    z = intr.poly(rho)
    angle = np.arctan2(rho, z)  # angle from +z; must increase with ρ on the valid part
    ok = np.ones_like(angle, dtype=bool)
    inc = np.diff(angle) > 0
    # keep the leading strictly increasing run: past it the polynomial folds back
    stop = int(np.argmin(inc)) + 1 if not inc.all() else n
    ok[stop:] = False
    rho, angle = rho[ok], angle[ok]
    rho.setflags(write=False)
    angle.setflags(write=False)
    return rho, angle


def project(intr: OmniIntrinsics, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project camera-frame points (…, 3) to pixels. Returns (u, v, valid).

    Solves poly(ρ)/ρ = z/r for the smallest positive ρ: a monotone table lookup, then two Newton
    steps on a4ρ⁴ + a3ρ³ + a2ρ² − mρ + a0 = 0 for full precision.
    """
    p = np.asarray(points, dtype=np.float64)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    r = np.hypot(x, y)
    angle = np.arctan2(r, z)
    rho_tab, ang_tab = _rho_table(intr)
    valid = (angle <= ang_tab[-1]) & ((r > 0) | (z != 0))  # not the origin
    rho = np.interp(angle, ang_tab, rho_tab)
    # Newton on g(ρ) = poly(ρ)·sinθ − ρ·cosθ (the same root, well-conditioned at θ→0)
    s, c = np.sin(angle), np.cos(angle)
    a2, a3, a4 = intr.a2, intr.a3, intr.a4
    for _ in range(2):
        g = intr.poly(rho) * s - rho * c
        dg = (2 * a2 * rho + 3 * a3 * rho**2 + 4 * a4 * rho**3) * s - c
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(np.abs(dg) > 1e-12, g / dg, 0.0)
        rho = rho - step
    with np.errstate(divide="ignore", invalid="ignore"):
        dirx = np.where(r > 0, x / r, 0.0)
        diry = np.where(r > 0, y / r, 0.0)
    qx, qy = dirx * rho, diry * rho
    A = intr.stretch
    u = A[0, 0] * qx + A[0, 1] * qy + intr.cx
    v = A[1, 0] * qx + A[1, 1] * qy + intr.cy
    return u, v, valid
