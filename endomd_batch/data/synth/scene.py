"""The synthetic sequence's scene, everything but the pixels: flush schedule, camera steps,
colon mesh and texture, trajectory and lens plan, each drawn from its own child stream of the
spec's seed (`streams`), so switching a degradation off leaves the rest unchanged."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endomd_batch.data.synth import writer
from endomd_batch.data.synth.colon import ColonMesh, build_colon
from endomd_batch.data.synth.degrade import Blob, plan_contamination, plan_flushes
from endomd_batch.data.synth.lens_artefacts import plan_more_lens, set_depth_modes
from endomd_batch.data.synth.spec import SynthSpec
from endomd_batch.data.synth.texture import MucosaTexture
from endomd_batch.data.synth.trajectory import build_trajectory, colon_span, plan_steps

# the root's first nine child streams (the original components) and the later ones, spawned after
# them so the first nine never change: 0–4 the later lens artefact families (stuck debris,
# ball-lens, sliding and stuck drops, films), 5 depth modes, 6 depth noise, 7 spare
N_BASE_STREAMS = 9
N_LATER_STREAMS = 8


def streams(seed: int) -> tuple[list[np.random.Generator], list[np.random.Generator]]:
    """The seed's base and later child generators (N_BASE_STREAMS, N_LATER_STREAMS)."""
    root = np.random.default_rng(seed)
    base = root.spawn(N_BASE_STREAMS)
    return base, root.spawn(N_LATER_STREAMS)


@dataclass
class Scene:
    """What every frame of the sequence shares."""

    colon: ColonMesh
    texture: MucosaTexture
    poses: np.ndarray
    flushes: list[tuple[int, int]]
    blobs: list[Blob]


def build_scene(spec: SynthSpec) -> Scene:
    """Everything but the pixels: colon, texture, poses (as written to pose.txt), lens plan."""
    base, later = streams(spec.seed)
    (r_flush, r_steps, r_colon, r_tex, r_traj, r_drops, r_debris, _r_noise, _r_fx) = base
    flushes = plan_flushes(r_flush, spec.frames, spec.flush_count, spec.flush_frames)
    steps = plan_steps(r_steps, spec.frames, spec.speed_median_mm, spec.speed_max_mm, flushes,
                       spec.flush_travel_mm, spec.retreat_mm, spec.retreat_at)
    ell0, ell1 = colon_span(steps)
    colon = build_colon(r_colon, ell0, ell1, spec.colon_radius_mm, spec.radius_variation,
                        spec.fold_spacing_mm, spec.fold_depth_mm, spec.bend_radius_mm)
    texture = MucosaTexture(r_tex, ell0, ell1, colon.circumference_mm)
    traj = build_trajectory(r_traj, colon, steps, spec.wobble_mm, spec.wobble_deg, spec.roll_deg)
    # render with exactly the poses readers will parse from pose.txt
    poses = np.stack([writer.parse_pose_line(writer.pose_line(p)) for p in traj.poses])
    aspect = spec.width / spec.height
    drops: list[Blob] = []
    debris: list[Blob] = []
    rr = spec.artefact_radius_range
    if spec.drops and spec.drop_count:
        drops = plan_contamination(r_drops, spec.frames, "drop", spec.drop_count,
                                   spec.drop_radius, spec.drift, spec.lifetime_frames, aspect,
                                   flushes, rr)
    if spec.debris and spec.debris_count:
        debris = plan_contamination(r_debris, spec.frames, "debris", spec.debris_count,
                                    spec.debris_radius, spec.drift, spec.lifetime_frames, aspect,
                                    flushes, rr)
    more = plan_more_lens(spec, later, flushes)
    set_depth_modes(spec, [drops, debris, *more], later[5])
    blobs = [b for family in (drops, debris, *more) for b in family]
    return Scene(colon=colon, texture=texture, poses=poses, flushes=flushes, blobs=blobs)
