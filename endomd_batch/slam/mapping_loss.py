"""What one mapping step fits: a posed RGB-D observation (`MapView`) and the loss of Eq. 7–8.

λ_rgb·L1(Î, I) + λ_d·L1(D̂^s, D) + w_tr·mean(α^t) + w_bg·mean(1 − α^s) over the pixels with valid
depth: depth supervises the static field only, and nothing but the frames themselves is used
(self-supervised). Î is the Eq. 6 composite (splat.render.composite).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from endomd_batch.slam.settings import DecompositionSettings, MappingSettings
from endomd_batch.splat.render import RenderResult, composite


@dataclass
class MapView:
    """One posed RGB-D observation on the mapping device."""

    rgb: torch.Tensor  # (H, W, 3) float in [0, 1]
    depth: torch.Tensor  # (H, W) mm, 0 invalid
    valid: torch.Tensor  # (H, W) bool
    world_to_camera: torch.Tensor  # (4, 4)
    position: int = -1  # frame-store position (keys the frame's transient set)
    lens: torch.Tensor | None = None  # (H, W) lens evidence m_t in [0, 1] (slam/lens.py)
    trust: torch.Tensor | None = None  # (H, W) static trust 1 − max(m_t, P(both fail))

    def with_lens(self, lens: np.ndarray, untrusted: np.ndarray) -> MapView:
        """Attach the frame's lens evidence (evidence is data: no gradient flows into it)."""
        dev = self.depth.device
        self.lens = torch.from_numpy(np.ascontiguousarray(lens)).to(dev, torch.float32)
        self.trust = 1.0 - torch.from_numpy(np.ascontiguousarray(untrusted)).to(dev, torch.float32)
        return self

    @classmethod
    def from_numpy(cls, rgb: np.ndarray, depth: np.ndarray, valid: np.ndarray,
                   c2w: np.ndarray, device: torch.device, position: int = -1) -> MapView:
        w2c = np.linalg.inv(c2w)
        return cls(
            rgb=torch.from_numpy(rgb).to(device=device, dtype=torch.float32) / 255.0,
            depth=torch.from_numpy(np.ascontiguousarray(depth)).to(device=device, dtype=torch.float32),
            valid=torch.from_numpy(np.ascontiguousarray(valid)).to(device=device),
            world_to_camera=torch.from_numpy(w2c).to(device=device, dtype=torch.float32),
            position=position,
        )


def mapping_loss(out: RenderResult, view: MapView, mapping: MappingSettings,
                 decomposition: DecompositionSettings) -> torch.Tensor:
    """Eq. 7–8 over pixels with valid depth: λ_rgb·L1(Î, I) + λ_d·L1(D̂^s, D), plus with a transient
    render w_tr·mean(α^t) + w_bg·mean(1 − α^s).

    Pixels without depth (the far lumen past 100 mm, the scope's corners) are left out: the map
    cannot place geometry there, so fitting their colour would only pull Gaussians off surfaces.

    With lens evidence (view.trust, view.lens): the static field's colour and depth terms are
    weighted by its trust 1 − max(m, P(both fail)) — on an untrusted pixel the composite's colour
    error still trains the transient field but reaches the static field only through α^t — and
    the sparsity term by 1 − m, so the transient field is free to explain what the evidence
    calls lens and is held back elsewhere.
    """
    m = view.valid
    n = m.sum().clamp_min(1)
    err_rgb = (out.rgb - view.rgb).abs().sum(-1)
    tr = out.transient
    if view.trust is not None:
        w = view.trust
        if tr is not None:  # the static render detached where it is not trusted
            held = composite(out.static_rgb.detach(), tr.rgb, tr.alpha)
            err_rgb = w * err_rgb + (1.0 - w) * (held - view.rgb).abs().sum(-1)
        else:
            err_rgb = w * err_rgb
    l_rgb = err_rgb[m].sum() / (3 * n)
    err_d = (out.depth - view.depth).abs()
    d = decomposition
    if tr is not None and d.occlusion_aware_static:
        err_d = err_d * (1.0 - tr.alpha.detach())  # the static is hidden there
    if view.trust is not None:
        err_d = err_d * view.trust
    l_d = err_d[m].sum() / n
    loss = mapping.lambda_rgb * l_rgb + mapping.lambda_depth * l_d
    if tr is not None:
        a_t = tr.alpha if view.lens is None else tr.alpha * (1.0 - view.lens)
        loss = (loss + d.w_transient * a_t[m].sum() / n
                + d.w_background * (1.0 - out.alpha[m]).sum() / n)
    return loss
