"""The map and trajectory phase of the hindsight pass: prune, then per reliable frame refine its
pose against the map and fit the map to it, with the final masks (dilated) left out.

The static field is the online map's, fitted by the SLAM's own mapper (slam/mapper.py) with the
transient field off — the masks do its job: `MapView.trust` = 1 − mask leaves masked pixels out of
the colour and depth terms and out of densification, so a surface is densified wherever a frame
sees it unobstructed. Gaussians the recording does not support are pruned first
(refine/support.py). The whole state (field with its Adam moments, poses, position in the pass,
the generator) is a `state_dict`, so a killed pass resumes to the same result.
"""

from __future__ import annotations

import bisect
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from endomd_batch.config.models import EndoMDConfig
from endomd_batch.data.framestore import Frame
from endomd_batch.refine.pose import downsampled, refine_pose
from endomd_batch.refine.support import SupportCounts, add_frame_votes
from endomd_batch.slam.mapper import MapperSettings, StaticMapper
from endomd_batch.slam.mapping_loss import MapView
from endomd_batch.slam.provenance import with_provenance
from endomd_batch.splat import Camera, GaussianField
from endomd_batch.splat.field import LR_KEYS, Gaussians, remove_gaussians
from endomd_batch.splat.settings import FieldSettings

HOLES_ONLY_MM = 1.0e9  # a depth-disagreement floor no reading reaches: growth into holes only


@dataclass
class RefitStats:
    pruned_unsupported: int = 0
    added: int = 0
    pruned: int = 0
    poses_refined: int = 0  # frames whose pose the correction moved (lower residual)
    pose_loss_before: float = 0.0  # sums over refined frames
    pose_loss_after: float = 0.0
    frames_fitted: int = 0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def dilated(mask: np.ndarray, px: int) -> np.ndarray:
    if px <= 0 or not mask.any():
        return mask
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.dilate(mask.astype(np.uint8), k).astype(bool)


def refit_field_settings(cfg: EndoMDConfig) -> FieldSettings:
    """The field's settings with the learning rates scaled by `refine.map_lr_scale`."""
    f = cfg.field
    scale = cfg.refine.map_lr_scale
    return f.model_copy(update={k: getattr(f, k) * scale for k in LR_KEYS.values()})


def refit_mapper_settings(cfg: EndoMDConfig) -> MapperSettings:
    """The mapper's sections for the re-fit: the transient field off, the re-fit's iteration
    count and learning rates, and growth only into holes. The online growth also adds a Gaussian
    where the frame reads a surface in front of the map; offline, the map's surface is what many
    frames agreed on, so a single frame's nearer reading is an artefact or noise, not tissue."""
    base = MapperSettings.from_config(cfg)
    mapping = base.mapping.model_copy(update={"iterations": cfg.refine.map_iterations})
    decomposition = base.decomposition.model_copy(update={"enabled": False})
    densify = base.densify.model_copy(update={"depth_error_min_mm": HOLES_ONLY_MM})
    return dataclasses.replace(base, mapping=mapping, decomposition=decomposition,
                               field=refit_field_settings(cfg), densify=densify)


def _snapshot(field: GaussianField) -> Gaussians:
    g = field.gaussians()
    d = lambda t: None if t is None else t.detach()  # noqa: E731
    return Gaussians(d(g.means), d(g.log_scales), d(g.logit_opacities), d(g.colors),
                     d(g.quats), d(g.normals))


class Refit:
    """The static field and the refined poses while the pass runs."""

    def __init__(self, cfg: EndoMDConfig, camera: Camera, device: torch.device,
                 field: GaussianField, poses: np.ndarray, reliable: list[bool]):
        self.cfg = cfg
        self.camera = camera
        self.device = device
        self.rng = np.random.default_rng(cfg.seed)
        self.mapper = StaticMapper(refit_mapper_settings(cfg), camera, device, self.rng)
        self.mapper.field = with_provenance(field)  # the online map's Gaussians: from no frame
        self.n_online = len(field)  # Gaussians of the online map
        self.poses = np.array(poses, np.float64)  # camera-to-world per store position
        self.reliable = list(reliable)
        self.next = 0  # (epoch · n + position) of the next frame to process
        self.stats = RefitStats()

    @property
    def field(self) -> GaussianField:
        return self.mapper.field

    def view(self, f: Frame, mask: np.ndarray) -> MapView:
        view = MapView.from_numpy(f.rgb, f.depth, f.valid, self.poses[f.position], self.device,
                                  f.position)
        keep = ~dilated(mask, self.cfg.refine.mask_dilate_px)
        view.trust = torch.from_numpy(keep.astype(np.float32)).to(self.device)
        return view

    # -- phase 1: what the recording does not support ------------------------------------------
    def prune_unsupported(self, frames: Callable[[], object], mask_of: Callable[[int], np.ndarray]
                          ) -> int:
        """One pass over the reliable frames counting support (refine/support.py); removes the
        Gaussians it rules out. `frames()` iterates the store's frames."""
        field = self.field
        if len(field) == 0:
            return 0
        counts = SupportCounts.zeros(len(field), self.device)
        means = field.means.detach()
        sigma = field.scales().detach().amax(1)
        for f in frames():
            if not self.reliable[f.position]:
                continue
            w2c = torch.from_numpy(np.linalg.inv(self.poses[f.position])).to(means)
            masked = dilated(mask_of(f.position), self.cfg.refine.mask_dilate_px)
            t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(self.device)  # noqa: E731
            add_frame_votes(counts, means, sigma, w2c, t(f.depth).to(means), t(f.valid), t(masked),
                            self.camera, self.cfg.refine.support_rel_tol)
        drop = counts.prune_mask()
        n = int(drop.sum())
        if n:
            remove_gaussians(field, drop)
        self.stats.pruned_unsupported = n
        return n

    # -- phase 2: the poses in order, then the map on frames drawn from the whole recording ----
    def schedule_length(self) -> int:
        """Steps of the pass: one per frame for the poses, then the map's draws."""
        r = self.cfg.refine
        poses = len(self.poses) if r.trajectory and r.pose_iterations else 0
        draws = r.map_epochs * sum(self.reliable) if r.map and r.map_iterations else 0
        return poses + draws

    def step(self, frame_of: Callable[[int], Frame], mask_of: Callable[[int], np.ndarray]
             ) -> None:
        """Step `self.next` of the schedule; advances it."""
        r = self.cfg.refine
        n_pose = len(self.poses) if r.trajectory and r.pose_iterations else 0
        k = self.next
        self.next += 1
        if k < n_pose:
            if self.reliable[k] and len(self.field):
                self._refine_pose(frame_of(k), mask_of(k))
            return
        positions = [i for i, ok in enumerate(self.reliable) if ok]
        pos = positions[int(self.rng.integers(len(positions)))]
        view = self.view(frame_of(pos), mask_of(pos))
        s = self.mapper.map_frame(view, [])
        self.stats.added += s.added
        self.stats.pruned += s.pruned
        self.stats.frames_fitted += 1

    def _refine_pose(self, f: Frame, mask: np.ndarray) -> None:
        m, r = self.cfg.mapping, self.cfg.refine
        view = self.view(f, mask)
        camera, view, trust = downsampled(self.camera, view, view.trust, r.pose_downsample)
        fit = refine_pose(_snapshot(self.field), camera, view, trust, self.cfg.render,
                          r.pose_iterations, r.pose_lr_rad, r.pose_lr_mm, m.lambda_rgb,
                          m.lambda_depth)
        if fit.loss_after < fit.loss_before:
            self.poses[f.position] = np.linalg.inv(fit.world_to_camera.double().cpu().numpy())
            self.stats.poses_refined += 1
            self.stats.pose_loss_before += fit.loss_before
            self.stats.pose_loss_after += fit.loss_after

    # -- checkpoints ----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"field": self.field.state_dict(), "poses": torch.from_numpy(self.poses.copy()),
                "next": self.next, "mapped_frames": self.mapper.mapped_frames,
                "rng": self.rng.bit_generator.state, "stats": self.stats.to_dict(),
                "n_online": self.n_online}

    def load_state_dict(self, state: dict) -> None:
        field = GaussianField.from_state_dict(state["field"], refit_field_settings(self.cfg),
                                              self.device)
        self.mapper.field = field  # its provenance travels with it
        self.poses = state["poses"].numpy().astype(np.float64).copy()
        self.next = int(state["next"])
        self.mapper.mapped_frames = int(state["mapped_frames"])
        self.rng.bit_generator.state = state["rng"]
        self.stats = RefitStats(**state["stats"])
        self.n_online = int(state["n_online"])


def carry_corrections(online: np.ndarray, refined: np.ndarray, reliable: list[bool]) -> np.ndarray:
    """Poses of the unreliable frames moved by their reliable neighbours' corrections (the
    world-side change refined·online⁻¹, interpolated between the two nearest reliable frames;
    the nearest one's at the ends): a blind interval keeps its shape and joins the refined
    frames around it."""
    from endomd_batch.slam.motion import interpolate

    out = refined.copy()
    idx = [i for i, ok in enumerate(reliable) if ok]
    if not idx:
        return online.copy()
    corr = {i: refined[i] @ np.linalg.inv(online[i]) for i in idx}
    for i, ok in enumerate(reliable):
        if ok:
            continue
        k = bisect.bisect_left(idx, i)  # idx[k-1] < i < idx[k]
        if 0 < k < len(idx):
            a, b = idx[k - 1], idx[k]
            c = interpolate(corr[a], corr[b], (i - a) / (b - a))
        else:
            c = corr[idx[k - 1] if k else idx[0]]
        out[i] = c @ online[i]
    return out
