"""The transient field (paper sec. 3.2, Eq. 9–10): one fixed-capacity Gaussian set per frame.

Lens drops and debris are attached to the camera, so no other view can confirm them: a frame's
transient set is rendered only in that frame's view, composited over the static render (Eq. 6),
and absorbs what the multi-view-consistent static field cannot explain there. Each set holds
exactly N_t Gaussians for as long as its frame is mapped (the current frame and the keyframes of
the mapping window); the slots of a frame that leaves the window are released.

Initialisation (Eq. 9): N_t valid-depth pixels drawn with the run's generator are back-projected
to world coordinates with the frame's colour and a small opacity, and sized so the set can cover
the frame. Maintenance (Eq. 10): the activity a_i of a transient Gaussian is its total blending
weight over its frame in pixels (Σ_u w_i(u), exactly the gradient of the rendered colour sum with
respect to its colour); slots with a_i < τ_act are recycled on a fixed schedule — some duplicate
the most active Gaussians (a copy beside each), the rest are re-sampled at the pixels the
composite explains worst — so the set stays at N_t and its Adam state stays aligned
(`reset_gaussians` zeroes the moments of the rows it overwrites). `TransientRecycling` is that
schedule as a strategy object (the static field's is splat/strategy.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from endomd_batch.checkpoint_codec import (
    INT,
    TENSOR,
    Codec,
    Restore,
    decode_into,
    encode,
    field_codecs,
    state_field,
)
from endomd_batch.errors import InputError
from endomd_batch.geometry.se3 import quat_wxyz_from_matrix
from endomd_batch.slam.settings import DecompositionSettings
from endomd_batch.splat import Camera, GaussianField
from endomd_batch.splat.densify import pixel_gaussians
from endomd_batch.splat.field import FIELD, reset_gaussians
from endomd_batch.splat.render import FieldRender, render_field
from endomd_batch.splat.settings import RenderSettings


@dataclass
class TransientSet:
    """The transient Gaussians of one frame and how far they have been optimised."""

    position: int = state_field(INT)  # frame-store position of the frame the set belongs to
    field: GaussianField = state_field(FIELD)
    world_to_camera: torch.Tensor = state_field(TENSOR)  # (4, 4): the only view it is rendered in
    steps: int = state_field(INT, default=0)  # optimisation steps taken (recycling counts these)

    def render(self, camera: Camera, settings: RenderSettings) -> FieldRender:
        return render_field(self.field, camera, self.world_to_camera, settings)

    def state_dict(self) -> dict:
        return encode(self, field_codecs(self))

    @classmethod
    def from_state_dict(cls, state: dict, settings: DecompositionSettings,
                        device: torch.device | str | None = None) -> TransientSet:
        # decoded into a placeholder that carries the field's settings
        fresh = cls(-1, GaussianField.empty(settings.field), torch.eye(4))
        restore = Restore(None, None if device is None else torch.device(device))
        return decode_into(fresh, state, field_codecs(cls), restore)


def transient_set_codec(settings: DecompositionSettings) -> Codec:
    """A transient set as one value of a larger state."""
    return Codec(lambda ts: ts.state_dict(),
                 lambda d, r, fresh: TransientSet.from_state_dict(d, settings, r.device))


def sample_pixels(valid: torch.Tensor, n: int, rng: np.random.Generator,
                  weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(v, u) of n valid pixels: without replacement while there are enough, weighted by
    `weights` (e.g. the composite's residual) when given. Raises when no pixel is valid."""
    flat = valid.reshape(-1).nonzero().squeeze(1).cpu().numpy()
    if flat.size == 0:
        raise InputError("a transient set needs at least one pixel with valid depth")
    p = None
    if weights is not None:
        w = weights.detach().reshape(-1)[torch.from_numpy(flat).to(weights.device)]
        w = w.double().clamp_min(0).cpu().numpy()
        if w.sum() > 0:
            p = w / w.sum()
            # weighted draws without replacement need enough non-zero weights
            replace = int((p > 0).sum()) < n
        else:
            replace = flat.size < n
    else:
        replace = flat.size < n
    pick = rng.choice(flat.size, size=n, replace=replace, p=p)
    idx = torch.from_numpy(flat[np.sort(pick)]).to(valid.device)
    w_img = valid.shape[1]
    return idx // w_img, idx % w_img


def initial_scale_mm(depth_mm: torch.Tensor, camera: Camera, n: int,
                     settings: DecompositionSettings, area_px: float | None = None
                     ) -> torch.Tensor:
    """One sigma in mm at each depth: `scale_factor` × the mean spacing (px) of n samples spread
    over the frame (or over `area_px` pixels), so the set can cover the frame at any N_t and
    resolution."""
    area = camera.width * camera.height if area_px is None else area_px
    spacing_px = math.sqrt(area / n)
    return settings.scale_factor * spacing_px * depth_mm / camera.focal_mean


def new_params(v: torch.Tensor, u: torch.Tensor, rgb: torch.Tensor, depth_mm: torch.Tensor,
               camera: Camera, world_to_camera: torch.Tensor, n_total: int,
               settings: DecompositionSettings, area_px: float | None = None
               ) -> dict[str, torch.Tensor]:
    """Parameters of transient Gaussians at pixels (v, u): on the surface, the frame's colour,
    the small initial opacity, sized for a set of n_total spread over the frame (or over
    `area_px` pixels)."""
    scale = initial_scale_mm(depth_mm[v, u], camera, n_total, settings, area_px)
    return pixel_gaussians(v, u, rgb, depth_mm, camera, world_to_camera, scale,
                           settings.initial_opacity, isotropic=settings.field.isotropic)


MAX_PRIOR_OPACITY = 0.99  # keeps a carried opacity's logit finite and its gradient alive


def init_transient_set(position: int, rgb: torch.Tensor, depth_mm: torch.Tensor,
                       valid: torch.Tensor, camera: Camera, world_to_camera: torch.Tensor,
                       settings: DecompositionSettings, rng: np.random.Generator,
                       prior_alpha: torch.Tensor | None = None,
                       lens: torch.Tensor | None = None) -> TransientSet:
    """A frame's N_t transient Gaussians, back-projected from valid pixels drawn uniformly (Eq. 9).

    `prior_alpha` (H, W): the previous frame's rendered α^t (carry_as = alpha). Lens artefacts
    stay at their pixels, so each Gaussian starts at the opacity the previous frame's transient
    field had at its pixel, never below the small initial opacity.

    `lens` (H, W): the frame's lens evidence m_t. Up to `lens_evidence.transient_seed_share` of
    the N_t are drawn on the pixels it calls lens artefact (sized for that region), the rest as
    the paper samples; every Gaussian starts at the largest of the initial opacity, the carried
    prior and m_t at its pixel.
    """
    n = settings.transient_per_frame
    le = settings.lens_evidence
    seeded = None if lens is None else valid & (lens >= le.threshold)
    n_lens = 0 if seeded is None else min(int(seeded.sum()), int(le.transient_seed_share * n))
    w2c = world_to_camera.detach()
    if n_lens > 0:
        # the seeds cover the region called lens, so they are sized for it: sized for the
        # frame, they would spill over the tissue around it
        v1, u1 = sample_pixels(seeded, n_lens, rng)
        v2, u2 = sample_pixels(valid, n - n_lens, rng)
        v, u = torch.cat([v1, v2]), torch.cat([u1, u2])
        p1 = new_params(v1, u1, rgb, depth_mm, camera, w2c, n_lens, settings,
                        area_px=float(seeded.sum()))
        p2 = new_params(v2, u2, rgb, depth_mm, camera, w2c, n, settings)
        params = {k: torch.cat([p1[k], p2[k]]) for k in p1}
    else:
        v, u = sample_pixels(valid, n, rng)
        params = new_params(v, u, rgb, depth_mm, camera, w2c, n, settings)
    if prior_alpha is not None or n_lens > 0:
        a = torch.full_like(params["logit_opacities"], settings.initial_opacity)
        if prior_alpha is not None:
            a = prior_alpha.detach()[v, u].to(a)
        if n_lens > 0:
            a = torch.maximum(a, lens.detach()[v, u].to(a))
        params["logit_opacities"] = torch.logit(a.clamp(settings.initial_opacity,
                                                        MAX_PRIOR_OPACITY))
    return TransientSet(position, GaussianField(params, settings.field), w2c.clone())


def carry_transient_set(prev: TransientSet, position: int, world_to_camera: torch.Tensor,
                        settings: DecompositionSettings) -> TransientSet:
    """Frame t's set warm-started from frame t−1's: lens artefacts are fixed to the camera, so
    the previous set's Gaussians keep their camera coordinates (mean, size, opacity, colour) and
    thus their pixels; Adam starts afresh. Slots whose artefact has gone lose their contribution
    under w_tr and are recycled (Eq. 10) — the 'stale artifacts' the maintenance removes."""
    w2c = world_to_camera.detach()
    # world point in t−1 → camera t−1 → the same camera point in t → world
    move = torch.linalg.inv(w2c) @ prev.world_to_camera
    params = {k: v.detach().clone() for k, v in prev.field.params.items()}
    params["means"] = params["means"] @ move[:3, :3].T.to(params["means"]) + move[:3, 3].to(
        params["means"])
    if "quats" in params:  # rotate with the camera: q ← q_move ⊗ q
        qm = torch.as_tensor(quat_wxyz_from_matrix(move[:3, :3].double().cpu().numpy()),
                             dtype=params["quats"].dtype, device=params["quats"].device)
        params["quats"] = _quat_mul(qm.expand_as(params["quats"]), params["quats"])
    return TransientSet(position, GaussianField(params, settings.field), w2c.clone())


def _quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], -1)


def activity(ts: TransientSet, camera: Camera, settings: RenderSettings) -> torch.Tensor:
    """a_i (Eq. 10): each Gaussian's total blending weight over its frame, in pixels.

    rgb = Σ_i w_i(u) c_i per pixel and channel, so ∂(Σ rgb)/∂c_i = 3 Σ_u w_i(u): one backward
    pass of the set's own render (N_t Gaussians: cheap) gives every Gaussian's contribution.
    """
    colors = ts.field.params["colors"]
    ts.field.zero_grad()
    out = ts.render(camera, settings)
    (grad,) = torch.autograd.grad(out.rgb.sum(), colors, allow_unused=True)
    if grad is None:  # nothing reached the image
        return torch.zeros(len(ts.field), device=colors.device)
    return grad.detach().sum(1) / 3.0


def recycle(ts: TransientSet, camera: Camera, rgb: torch.Tensor, depth_mm: torch.Tensor,
            valid: torch.Tensor, residual: torch.Tensor, settings: DecompositionSettings,
            render_settings: RenderSettings, rng: np.random.Generator) -> int:
    """Replace the inactive Gaussians of a set in place (Eq. 10); returns how many.

    `residual`: (H, W) per-pixel error of the composite against the frame; re-sampled slots go
    where it is largest (drawn in proportion to it). Duplicates are copies of the most active
    Gaussians, offset by one sigma in a random direction, each sharing its source's opacity.
    """
    a = activity(ts, camera, render_settings)
    inactive = (a < settings.activity_min_px).nonzero().squeeze(1)
    k = inactive.numel()
    if k == 0:
        return 0
    f = ts.field
    n_dup = min(int(round(settings.recycle_duplicate_fraction * k)), len(f) - k)
    n_new = k - n_dup
    values: dict[str, list[torch.Tensor]] = {name: [] for name in f.params}
    if n_dup > 0:
        src = torch.argsort(a, descending=True, stable=True)[:n_dup]
        dirs = torch.from_numpy(rng.standard_normal((n_dup, 3))).to(f.means)
        dirs = dirs / dirs.norm(dim=1, keepdim=True).clamp_min(1e-9)
        sigma = f.log_scales.detach()[src].exp().mean(1, keepdim=True)
        for name, p in f.params.items():
            val = p.detach()[src].clone()
            if name == "means":
                val = val + dirs * sigma
            values[name].append(val)
    if n_new > 0:
        v, u = sample_pixels(valid, n_new, rng, weights=residual)
        fresh = new_params(v, u, rgb, depth_mm, camera, ts.world_to_camera,
                           settings.transient_per_frame, settings)
        for name in f.params:
            values[name].append(fresh[name].to(f.dtype))
    reset_gaussians(f, inactive, {name: torch.cat(vals) for name, vals in values.items()})
    return k


def composite_residual(pred_rgb: torch.Tensor, rgb: torch.Tensor,
                       valid: torch.Tensor) -> torch.Tensor:
    """(H, W) mean absolute colour error of the composite on valid pixels, 0 elsewhere (where
    re-sampled slots go)."""
    r = (pred_rgb.detach() - rgb).abs().mean(-1)
    return torch.where(valid, r, torch.zeros_like(r))


@dataclass(frozen=True)
class TransientRecycling:
    """The transient sets' strategy (Eq. 10), in the shape of gsplat's strategies: after each
    optimisation step of a set, every `recycle_every_iterations`-th step of that set (its own
    count, `TransientSet.steps`) recycles its inactive slots in place (`recycle`: the set keeps
    N_t Gaussians, field.reset_gaussians zeroes the overwritten rows' Adam moments)."""

    settings: DecompositionSettings
    render: RenderSettings

    def after_step(self, ts: TransientSet, camera: Camera, rgb: torch.Tensor,
                   depth_mm: torch.Tensor, valid: torch.Tensor, pred_rgb: torch.Tensor,
                   rng: np.random.Generator) -> int:
        """Slots recycled after the step `ts.steps` that the set just took (0 when not due).
        `pred_rgb`: the step's composite, before the step (where the set explained worst)."""
        if ts.steps % self.settings.recycle_every_iterations:
            return 0
        return recycle(ts, camera, rgb, depth_mm, valid, composite_residual(pred_rgb, rgb, valid),
                       self.settings, self.render, rng)
