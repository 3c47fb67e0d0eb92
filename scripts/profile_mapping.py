#!/usr/bin/env python
"""Where the SLAM's mapping time goes: per-phase wall time on a synthetic sequence.

Runs the SLAM stage once over a synthetic degraded sequence (generated and ingested into a temp
folder) with the given config and wraps the mapping's phases in wall-clock timers (CPU tensors
run synchronously, so a phase's wall time is its cost): projection (forward), binning, blending
forward, blending backward, the rest of the backward pass (autograd of projection, lighting and
loss), densification + pruning, the loss, the Adam step; "other" is the rest of map_frame
(Python, lighting, compositing, normals, transient sets).

    .venv/bin/python scripts/profile_mapping.py [--frames 60] [--config configs/cpu.yaml]
        [--set render.backend=torch]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import functools
import tempfile
import time
from collections import defaultdict
from pathlib import Path

PHASES = ("projection", "binning", "blend fwd", "blend bwd", "autograd rest", "densify+prune",
          "loss", "adam step", "other")


def _timed(acc: dict, key: str, fn):
    @functools.wraps(fn)
    def wrapper(*a, **k):
        t0 = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            acc[key] += time.perf_counter() - t0
    return wrapper


def _instrument(acc: dict) -> None:
    """Wrap the phases' entry points (module attributes the callers look up at call time)."""
    import importlib

    import torch

    import endomd_batch.slam.mapper as mapper
    import endomd_batch.splat.raster_torch as rt
    import endomd_batch.splat.strategy as strategy
    from endomd_batch.splat.field import GaussianField

    render = importlib.import_module("endomd_batch.splat.render")  # the package exports a function of that name

    render.project = _timed(acc, "projection", render.project)
    rt.bin_tiles = _timed(acc, "binning", rt.bin_tiles)
    comp = rt._TileComposite
    comp.forward = staticmethod(_timed(acc, "blend fwd", comp.forward))
    comp.backward = staticmethod(_timed(acc, "blend bwd", comp.backward))
    try:
        import endomd_batch.splat.raster_cpp as rc
    except ImportError:
        rc = None
    if rc is not None:
        import endomd_batch.splat.project_cpp as pc  # the cpp backend's fused projection

        pc.project_fused = _timed(acc, "projection", pc.project_fused)
        for name, key in (("_bin", "binning"), ("_blend_forward", "blend fwd"),
                          ("_blend_backward", "blend bwd")):
            if hasattr(rc, name):
                setattr(rc, name, _timed(acc, key, getattr(rc, name)))
    for module in (mapper, strategy):  # the mapper and its static field's strategy
        for name in ("densify_from_frame", "prune", "prune_mask", "remove_gaussians"):
            if hasattr(module, name):  # whichever of these the module imports
                setattr(module, name, _timed(acc, "densify+prune", getattr(module, name)))
    mapper.mapping_loss = _timed(acc, "loss", mapper.mapping_loss)
    GaussianField.step = _timed(acc, "adam step", GaussianField.step)
    torch.Tensor.backward = _timed(acc, "backward total", torch.Tensor.backward)
    mapper.StaticMapper.map_frame = _timed(acc, "mapping total", mapper.StaticMapper.map_frame)
    mapper.StaticMapper.fit_transient_only = _timed(acc, "mapping total",
                                              mapper.StaticMapper.fit_transient_only)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--config", default="configs/cpu.yaml")
    ap.add_argument("--set", action="append", default=[], help="extra override k=v")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import torch

    from endomd_batch.config import load_config
    from endomd_batch.data.ingest import ingest_sequence
    from endomd_batch.data.synth import SynthSpec, generate_sequence
    from endomd_batch.job.slam_stage import run_slam_stage

    cfg = load_config(args.config, list(args.set))
    acc: dict = defaultdict(float)
    with tempfile.TemporaryDirectory(prefix="profile_mapping_") as tmp:
        work = Path(tmp)
        generate_sequence(work / "data", SynthSpec(name="prof", frames=args.frames, width=337,
                                                   height=270, seed=args.seed, flush_count=2,
                                                   flush_frames=8))
        store = work / "frames.h5"
        ingest_sequence(work / "data" / "prof", store, cfg.ingest)
        _instrument(acc)
        t0 = time.perf_counter()
        run_slam_stage(store, work / "out", cfg)
        wall = time.perf_counter() - t0
    total = acc["mapping total"]
    acc["autograd rest"] = acc["backward total"] - acc["blend bwd"]
    acc["other"] = total - sum(acc[p] for p in PHASES if p != "other")
    print(f"SLAM stage {wall:.1f} s over {args.frames} frames; mapping {total:.1f} s "
          f"({100 * total / wall:.0f} %); backend {cfg.render.backend}, "
          f"torch threads {torch.get_num_threads()}")
    print("| phase | s | share of mapping |")
    print("|---|---|---|")
    for p in PHASES:
        print(f"| {p} | {acc[p]:.2f} | {100 * acc[p] / total:.1f} % |")


if __name__ == "__main__":
    main()
