"""The one renderer of a run's final static map (static_gaussians.ply) at given poses, shared by
the mesh export (export/mesh.py fuses its RGB-D) and the evaluation (evaluate/renders.py scores
it against the frames)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from endomd_batch.splat.camera import Camera
from endomd_batch.splat.ply import read_ply
from endomd_batch.splat.render import render
from endomd_batch.splat.settings import RenderSettings


@dataclass
class StaticRender:
    rgb: np.ndarray  # (H, W, 3) float32 in [0, 1], over the render settings' background
    depth: np.ndarray  # (H, W) float32 mm, 0 where the map is empty
    alpha: np.ndarray  # (H, W) float32 static silhouette


class StaticMapRenderer:
    """static_gaussians.ply read once onto `device`, rendered at camera-to-world poses."""

    def __init__(self, ply_path: Path, K: np.ndarray, width: int, height: int,
                 settings: RenderSettings, device: torch.device | str = "cpu"):
        self.device = torch.device(device)
        # three scale columns whatever the field was: an isotropic map renders the same
        self.gaussians = read_ply(ply_path, isotropic=False, device=self.device)
        self.camera = Camera.from_K(K, width, height)
        self.settings = settings

    @torch.no_grad()
    def __call__(self, c2w: np.ndarray) -> StaticRender:
        w2c = torch.as_tensor(np.linalg.inv(c2w), dtype=torch.float32, device=self.device)
        r = render(self.gaussians, self.camera, w2c, self.settings)
        return StaticRender(r.static_rgb.clamp(0, 1).float().cpu().numpy(),
                            r.depth.float().cpu().numpy(), r.alpha.float().cpu().numpy())
