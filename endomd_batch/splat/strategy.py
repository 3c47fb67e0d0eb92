"""The static field's strategy: when it grows and when it is thinned, apart from how it is fitted.

In the shape of gsplat's `DefaultStrategy` / `MCMCStrategy`: settings in, hooks that the
mapping loop calls at fixed points, and every edit made through splat/field.py's operations
(add / remove / reset), the one place that keeps the parameters and their Adam moments aligned.
The static map grows once per mapped frame, before its optimisation steps (new Gaussians where
the render at the frame's pose does not explain it: splat/densify.py), and is pruned after every
`prune_every_frames`-th mapped frame. The transient sets' strategy (recycling, Eq. 10) lives
beside them in slam/transient.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from endomd_batch.splat.camera import Camera
from endomd_batch.splat.densify import densify_from_frame, prune_mask
from endomd_batch.splat.field import GaussianField
from endomd_batch.splat.settings import DensifySettings, PruneSettings


@dataclass(frozen=True)
class DensifyPruneStrategy:
    """Densify from each mapped frame; prune on a schedule of mapped frames."""

    densify: DensifySettings
    prune: PruneSettings
    prune_every_frames: int

    def before_frame(self, field: GaussianField, rgb: torch.Tensor, depth_mm: torch.Tensor,
                     camera: Camera, world_to_camera: torch.Tensor, render=None,
                     normals_cam: torch.Tensor | None = None) -> int:
        """Add Gaussians where `render` (the static field at this pose before the frame, None
        for an empty map) does not explain the frame (`depth_mm` 0 where none may go); returns
        how many were added (appended: rows len(field) − n … on)."""
        return densify_from_frame(field, rgb, depth_mm, camera, world_to_camera, self.densify,
                                  render=render, normals_cam=normals_cam)

    def after_frame(self, field: GaussianField, frames_mapped: int) -> torch.Tensor | None:
        """(N,) bool of the Gaussians to remove after the `frames_mapped`-th mapped frame (low
        opacity, too large, non-finite), or None when pruning is not due. The caller removes
        them (field.remove_gaussians: with every tensor the field keeps per Gaussian)."""
        if frames_mapped % self.prune_every_frames:
            return None
        return prune_mask(field, self.prune)
