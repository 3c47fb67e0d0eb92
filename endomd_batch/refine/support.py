"""Which static Gaussians the recording supports once the final masks are known.

For every reliable frame, each Gaussian's centre is projected with the frame's pose and compared
with the frame's depth at that pixel (tolerance: `support_rel_tol` of the depth plus the
Gaussian's 2σ):

  unmasked pixel, depth agrees       → supported (the surface is seen there, unobstructed)
  unmasked pixel, depth farther      → seen through: that frame measured a surface behind it
  masked pixel, depth agrees         → supported only under an artefact
  nearer depth, or no depth          → occluded or unknown: no vote

A Gaussian that more frames saw through than saw (at least `SEE_THROUGH_MIN`) floats: it came
from an artefact's depth reading or from noise, and the frames measured the wall behind it. A
Gaussian that only masked pixels support is kept unless frames saw through it: under an artefact
that stays for the whole interval it is the only thing holding that tissue, and removing it
leaves a hole (README "Hindsight pass"). The re-fit leaves the masked pixels out, so it no
longer learns the artefact's look there; the online colour stays. A Gaussian no frame saw either way is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from endomd_batch.geometry.camera import Camera
from endomd_batch.geometry.pinhole import MIN_Z_MM, project

# the number of see-through votes that may be pose or depth-edge noise before it counts
SEE_THROUGH_MIN = 2


@dataclass
class SupportCounts:
    """Per-Gaussian vote counts over the frames seen so far."""

    supported: torch.Tensor  # (N,) int32
    masked_only: torch.Tensor  # (N,) int32: supported under a mask
    seen_through: torch.Tensor  # (N,) int32

    @classmethod
    def zeros(cls, n: int, device: torch.device) -> SupportCounts:
        z = lambda: torch.zeros(n, dtype=torch.int32, device=device)  # noqa: E731
        return cls(z(), z(), z())

    def prune_mask(self) -> torch.Tensor:
        """(N,) bool: Gaussians to remove (see the module docstring)."""
        return (self.seen_through >= SEE_THROUGH_MIN) & (self.seen_through > self.supported)


def add_frame_votes(counts: SupportCounts, means: torch.Tensor, sigma_mm: torch.Tensor,
                    w2c: torch.Tensor, depth: torch.Tensor, valid: torch.Tensor,
                    masked: torch.Tensor, camera: Camera, rel_tol: float) -> None:
    """Add one frame's votes (`depth`, `valid`, `masked`: (H, W) on the Gaussians' device)."""
    p = means @ w2c[:3, :3].T + w2c[:3, 3]
    z = p[:, 2]
    front = z > MIN_Z_MM
    u, v = project(p[:, 0], p[:, 1], z.clamp_min(MIN_Z_MM), camera.fx, camera.fy, camera.cx,
                   camera.cy)
    ui, vi = u.round().long(), v.round().long()
    inside = front & (ui >= 0) & (ui < camera.width) & (vi >= 0) & (vi < camera.height)
    ui, vi = ui.clamp(0, camera.width - 1), vi.clamp(0, camera.height - 1)
    d = depth[vi, ui]
    ok = inside & valid[vi, ui] & (d > 0)
    m = masked[vi, ui]
    tol = rel_tol * z + 2.0 * sigma_mm
    agree = ok & ((z - d).abs() <= tol)
    behind = ok & (d - z > tol)
    counts.supported += (agree & ~m).int()
    counts.masked_only += (agree & m).int()
    counts.seen_through += (behind & ~m).int()
