"""The refine stage: the online SLAM's outputs (online/) and the frame store in, the refined
trajectory, static map and masks out under the sequence's usual names.

Phases (README "Hindsight pass"): masks from the whole recording (refine/masks.py) → the map's
unsupported Gaussians pruned → per reliable frame its pose refined and the map fitted
(refine/refit.py). The masks phase ends with a marker file; the map phase checkpoints every
`refine.checkpoint_every_frames` frames into refine_work/, so a killed stage resumes to the same
result. Every output is written atomically.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from endomd_batch.atomic import write_bytes_atomic, write_text_atomic
from endomd_batch.config import EndoMDConfig, config_to_yaml
from endomd_batch.data.framestore import Frame, FrameStore
from endomd_batch.device import resolve_device
from endomd_batch.errors import InputError
from endomd_batch.export.exr import mask_name, read_exr_channels, write_alpha_exr
from endomd_batch.export.frames_csv import read_frames_csv
from endomd_batch.export.tum import read_tum, write_tum
from endomd_batch.faults import fault_point
from endomd_batch.fingerprints import hash_files, hash_json, store_hash
from endomd_batch.outputs_contract import SequenceOutputs
from endomd_batch.refine.depth_trust import DepthUntrusted
from endomd_batch.refine.evidence import evidence_frame, scene_depth
from endomd_batch.refine.masks import MaskFrame, decide_masks
from endomd_batch.refine.refit import Refit, carry_corrections, refit_field_settings
from endomd_batch.splat import Camera, GaussianField
from endomd_batch.splat.ply import read_ply, write_ply
from endomd_batch.splat.render import resolve_backend
from endomd_batch.splat.static_map import StaticMapRenderer
from endomd_batch.stage_config import stage_config_hash

SCHEMA = 1
MASKS_DONE = "masks.json"  # in refine_work/: the masks phase finished for these inputs
CKPT_DIR = "checkpoints"


@dataclass(frozen=True)
class RefineStageResult:
    out_dir: Path
    n_frames: int
    seconds: float
    n_static: int
    stats: dict
    resumed_from: int | None = None


def online_inputs(online: SequenceOutputs) -> list[Path]:
    """The online outputs the pass reads (their content decides its result)."""
    return [online.trajectory, online.static_ply, online.frames_csv]


def _online_mask(online: SequenceOutputs, index: int, shape) -> tuple[np.ndarray, np.ndarray]:
    """(Y, lens) of the online EXR of an original frame index; zeros when it has none."""
    p = online.masks / mask_name(index)
    if not p.is_file():
        z = np.zeros(shape, np.float32)
        return z, z
    ch = read_exr_channels(p)
    y = ch.get("Y", np.zeros(shape, np.float32))
    return y, ch.get("lens", y)


def _run_masks(store: FrameStore, cfg: EndoMDConfig, outs: SequenceOutputs, poses: np.ndarray,
               reliable: list[bool], device: torch.device, tag: str,
               progress: Callable[[str, int, int], None] | None) -> None:
    """Write the final masks (transient/NNNN.exr: Y the mask, lens the soft posterior) for every
    frame, unless the marker says this was done for these inputs."""
    work = outs.refine_work
    marker = work / MASKS_DONE
    if marker.is_file() and json.loads(marker.read_text()).get("tag") == tag:
        return
    online = outs.online
    shape = (store.height, store.width)
    decided: set[int] = set()
    le = cfg.decomposition.lens_evidence
    if cfg.refine.masks:
        renderer = StaticMapRenderer(online.static_ply, store.K, store.width, store.height,
                                     cfg.render, device)

        def build(pos: int):
            f = store.frame(pos)
            r = renderer(poses[pos])
            depth, valid, near = scene_depth(f.depth, f.valid, r.depth, r.alpha,
                                             cfg.refine.depth_disagree_rel)
            untrusted.put(pos, near)
            return evidence_frame(pos, f.rgb, depth, valid, poses[pos], le)

        def emit(mf: MaskFrame) -> None:
            write_alpha_exr(outs.masks / mask_name(int(store.frame_index[mf.position])),
                            mf.mask.astype(np.float32), mf.lens)
            decided.add(mf.position)

        with DepthUntrusted.create(work / DepthUntrusted.NAME, len(store), shape) as untrusted:
            decide_masks(reliable, build, store.K, shape, le, cfg.refine, work / "evidence.h5",
                         emit, None if progress is None else (lambda d, n: progress("masks", d, n)))
    # the frames no evidence could decide (gate closed) keep the online masks
    for pos in range(len(store)):
        if pos in decided:
            continue
        idx = int(store.frame_index[pos])
        y, lens = _online_mask(online, idx, shape)
        if (online.masks / mask_name(idx)).is_file() or cfg.refine.masks:
            write_alpha_exr(outs.masks / mask_name(idx), y, lens)
    write_text_atomic(marker, json.dumps({"tag": tag}) + "\n")


def _final_mask(outs: SequenceOutputs, index: int, shape) -> np.ndarray:
    p = outs.masks / mask_name(index)
    if not p.is_file():
        return np.zeros(shape, bool)
    return read_exr_channels(p)["Y"] >= 0.5


def fit_mask_reader(outs: SequenceOutputs, frame_index: np.ndarray, shape, how: str
                    ) -> Callable[[int], np.ndarray]:
    """The pixels the re-fit leaves out, by store position (`refine.fit_exclusion`): the final
    mask, and with `agreed` only where the online pass's mask calls an artefact too — unless
    the online pass wrote no masks at all (decomposition and lens evidence off), when the final
    mask is the only detector there is."""
    agreed = how == "agreed" and any(outs.online.masks.glob("*.exr"))

    def mask_of(pos: int) -> np.ndarray:
        idx = int(frame_index[pos])
        final = _final_mask(outs, idx, shape)
        if not agreed or not final.any():
            return final
        return final & (_online_mask(outs.online, idx, shape)[0] >= 0.5)

    return mask_of


def _load_field(online: SequenceOutputs, cfg: EndoMDConfig, device) -> GaussianField:
    g = read_ply(online.static_ply, isotropic=cfg.field.isotropic, device=device)
    normals = g.normals
    if normals is None and cfg.render.light_cosine_exponent > 0:
        normals = torch.zeros_like(g.means)
    return GaussianField.from_tensors(g.means, g.log_scales, g.logit_opacities, g.colors,
                                      g.quats, refit_field_settings(cfg), normals=normals)


def _checkpoint(work: Path, tag: str, refit: Refit) -> None:
    import io

    buf = io.BytesIO()
    torch.save({"schema": SCHEMA, "tag": tag, "state": refit.state_dict()}, buf)
    write_bytes_atomic(work / CKPT_DIR / f"{refit.next:08d}.pt", buf.getvalue())
    for old in sorted((work / CKPT_DIR).glob("*.pt"))[:-1]:
        old.unlink(missing_ok=True)


def _resume(work: Path, tag: str, refit: Refit) -> int | None:
    """Load the newest usable checkpoint into `refit`; returns its position or None."""
    for p in sorted((work / CKPT_DIR).glob("*.pt"), reverse=True):
        try:
            blob = torch.load(p, map_location="cpu", weights_only=True)
            if blob.get("schema") != SCHEMA or blob.get("tag") != tag:
                continue
            refit.load_state_dict(blob["state"])
            return refit.next
        except Exception:  # truncated or of another version: try an older one, else start over
            continue
    return None


def _copy(src: Path, dst: Path) -> None:
    """dst ← src atomically (a hard link when the filesystem allows: stores run to GBs)."""
    if not src.is_file():
        dst.unlink(missing_ok=True)
        return
    tmp = dst.with_name(f".{dst.name}.link.part{dst.suffix}")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def _publish(outs: SequenceOutputs, cfg: EndoMDConfig, frame_index: np.ndarray,
             poses: np.ndarray, refit: Refit, run: dict) -> dict:
    """Write the refined trajectory and map, the online files the pass does not change, the
    config and refine_run.json; returns the re-fit's statistics."""
    online = outs.online
    write_tum(outs.trajectory, frame_index, poses)
    write_ply(outs.static_ply, refit.field)
    for name in ("frames_csv", "trajectory_gt", "transient_renders", "run_info"):
        _copy(getattr(online, name), getattr(outs, name))
    write_text_atomic(outs.config, config_to_yaml(cfg))
    stats = refit.stats.to_dict()
    write_text_atomic(outs.refine_run, json.dumps({
        "status": "ok", **run, "n_static": len(refit.field),
        "n_static_online": refit.n_online, "stats": stats,
        "switches": {"masks": cfg.refine.masks, "trajectory": cfg.refine.trajectory,
                     "map": cfg.refine.map},
    }, indent=1) + "\n")
    return stats


def run_refine_stage(store_path: Path, out_dir: Path, cfg: EndoMDConfig,
                     progress: Callable[[str, int, int], None] | None = None,
                     resume: bool = True, device: torch.device | None = None
                     ) -> RefineStageResult:
    """Run the hindsight pass over `<out_dir>/online/` and write the refined outputs into
    `out_dir`. `progress(phase, done, total)`."""
    t0, t_cpu = time.perf_counter(), time.process_time()
    outs = SequenceOutputs(out_dir)
    online = outs.online
    device = device or resolve_device(cfg.device)
    work = outs.refine_work
    if not resume and work.exists():
        shutil.rmtree(work)
    with FrameStore(store_path) as store:
        _, poses = read_tum(online.trajectory)
        rows = read_frames_csv(online.frames_csv)
        if len(rows) != len(store) or len(poses) != len(store):
            raise InputError(f"the online outputs hold {len(rows)} frames, the store "
                             f"{len(store)}: rerun the slam stage", online.root)
        reliable = [r.gate for r in rows]
        tag = hash_json([SCHEMA, store_hash(store.attrs), stage_config_hash(
            "refine", cfg.model_dump(mode="json")), hash_files(online_inputs(online)),
            resolve_backend(cfg.render, device)])
        _run_masks(store, cfg, outs, poses, reliable, device, tag, progress)
        shape = (store.height, store.width)
        camera = Camera.from_K(store.K, store.width, store.height)
        refit = Refit(cfg, camera, device, _load_field(online, cfg, device), poses, reliable)
        resumed = _resume(work, tag, refit) if resume else None
        mask_of = fit_mask_reader(outs, store.frame_index, shape, cfg.refine.fit_exclusion)
        n = len(store)
        untrusted = DepthUntrusted.open(work / DepthUntrusted.NAME)

        def frame_of(pos: int) -> Frame:
            f = store.frame(pos)
            if untrusted is None:
                return f
            return dataclasses.replace(f, valid=f.valid & ~untrusted.get(pos))

        if resumed is None and cfg.refine.map:
            refit.prune_unsupported(lambda: (frame_of(p) for p in range(n)), mask_of)
        total = refit.schedule_length()
        every = cfg.refine.checkpoint_every_frames
        while refit.next < total:
            fault_point("refine.step", str(refit.next))  # fault-injection tests
            refit.step(frame_of, mask_of)
            if progress is not None:
                progress("refit", refit.next, total)
            if every and refit.next % every == 0 and refit.next < total:
                _checkpoint(work, tag, refit)
        stats = _publish(outs, cfg, store.frame_index, carry_corrections(poses, refit.poses,
                                                                         reliable), refit, {
            "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - t_cpu,
            "frames": n, "resumed_from": resumed})
        if untrusted is not None:
            untrusted.close()
    shutil.rmtree(work, ignore_errors=True)
    return RefineStageResult(outs.root, n, time.perf_counter() - t0, len(refit.field), stats,
                             resumed)


def publish_online(outs: SequenceOutputs, reason: str) -> None:
    """The failed pass's stand-in: the online outputs under the usual names (masks included),
    and refine_run.json saying why. The masks phase's marker goes (the masks it stands for are
    replaced); the re-fit's checkpoints stay, so the retry resumes from them."""
    online = outs.online
    (outs.refine_work / MASKS_DONE).unlink(missing_ok=True)
    for name in ("trajectory", "trajectory_gt", "frames_csv", "static_ply", "config", "run_info",
                 "transient_renders"):
        _copy(getattr(online, name), getattr(outs, name))
    if outs.masks.is_dir():
        shutil.rmtree(outs.masks)
    if online.masks.is_dir():
        outs.masks.mkdir(parents=True, exist_ok=True)
        for p in sorted(online.masks.glob("*.exr")):
            _copy(p, outs.masks / p.name)
    write_text_atomic(outs.refine_run, json.dumps({"status": "failed", "reason": reason},
                                                  indent=1) + "\n")
