"""Provenance of the static Gaussians: the frame and pixel each was densified from, so that lens
evidence arriving later can find what came from an artefact (the retroactive clean-up of first
sight, `StaticMapper.forget_lens_pixels`)."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from endomd_batch.geometry.pinhole import MIN_Z_MM, project
from endomd_batch.slam.mapping_loss import MapView
from endomd_batch.splat import Camera, GaussianField

PROVENANCE = "provenance"


def with_provenance(field: GaussianField) -> GaussianField:
    """Give `field` its provenance buffer: per static Gaussian the frame-store position and
    pixel (v·W + u) it was densified from (-1: not densified from a frame), so evidence that
    arrives later can remove what came from an artefact. The rows follow every edit of the
    field (splat/field.py)."""
    field.add_buffer(PROVENANCE, -1, (2,), torch.int64)
    return field


def record_provenance(field: GaussianField, n_before: int, view: MapView, cam: Camera) -> None:
    """The source pixel of each Gaussian densified from `view` (the rows from `n_before` on):
    its mean projected back into the view (densification back-projects pixel centres, so this
    is exact)."""
    new = field.means.detach()[n_before:]
    if len(new) == 0:
        return
    w2c = view.world_to_camera.detach().to(new)
    p = new @ w2c[:3, :3].T + w2c[:3, 3]
    z = p[:, 2].clamp_min(MIN_Z_MM)  # densified means lie tens of mm away
    u, v = project(p[:, 0], p[:, 1], z, cam.fx, cam.fy, cam.cx, cam.cy)
    u = u.round().long().clamp(0, cam.width - 1)
    v = v.round().long().clamp(0, cam.height - 1)
    rows = torch.stack([torch.full_like(u, view.position), v * cam.width + u], 1)
    provenance = field.buffers[PROVENANCE]
    provenance[n_before:] = rows.to(provenance.device)


def lens_sourced(provenance: torch.Tensor, lens_mask: np.ndarray, last_scene: np.ndarray,
                 position: int, window: int) -> torch.Tensor:
    """(N,) bool on the provenance's device: the static Gaussians densified within the last
    `window` frames before `position` from a pixel that is now called lens artefact
    (`lens_mask`, dilated by one pixel: a Gaussian covers its pixel's neighbours) and that was
    not confirmed as tissue since (`last_scene`: per pixel, the position it last was). The
    artefact is fixed to the lens, so it sat on the same pixels when those frames were
    densified."""
    grown = cv2.dilate(lens_mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    flat = torch.from_numpy(grown.reshape(-1)).to(provenance.device)
    since = torch.from_numpy(last_scene.reshape(-1)).to(provenance.device)
    src, pix = provenance[:, 0], provenance[:, 1]
    ok = pix >= 0
    pix_c = pix.clamp_min(0)
    return ok & flat[pix_c] & (src > since[pix_c]) & (src >= position - window)
