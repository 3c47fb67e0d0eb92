"""Named sets of hard lens settings for benchmarks: `SynthSpec(**hard_lens_options("high"), ...)`.

The default spec's drops and debris are easier than real lens contamination: they come and go
within a few hundred frames, drift slowly, refract weakly, and the lens is clean of anything
subtle. These presets turn on a mix of the later artefacts (`lens_artefacts`) as well; every
value below is chosen for a physical reason, given beside it. Their clean-lens control is
`SynthSpec(**hard_lens_options(s), ...).clean_lens()`.
"""

from __future__ import annotations

from typing import Any

SEVERITIES = ("medium", "high")


def hard_lens_options(severity: str) -> dict[str, Any]:
    """SynthSpec fields for a hard lens at `severity` ("medium" or "high"); merge them with the
    sequence's own fields (name, frames, size, seed, flushes, depth corruption...)."""
    if severity == "medium":
        return {
            # ordinary drops and debris stay on: most real lenses carry a few of each
            "drops": True, "drop_count": 3, "debris": True, "debris_count": 1,
            # one thin film after the first wetting: a smooth region ~ a third of the view
            # (radius 0.3 of the height), with a faint veil (≤ 5 % haze: the film is a few µm
            # thick and scatters little) and ~1 px of defocus at 270 px (σ 0.004 h)
            "film_count": 1, "film_radius": 0.3, "film_haze": 0.05, "film_blur": 0.004,
            # two sessile drops that act as lenses; 1.6×: a flat drop (contact angle ~40°)
            # has a long focal length, so it magnifies without inverting
            "refracting_drop_count": 2, "drop_magnification": 1.6, "drop_inverted": False,
            # one drop sliding down at 0.006 h/frame (≈ 1.6 px/frame at 270 px, ≈ 5 s to cross
            # the view at 30 fps): a drop at the edge of its pinning, in gravity's direction
            "sliding_drop_count": 1, "slide_speed": 0.006, "slide_direction_deg": 90.0,
            # one piece of dried mucus stuck for the whole sequence (a flush cannot lift it)
            "stuck_debris_count": 1,
            # drops and debris from 1.5 % to 12 % of the height: small beads to coin-sized drops
            "artefact_radius_range": (0.015, 0.12),
            # with depth corruption on, the estimator's failures vary per artefact
            "depth_corruption_mode": "mixed",
        }
    if severity == "high":
        return {
            "drops": True, "drop_count": 5, "debris": True, "debris_count": 3,
            # two films, up to 15 % haze (a thicker, uneven film right after a flush) and ~2 px
            # of defocus at 270 px (σ 0.008 h)
            "film_count": 2, "film_radius": 0.4, "film_haze": 0.15, "film_blur": 0.008,
            # steeper, near-hemispherical drops (contact angle ~90°): short focal length, the
            # scene beyond it is a real, inverted image as through a ball lens, 2.5× magnified
            "refracting_drop_count": 3, "drop_magnification": 2.5, "drop_inverted": True,
            # two drops sliding at 0.012 h/frame (≈ 3 px/frame at 270 px), slightly off vertical:
            # the scope is rarely held exactly upright
            "sliding_drop_count": 2, "slide_speed": 0.012, "slide_direction_deg": 75.0,
            # a drop pinned in the window's recess and two debris blobs for the whole sequence:
            # the artefacts the lens evidence sees from frame 0, which flushes never clear
            "stuck_drop_count": 1, "stuck_debris_count": 2,
            # from 1 % (a few pixels: below the evidence's 7-px patch) to 18 % of the height
            "artefact_radius_range": (0.01, 0.18),
            "depth_corruption_mode": "mixed",
        }
    raise ValueError(f"unknown severity {severity!r}: one of {', '.join(SEVERITIES)}")
