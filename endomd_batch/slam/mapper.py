"""Static mapping (Eq. 5 and the static half of Eq. 7): densify, optimise, prune.

Frames arrive with a pose and the gate's verdict; the static field is only ever changed on
gated frames (safe mapping). Each mapped frame first gets new Gaussians where the render at its
pose does not explain it (silhouette low or depth behind the observation), then `iterations`
Adam steps of λ_rgb·L1(colour) + λ_d·L1(depth) on valid pixels, alternating between the current
frame and keyframes of the mapping window (drawn with the run's seeded generator), then pruning.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from endomd_batch.config.models import EndoMDConfig
from endomd_batch.splat import Camera, GaussianField, render
from endomd_batch.splat.densify import densify_from_frame, prune


@dataclass
class MapView:
    """One posed RGB-D observation on the mapping device."""

    rgb: torch.Tensor  # (H, W, 3) float in [0, 1]
    depth: torch.Tensor  # (H, W) mm, 0 invalid
    valid: torch.Tensor  # (H, W) bool
    world_to_camera: torch.Tensor  # (4, 4)

    @classmethod
    def from_numpy(cls, rgb: np.ndarray, depth: np.ndarray, valid: np.ndarray,
                   c2w: np.ndarray, device: torch.device) -> MapView:
        w2c = np.linalg.inv(c2w)
        return cls(
            rgb=torch.from_numpy(rgb).to(device=device, dtype=torch.float32) / 255.0,
            depth=torch.from_numpy(np.ascontiguousarray(depth)).to(device=device, dtype=torch.float32),
            valid=torch.from_numpy(np.ascontiguousarray(valid)).to(device=device),
            world_to_camera=torch.from_numpy(w2c).to(device=device, dtype=torch.float32),
        )


@dataclass(frozen=True)
class MapStats:
    added: int
    pruned: int
    iterations: int
    final_loss: float


def mapping_loss(pred_rgb: torch.Tensor, pred_depth: torch.Tensor, view: MapView,
                 lambda_rgb: float, lambda_depth: float) -> torch.Tensor:
    """λ_rgb·L1(Î, I) + λ_d·L1(D̂, D) over pixels with valid depth (Eq. 7's base terms).

    Pixels without depth (the far lumen past 100 mm, the scope's corners) are left out: the map
    cannot place geometry there, so fitting their colour would only pull Gaussians off surfaces.
    """
    m = view.valid
    n = m.sum().clamp_min(1)
    l_rgb = (pred_rgb - view.rgb).abs().sum(-1)[m].sum() / (3 * n)
    l_d = (pred_depth - view.depth).abs()[m].sum() / n
    return lambda_rgb * l_rgb + lambda_depth * l_d


class StaticMapper:
    def __init__(self, cfg: EndoMDConfig, camera: Camera, device: torch.device,
                 rng: np.random.Generator):
        self.cfg = cfg
        self.camera = camera
        self.device = device
        self.rng = rng
        self.field = GaussianField.empty(cfg.field, device=device)
        self.mapped_frames = 0

    def render(self, world_to_camera: torch.Tensor):
        with torch.no_grad():
            return render(self.field, self.camera, world_to_camera, self.cfg.render)

    def map_frame(self, view: MapView, window: list[MapView]) -> MapStats:
        c = self.cfg
        before = self.render(view.world_to_camera) if len(self.field) else None
        added = densify_from_frame(
            self.field, view.rgb, view.depth, self.camera, view.world_to_camera, c.densify,
            render=before.static if before is not None else None,
        )
        loss_val = float("nan")
        for _ in range(c.mapping.iterations):
            use_current = not window or self.rng.random() < c.mapping.current_frame_fraction
            target = view if use_current else window[int(self.rng.integers(len(window)))]
            self.field.zero_grad()
            out = render(self.field, self.camera, target.world_to_camera, c.render)
            loss = mapping_loss(out.rgb, out.depth, target, c.mapping.lambda_rgb,
                                c.mapping.lambda_depth)
            loss.backward()
            self.field.step()
            loss_val = float(loss.detach())
        self.mapped_frames += 1
        pruned = 0
        if self.mapped_frames % c.mapping.prune_every_frames == 0:
            pruned = prune(self.field, c.prune)
        return MapStats(added, pruned, c.mapping.iterations, loss_val)
