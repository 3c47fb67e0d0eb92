"""Mapping (Eq. 5–9): the static field, and each mapped frame's transient set.

Frames arrive with a pose and the gate's verdict; the static field is only ever changed on
gated frames (safe mapping). Each mapped frame first gets new static Gaussians where the static
render at its pose does not explain it (silhouette low or depth behind the observation), and its
own transient set (slam/transient.py); then `iterations` Adam steps alternate between the current
frame and keyframes of the mapping window (drawn with the run's seeded generator). A step renders
the static field and the target frame's transient set, composites them (Eq. 6) and minimises
λ_rgb·L1(Î, I) + λ_d·L1(D̂^s, D) + w_tr·mean(α^t) + w_bg·mean(1 − α^s) (Eq. 7): depth supervises
the static field only, and nothing but the frames themselves is used (self-supervised). On a
gate-closed frame only its transient set is fitted over the frozen static render (the paper's
transient-only fitting), so the tracker still gets a transient mask for the next frame (Eq. 1).
With decomposition disabled the mapper is the single-field baseline (colour and depth L1 only).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from endomd_batch.config.models import EndoMDConfig
from endomd_batch.slam.transient import (
    TransientSet,
    carry_transient_set,
    init_transient_set,
    recycle,
)
from endomd_batch.splat import Camera, GaussianField, render
from endomd_batch.splat.densify import densify_from_frame, prune_mask
from endomd_batch.splat.field import remove_gaussians
from endomd_batch.splat.render import (
    FieldRender,
    RenderResult,
    depth_normals,
    light_factor,
    render_field,
)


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


@dataclass(frozen=True)
class MapStats:
    added: int
    pruned: int
    iterations: int
    final_loss: float
    recycled: int = 0  # transient slots recycled while mapping this frame


def mapping_loss(out: RenderResult, view: MapView, cfg: EndoMDConfig) -> torch.Tensor:
    """Eq. 7 over pixels with valid depth: λ_rgb·L1(Î, I) + λ_d·L1(D̂^s, D), plus with a transient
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
    if view.trust is not None:
        w = view.trust
        if out.transient is not None:  # the static render detached where it is not trusted
            held = composite(out.static_rgb.detach(), out.transient)
            err_rgb = w * err_rgb + (1.0 - w) * (held - view.rgb).abs().sum(-1)
        else:
            err_rgb = w * err_rgb
    l_rgb = err_rgb[m].sum() / (3 * n)
    err_d = (out.depth - view.depth).abs()
    d = cfg.decomposition
    if out.transient is not None and d.occlusion_aware_static:
        err_d = err_d * (1.0 - out.transient.alpha.detach())  # the static is hidden there
    if view.trust is not None:
        err_d = err_d * view.trust
    l_d = err_d[m].sum() / n
    loss = cfg.mapping.lambda_rgb * l_rgb + cfg.mapping.lambda_depth * l_d
    if out.transient is not None:
        a_t = out.transient.alpha if view.lens is None else out.transient.alpha * (1.0 - view.lens)
        loss = (loss + d.w_transient * a_t[m].sum() / n
                + d.w_background * (1.0 - out.alpha[m]).sum() / n)
    return loss


def composite(static_rgb: torch.Tensor, transient: FieldRender) -> torch.Tensor:
    """Eq. 6: Î = Î^t + (1 − α^t) ⊙ Î^s."""
    return transient.rgb + (1.0 - transient.alpha).unsqueeze(-1) * static_rgb


def residual_map(pred_rgb: torch.Tensor, view: MapView) -> torch.Tensor:
    """(H, W) mean absolute colour error on valid pixels, 0 elsewhere (where to re-sample)."""
    r = (pred_rgb.detach() - view.rgb).abs().mean(-1)
    return torch.where(view.valid, r, torch.zeros_like(r))


class StaticMapper:
    """The static field and the transient sets of the frames being mapped."""

    def __init__(self, cfg: EndoMDConfig, camera: Camera, device: torch.device,
                 rng: np.random.Generator):
        self.cfg = cfg
        self.camera = camera
        self.device = device
        self.rng = rng
        # per-Gaussian normals only when the render shades with them (Lambert's cosine)
        self.field = GaussianField.empty(cfg.field, device=device,
                                         normals=cfg.render.light_cosine_exponent > 0)
        self.transients: dict[int, TransientSet] = {}
        self.last_transient: TransientSet | None = None  # the previous processed frame's set
        self.last_gated = True  # whether that frame was mapped (gate open) or fitted alone
        self.mapped_frames = 0
        # per static Gaussian: the frame-store position and pixel (v·W + u) it was densified
        # from, so evidence that arrives later can remove what came from an artefact
        self.provenance = torch.zeros((0, 2), dtype=torch.int64, device=device)

    @property
    def decomposition(self) -> bool:
        return self.cfg.decomposition.enabled

    # -- checkpoints ----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        last = self.last_transient
        return {
            "field": self.field.state_dict(),
            "transients": [ts.state_dict() for ts in self.transients.values()],
            # the previous frame's set: usually one of `transients` (the same object, which
            # window steps keep optimising), else kept on its own
            "last_transient": None if last is None else (
                last.position if self.transients.get(last.position) is last
                else last.state_dict()),
            "last_gated": self.last_gated,
            "mapped_frames": self.mapped_frames,
            "provenance": self.provenance.detach().cpu().clone(),
        }

    def load_state_dict(self, state: dict) -> None:
        d = self.cfg.decomposition
        self.field = GaussianField.from_state_dict(state["field"], self.cfg.field, self.device)
        self.transients = {}
        for ts_state in state["transients"]:
            ts = TransientSet.from_state_dict(ts_state, d, self.device)
            self.transients[ts.position] = ts
        last = state["last_transient"]
        if last is None:
            self.last_transient = None
        elif isinstance(last, int):
            self.last_transient = self.transients[last]
        else:
            self.last_transient = TransientSet.from_state_dict(last, d, self.device)
        self.last_gated = bool(state["last_gated"])
        self.mapped_frames = int(state["mapped_frames"])
        prov = state.get("provenance")
        self.provenance = (torch.full((len(self.field), 2), -1, dtype=torch.int64)
                           if prov is None else prov).to(self.device)

    def render(self, world_to_camera: torch.Tensor):
        with torch.no_grad():
            return render(self.field, self.camera, world_to_camera, self.cfg.render)

    def transient_render(self, position: int) -> FieldRender | None:
        """The transient set of frame `position` rendered in its own view (no grad)."""
        ts = self.transients.get(position)
        if ts is None:
            return None
        with torch.no_grad():
            return ts.render(self.camera, self.cfg.render)

    def release_transients(self, keep) -> None:
        """Free the slots of every frame not in `keep` (positions)."""
        keep = set(keep)
        for pos in [p for p in self.transients if p not in keep]:
            del self.transients[pos]

    def _new_transient_set(self, view: MapView, gated: bool) -> TransientSet | None:
        """Frame t's set, back-projected from the frame (Eq. 8). While the gate's verdict stays
        the same, frame t−1's evidence is carried (camera-attached): as the initial opacities
        (carry_as = alpha) or as the set itself (carry_as = gaussians, carry_transient_set).

        A change of verdict means the lens state changed — a flush began (the view is water) or
        ended (the lens was washed) — so the previous frame's artefacts are no prior for this one.
        """
        if not self.decomposition or not bool(view.valid.any()):
            return None
        d = self.cfg.decomposition
        carry = d.carry and self.last_transient is not None and self.last_gated == gated
        self.last_gated = gated
        if carry and d.carry_as == "gaussians":
            ts = carry_transient_set(self.last_transient, view.position, view.world_to_camera, d)
        else:
            prior = None
            if carry:  # the previous frame's α^t, in its own view: the same pixels
                with torch.no_grad():
                    prior = self.last_transient.render(self.camera, self.cfg.render).alpha
            ts = init_transient_set(view.position, view.rgb, view.depth, view.valid, self.camera,
                                    view.world_to_camera, d, self.rng, prior_alpha=prior,
                                    lens=view.lens)
        self.transients[view.position] = ts
        self.last_transient = ts
        return ts

    def _normals(self, view: MapView) -> torch.Tensor | None:
        """The frame's camera-frame surface normals from its depth, when the field stores them."""
        if self.field.normals is None:
            return None
        return depth_normals(view.depth, self.camera, min_cos=self.cfg.render.light_cosine_min)

    def _albedo(self, view: MapView, normals_cam: torch.Tensor | None) -> torch.Tensor:
        """The frame's colours divided by the camera light's factor at each pixel's surface point
        (render.light_factor), so that new static Gaussians render back to the observed colours
        (identity when the light model is off)."""
        r = self.cfg.render
        if r.light_falloff_exponent == 0.0 and normals_cam is None:
            return view.rgb
        points = self.camera.pixel_rays(view.depth.device) * view.depth.unsqueeze(-1)
        return view.rgb / light_factor(points, normals_cam, r).unsqueeze(-1)

    def _maybe_recycle(self, ts: TransientSet, view: MapView, pred_rgb: torch.Tensor) -> int:
        d = self.cfg.decomposition
        if ts.steps % d.recycle_every_iterations:
            return 0
        return recycle(ts, self.camera, view.rgb, view.depth, view.valid,
                       residual_map(pred_rgb, view), d, self.cfg.render, self.rng)

    def map_frame(self, view: MapView, window: list[MapView]) -> MapStats:
        c = self.cfg
        before = self.render(view.world_to_camera) if len(self.field) else None
        normals = self._normals(view)
        ts = self._new_transient_set(view, gated=True)
        depth = view.depth
        if ts is not None and c.decomposition.occlusion_aware_static:
            with torch.no_grad():  # no static Gaussian where the frame's set covers the view
                covered = ts.render(self.camera, c.render).alpha >= 0.5
            depth = torch.where(covered, torch.zeros_like(depth), depth)
        if view.trust is not None:  # safe mapping with evidence: none where untrusted
            depth = torch.where(view.trust > 0.5, depth, torch.zeros_like(depth))
        n_before = len(self.field)
        added = densify_from_frame(
            self.field, self._albedo(view, normals), depth, self.camera, view.world_to_camera,
            c.densify, render=before.static if before is not None else None, normals_cam=normals,
        )
        self._record_provenance(n_before, view)
        loss_val, recycled = float("nan"), 0
        for _ in range(c.mapping.iterations):
            use_current = not window or self.rng.random() < c.mapping.current_frame_fraction
            target = view if use_current else window[int(self.rng.integers(len(window)))]
            ts = self.transients.get(target.position) if self.decomposition else None
            self.field.zero_grad()
            if ts is None:
                out = render(self.field, self.camera, target.world_to_camera, c.render)
            else:
                ts.field.zero_grad()
                out = render([self.field, ts.field], self.camera,
                             [target.world_to_camera, ts.world_to_camera], c.render)
            loss = mapping_loss(out, target, c)
            loss.backward()
            self.field.step()
            if ts is not None:
                ts.field.step()
                ts.steps += 1
                recycled += self._maybe_recycle(ts, target, out.rgb)
            loss_val = float(loss.detach())
        self.mapped_frames += 1
        pruned = 0
        if self.mapped_frames % c.mapping.prune_every_frames == 0:
            pruned = self._remove(prune_mask(self.field, c.prune))
        return MapStats(added, pruned, c.mapping.iterations, loss_val, recycled)

    def _remove(self, mask: torch.Tensor) -> int:
        """Remove the static Gaussians in `mask` (with their Adam moments and provenance)."""
        n = int(mask.sum())
        if n:
            remove_gaussians(self.field, mask)
            self.provenance = self.provenance[~mask.to(self.provenance.device)]
        return n

    def _record_provenance(self, n_before: int, view: MapView) -> None:
        """The source pixel of each Gaussian densified from `view`: its mean projected back
        into the view (densification back-projects pixel centres, so this is exact)."""
        new = self.field.means.detach()[n_before:]
        if len(new) == 0:
            return
        w2c = view.world_to_camera.detach().to(new)
        p = new @ w2c[:3, :3].T + w2c[:3, 3]
        cam = self.camera
        z = p[:, 2].clamp_min(1e-9)
        u = (cam.fx * p[:, 0] / z + cam.cx).round().long().clamp(0, cam.width - 1)
        v = (cam.fy * p[:, 1] / z + cam.cy).round().long().clamp(0, cam.height - 1)
        rows = torch.stack([torch.full_like(u, view.position), v * cam.width + u], 1)
        self.provenance = torch.cat([self.provenance, rows.to(self.provenance.device)])

    def forget_lens_pixels(self, lens_mask: np.ndarray, last_scene: np.ndarray, position: int,
                           window: int) -> int:
        """Retroactive clean-up of first sight: remove the static Gaussians densified within
        the last `window` frames from a pixel that is now called lens artefact (`lens_mask`,
        dilated by one pixel: a Gaussian covers its pixel's neighbours) and that was not
        confirmed as tissue since (`last_scene`: per pixel, the position it last was). The
        artefact is fixed to the lens, so it sat on the same pixels when those frames were
        densified. Returns how many were removed."""
        if window <= 0 or not lens_mask.any() or len(self.field) == 0:
            return 0
        grown = cv2.dilate(lens_mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        flat = torch.from_numpy(grown.reshape(-1)).to(self.provenance.device)
        since = torch.from_numpy(last_scene.reshape(-1)).to(self.provenance.device)
        src, pix = self.provenance[:, 0], self.provenance[:, 1]
        ok = pix >= 0
        pix_c = pix.clamp_min(0)
        hit = ok & flat[pix_c] & (src > since[pix_c]) & (src >= position - window)
        return self._remove(hit.to(self.field.device))

    def fit_transient_only(self, view: MapView) -> MapStats:
        """Gate closed: the static field stays frozen; fit only this frame's transient set over
        the static render at the (unreliable) pose estimate."""
        c, d = self.cfg, self.cfg.decomposition
        ts = self._new_transient_set(view, gated=False)
        iters = c.mapping.iterations if d.transient_only_iterations is None \
            else d.transient_only_iterations
        if ts is None or iters == 0:
            return MapStats(0, 0, 0, float("nan"))
        static = self.render(view.world_to_camera)  # frozen: rendered once
        loss_val, recycled = float("nan"), 0
        for _ in range(iters):
            ts.field.zero_grad()
            tr = render_field(ts.field, self.camera, ts.world_to_camera, c.render)
            out = RenderResult(rgb=composite(static.static_rgb, tr), depth=static.depth,
                               alpha=static.alpha, static_rgb=static.static_rgb,
                               static=static.static, transient=tr)
            # Eq. 7 as for a mapped frame; its depth and w_bg terms are constants here
            loss = mapping_loss(out, view, c)
            loss.backward()
            ts.field.step()
            ts.steps += 1
            recycled += self._maybe_recycle(ts, view, out.rgb)
            loss_val = float(loss.detach())
        return MapStats(0, 0, iters, loss_val, recycled)
