"""Mapping (Eq. 5–10): the static field, and each mapped frame's transient set.

Frames arrive with a pose and the gate's verdict; the static field is only ever changed on
gated frames (safe mapping). Each mapped frame first gets new static Gaussians where the static
render at its pose does not explain it (the static strategy, splat/strategy.py), and its own
transient set (slam/transient.py); then `iterations` Adam steps alternate between the current
frame and keyframes of the mapping window (drawn with the run's seeded generator). A step renders
the static field and the target frame's transient set composited (Eq. 6), takes the loss of
Eq. 7–8 (slam/mapping_loss.py), steps both fields' optimisers, and lets the transient strategy
recycle (Eq. 10); after the frame the static strategy prunes when due. On a gate-closed frame
only its transient set is fitted over the frozen static render (the paper's transient-only
fitting), so the tracker still gets a transient mask for the next frame (Eq. 1). With
decomposition disabled the mapper is the single-field baseline (colour and depth L1 only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from endomd_batch.checkpoint_codec import BOOL, INT, Codec, Restore, decode_into, encode
from endomd_batch.slam.mapping_loss import MapView, mapping_loss
from endomd_batch.slam.provenance import (
    PROVENANCE,
    lens_sourced,
    record_provenance,
    with_provenance,
)
from endomd_batch.slam.settings import DecompositionSettings, MappingSettings
from endomd_batch.slam.transient import (
    TransientRecycling,
    TransientSet,
    carry_transient_set,
    init_transient_set,
    transient_set_codec,
)
from endomd_batch.splat import (
    Camera,
    DensifySettings,
    FieldSettings,
    GaussianField,
    PruneSettings,
    RenderSettings,
    render,
)
from endomd_batch.splat.field import FIELD, remove_gaussians
from endomd_batch.splat.render import (
    FieldRender,
    RenderResult,
    composite,
    depth_normals,
    light_factor,
    render_field,
)
from endomd_batch.splat.strategy import DensifyPruneStrategy

# A pixel its frame's transient set covers at least half (α^t ≥ 0.5) shows the artefact more
# than the tissue behind it in the composite (Eq. 6): no static Gaussian is densified there
# (occlusion-aware static), and frames.csv's `transient_fraction` counts it as covered.
COVERED_ALPHA_MIN = 0.5
# Static trust above one half: the lens evidence holds the pixel more likely tissue than not,
# so safe mapping with evidence densifies it; at or below, it is left to the transient field.
TRUSTED_MIN = 0.5


@dataclass(frozen=True)
class MapperSettings:
    """The config sections the mapper reads, and nothing else."""

    mapping: MappingSettings
    decomposition: DecompositionSettings
    field: FieldSettings
    render: RenderSettings
    densify: DensifySettings
    prune: PruneSettings

    @classmethod
    def from_config(cls, cfg) -> MapperSettings:
        """The sections of a run's config (EndoMDConfig) the mapper is handed."""
        return cls(mapping=cfg.mapping, decomposition=cfg.decomposition, field=cfg.field,
                   render=cfg.render, densify=cfg.densify, prune=cfg.prune)


@dataclass(frozen=True)
class MapStats:
    added: int
    pruned: int
    iterations: int
    final_loss: float
    recycled: int = 0  # transient slots recycled while mapping this frame


class StaticMapper:
    """The static field and the transient sets of the frames being mapped."""

    def __init__(self, settings: MapperSettings, camera: Camera, device: torch.device,
                 rng: np.random.Generator):
        self.settings = settings
        self.camera = camera
        self.device = device
        self.rng = rng
        # when the static field grows and is thinned; when the transient sets recycle (Eq. 10)
        self.static_strategy = DensifyPruneStrategy(settings.densify, settings.prune,
                                                    settings.mapping.prune_every_frames)
        self.transient_strategy = TransientRecycling(settings.decomposition, settings.render)
        # per-Gaussian normals only when the render shades with them (Lambert's cosine)
        self.field = GaussianField.empty(settings.field, device=device,
                                         normals=settings.render.light_cosine_exponent > 0)
        self.transients: dict[int, TransientSet] = {}
        self.last_transient: TransientSet | None = None  # the previous processed frame's set
        self.last_gated = True  # whether that frame was mapped (gate open) or fitted alone
        self.mapped_frames = 0
        with_provenance(self.field)

    @property
    def decomposition(self) -> bool:
        return self.settings.decomposition.enabled

    @property
    def provenance(self) -> torch.Tensor:
        """(N, 2) per static Gaussian: see `with_provenance`."""
        return self.field.buffers[PROVENANCE]

    # -- checkpoints ----------------------------------------------------------------------------
    def _state_codecs(self) -> dict[str, Codec]:
        """The mapper's checkpointed attributes, in decoding order (`last_transient` refers to
        one of `transients` when it is one)."""
        ts_codec = transient_set_codec(self.settings.decomposition)
        return {
            "field": FIELD,
            "transients": Codec(
                lambda sets: [ts_codec.encode(ts) for ts in sets.values()],
                lambda d, r, fresh: {ts.position: ts for ts in (ts_codec.decode(x, r, None)
                                                                for x in d)}),
            # the previous frame's set: usually one of `transients` (the same object, which
            # window steps keep optimising; stored as its position), else kept on its own
            "last_transient": Codec(
                lambda last: None if last is None else (
                    last.position if self.transients.get(last.position) is last
                    else ts_codec.encode(last)),
                lambda d, r, fresh: None if d is None else (
                    self.transients[d] if isinstance(d, int) else ts_codec.decode(d, r, None))),
            "last_gated": BOOL,
            "mapped_frames": INT,
        }

    def state_dict(self) -> dict:
        return encode(self, self._state_codecs())

    def load_state_dict(self, state: dict) -> None:
        decode_into(self, state, self._state_codecs(), Restore(None, self.device))

    def render(self, world_to_camera: torch.Tensor):
        with torch.no_grad():
            return render(self.field, self.camera, world_to_camera, self.settings.render)

    def transient_render(self, position: int) -> FieldRender | None:
        """The transient set of frame `position` rendered in its own view (no grad)."""
        ts = self.transients.get(position)
        if ts is None:
            return None
        with torch.no_grad():
            return ts.render(self.camera, self.settings.render)

    def release_transients(self, keep) -> None:
        """Free the slots of every frame not in `keep` (positions)."""
        keep = set(keep)
        for pos in [p for p in self.transients if p not in keep]:
            del self.transients[pos]

    def _new_transient_set(self, view: MapView, gated: bool) -> TransientSet | None:
        """Frame t's set, back-projected from the frame (Eq. 9). While the gate's verdict stays
        the same, frame t−1's evidence is carried (camera-attached): as the initial opacities
        (carry_as = alpha) or as the set itself (carry_as = gaussians, carry_transient_set).

        A change of verdict means the lens state changed — a flush began (the view is water) or
        ended (the lens was washed) — so the previous frame's artefacts are no prior for this one.
        """
        if not self.decomposition or not bool(view.valid.any()):
            return None
        d = self.settings.decomposition
        carry = d.carry and self.last_transient is not None and self.last_gated == gated
        self.last_gated = gated
        if carry and d.carry_as == "gaussians":
            ts = carry_transient_set(self.last_transient, view.position, view.world_to_camera, d)
        else:
            prior = None
            if carry:  # the previous frame's α^t, in its own view: the same pixels
                with torch.no_grad():
                    prior = self.last_transient.render(self.camera, self.settings.render).alpha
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
        return depth_normals(view.depth, self.camera, min_cos=self.settings.render.light_cosine_min)

    def _albedo(self, view: MapView, normals_cam: torch.Tensor | None) -> torch.Tensor:
        """The frame's colours divided by the camera light's factor at each pixel's surface point
        (render.light_factor), so that new static Gaussians render back to the observed colours
        (identity when the light model is off)."""
        r = self.settings.render
        if r.light_falloff_exponent == 0.0 and normals_cam is None:
            return view.rgb
        points = self.camera.pixel_rays(view.depth.device) * view.depth.unsqueeze(-1)
        return view.rgb / light_factor(points, normals_cam, r).unsqueeze(-1)

    def map_frame(self, view: MapView, window: list[MapView]) -> MapStats:
        """Gate open: grow the static field from the frame, then `iterations` steps of
        render → loss (Eq. 7–8) → step → strategy, then prune when the static strategy says so."""
        added = self._grow(view)
        loss_val, recycled = float("nan"), 0
        for _ in range(self.settings.mapping.iterations):
            target = self._draw_target(view, window)
            ts = self.transients.get(target.position) if self.decomposition else None
            out = self._render_step(target, ts)
            loss = mapping_loss(out, target, self.settings.mapping, self.settings.decomposition)
            loss.backward()
            self.field.step()
            if ts is not None:
                recycled += self._step_transient(ts, target, out.rgb)
            loss_val = float(loss.detach())
        self.mapped_frames += 1
        pruned = self._remove(self.static_strategy.after_frame(self.field, self.mapped_frames))
        return MapStats(added, pruned, self.settings.mapping.iterations, loss_val, recycled)

    def _grow(self, view: MapView) -> int:
        """The static strategy's densification from `view` (where the static render at its pose
        does not explain it), with each new Gaussian's source pixel recorded; also creates the
        frame's transient set. Returns how many Gaussians were added."""
        before = self.render(view.world_to_camera) if len(self.field) else None
        normals = self._normals(view)
        ts = self._new_transient_set(view, gated=True)
        depth = view.depth
        if ts is not None and self.settings.decomposition.occlusion_aware_static:
            with torch.no_grad():  # no static Gaussian where the frame's set covers the view
                covered = ts.render(self.camera, self.settings.render).alpha >= COVERED_ALPHA_MIN
            depth = torch.where(covered, torch.zeros_like(depth), depth)
        if view.trust is not None:  # safe mapping with evidence: none where untrusted
            depth = torch.where(view.trust > TRUSTED_MIN, depth, torch.zeros_like(depth))
        n_before = len(self.field)
        added = self.static_strategy.before_frame(
            self.field, self._albedo(view, normals), depth, self.camera, view.world_to_camera,
            render=before.static if before is not None else None, normals_cam=normals)
        record_provenance(self.field, n_before, view, self.camera)
        return added

    def _draw_target(self, view: MapView, window: list[MapView]) -> MapView:
        """The step's frame: the current one with probability current_frame_fraction (always
        without a window), else a keyframe of the window drawn uniformly (the run's generator)."""
        m = self.settings.mapping
        if not window or self.rng.random() < m.current_frame_fraction:
            return view
        return window[int(self.rng.integers(len(window)))]

    def _render_step(self, target: MapView, ts: TransientSet | None) -> RenderResult:
        """The static field (and the target's transient set, in its own view) at the target's
        pose, with fresh gradients."""
        self.field.zero_grad()
        if ts is None:
            return render(self.field, self.camera, target.world_to_camera, self.settings.render)
        ts.field.zero_grad()
        return render([self.field, ts.field], self.camera,
                      [target.world_to_camera, ts.world_to_camera], self.settings.render)

    def _step_transient(self, ts: TransientSet, view: MapView, pred_rgb: torch.Tensor) -> int:
        """One optimiser step of a transient set, then its strategy (recycling, Eq. 10)."""
        ts.field.step()
        ts.steps += 1
        return self.transient_strategy.after_step(ts, self.camera, view.rgb, view.depth,
                                                  view.valid, pred_rgb, self.rng)

    def _remove(self, mask: torch.Tensor | None) -> int:
        """Remove the static Gaussians in `mask` (with all the field keeps per Gaussian)."""
        n = 0 if mask is None else int(mask.sum())
        if n:
            remove_gaussians(self.field, mask)
        return n

    def forget_lens_pixels(self, lens_mask: np.ndarray, last_scene: np.ndarray, position: int,
                           window: int) -> int:
        """Retroactive clean-up of first sight: remove the static Gaussians densified within
        the last `window` frames from a pixel now called lens artefact and not confirmed as
        tissue since (`provenance.lens_sourced`). Returns how many were removed."""
        if window <= 0 or not lens_mask.any() or len(self.field) == 0:
            return 0
        hit = lens_sourced(self.provenance, lens_mask, last_scene, position, window)
        return self._remove(hit.to(self.field.device))

    def fit_transient_only(self, view: MapView) -> MapStats:
        """Gate closed: the static field stays frozen; fit only this frame's transient set over
        the static render at the (unreliable) pose estimate."""
        c, d = self.settings, self.settings.decomposition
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
            out = RenderResult(rgb=composite(static.static_rgb, tr.rgb, tr.alpha),
                               depth=static.depth, alpha=static.alpha,
                               static_rgb=static.static_rgb, static=static.static, transient=tr)
            # Eq. 7–8 as for a mapped frame; its depth and w_bg terms are constants here
            loss = mapping_loss(out, view, c.mapping, d)
            loss.backward()
            recycled += self._step_transient(ts, view, out.rgb)
            loss_val = float(loss.detach())
        return MapStats(0, 0, iters, loss_val, recycled)
