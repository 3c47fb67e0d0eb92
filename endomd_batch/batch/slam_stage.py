"""The SLAM stage: a frame store in, trajectory, per-frame log and maps out.

The SLAM itself never touches the file system; this module reads its input and writes its outputs
(atomically)."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from endomd_batch.atomic import write_text_atomic
from endomd_batch.batch.checkpoints import CheckpointStore, result_config_hash
from endomd_batch.config import EndoMDConfig, config_to_yaml
from endomd_batch.data.framestore import FrameStore
from endomd_batch.export.frames_csv import write_frames_csv
from endomd_batch.export.transient import (
    PARTS_DIR,
    RENDERS_NAME,
    TransientWriter,
    remove_transient_outputs,
)
from endomd_batch.export.tum import write_tum
from endomd_batch.matching.cache import CachedMatcher
from endomd_batch.matching.registry import build_matcher
from endomd_batch.slam.system import SlamResult, SlamSystem
from endomd_batch.splat.ply import write_ply


@dataclass(frozen=True)
class SlamStageResult:
    out_dir: Path
    n_frames: int
    seconds: float
    n_static: int
    n_keyframes: int
    matcher_pairs_computed: int
    resumed_from: int | None = None  # frames processed at the checkpoint the run resumed from
    notes: tuple[str, ...] = ()  # checkpoints skipped and why


def store_hash(store: FrameStore) -> str:
    a = store.attrs
    blob = json.dumps({"content": a.get("input_content_hash"), "params": a.get("ingest_params")},
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def write_slam_outputs(out_dir: Path, store: FrameStore, result: SlamResult,
                       cfg: EndoMDConfig) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    write_tum(out_dir / "trajectory.txt", result.frame_index, result.poses)
    if store.poses_gt is not None:
        # ground truth expressed in the estimate's world frame convention (first camera = origin)
        gt = np.linalg.inv(store.poses_gt[0]) @ store.poses_gt
        write_tum(out_dir / "trajectory_gt.txt", store.frame_index, gt)
    write_frames_csv(out_dir / "frames.csv", result.logs)
    write_ply(out_dir / "static_gaussians.ply", result.mapper.field)
    write_text_atomic(out_dir / "config.yaml", config_to_yaml(cfg))


RUN_INFO_NAME = "slam_run.json"
SEED_CHUNK_ROWS = 16  # rows copied at a time when a finished run's transient rows are re-split


def _part_rows(out_dir: Path, upto: int) -> int:
    """Transient rows the committed parts hold for frames before `upto` (-1: a part unreadable)."""
    import h5py

    rows = 0
    for p in (Path(out_dir) / PARTS_DIR).glob("*.h5"):
        if p.stem.isdigit() and int(p.stem) <= upto:
            try:
                with h5py.File(p, "r") as f:
                    rows += len(f["frame_index"])
            except Exception:  # noqa: BLE001 — h5py raises OSError, KeyError… on damage
                return -1
    return rows


def _open_transient(out_dir: Path, store: FrameStore, start: int,
                    intact: bool) -> TransientWriter | None:
    """The transient writer of a run resuming after `start` frames, or None when the rows
    before `start` are gone (the caller then starts over).

    An interrupted run has them in its parts. A finished run merged its parts into
    `transient_renders.h5` and removed them; when that file is intact (`intact`: its ledger
    record matched) its first `start` rows are split back into parts, so a finished run whose
    other outputs were damaged still resumes from its checkpoint."""
    import h5py

    if _part_rows(out_dir, start) == start:
        return TransientWriter(out_dir, store.width, store.height, resume_at=start)
    renders = out_dir / RENDERS_NAME
    if not intact or not renders.is_file():
        return None
    seed = out_dir / f".{RENDERS_NAME}.seed.part.h5"  # swept by the next job if we are killed
    os.replace(renders, seed)
    try:
        with h5py.File(seed, "r") as src:
            index = src["frame_index"][:start]
            if len(index) != start or not (index == store.frame_index[:start]).all():
                return None
            for part in (out_dir / PARTS_DIR).glob("*"):
                part.unlink()
            writer = TransientWriter(out_dir, store.width, store.height, resume_at=start)
            for i in range(0, start, SEED_CHUNK_ROWS):
                j = min(start, i + SEED_CHUNK_ROWS)
                writer.buffer = list(zip(index[i:j].tolist(), src["alpha"][i:j],
                                         src["rgb"][i:j], strict=True))
                writer.commit(j)
            return writer
    except Exception:  # noqa: BLE001 — an unreadable file: start over
        return None
    finally:
        with contextlib.suppress(FileNotFoundError):
            seed.unlink()


def _peak_rss_mb() -> float | None:
    """Peak resident memory of this process so far (MB; Linux reports KiB), or None."""
    try:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    except (ImportError, OSError):
        return None


def run_slam_stage(store_path: Path, out_dir: Path, cfg: EndoMDConfig,
                   progress: Callable[[int, int | None, object], None] | None = None,
                   resume: bool = True, report: Callable[[str], None] | None = None,
                   transient_intact: bool = True) -> SlamStageResult:
    """Run the SLAM over a frame store and write the sequence's outputs.

    Every `checkpoint.every_frames` frames the complete state goes to `<out_dir>/checkpoints/`
    (with the transient rows processed so far); with `resume`, a run finds the newest checkpoint
    of the same frame store and configuration and continues from it, giving the same result as an
    uninterrupted run. `report` receives a line for every checkpoint that could not be used.
    `transient_intact`: whether a finished run's transient outputs may seed a resume (False when
    the caller found them damaged: the run then starts over).
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    notes: list[str] = []

    def note(msg: str) -> None:
        notes.append(msg)
        if report is not None:
            report(msg)

    with FrameStore(store_path) as store:
        sh = store_hash(store)
        ckpts = CheckpointStore(out_dir, sh, result_config_hash(cfg), cfg.checkpoint.keep)
        matcher = CachedMatcher.open(build_matcher(cfg.matching), store_path, sh)
        writer = None
        try:
            system = SlamSystem(cfg, store.K, store.width, store.height, matcher)
            if system.device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(system.device)
            loaded = ckpts.load_latest(note) if resume else None
            if loaded is not None and cfg.decomposition.exports_masks:
                writer = _open_transient(out_dir, store, loaded.n_processed, transient_intact)
                if writer is None:
                    note(f"{loaded.path}: not resuming from it: the transient rows before it are "
                         "gone (merged into transient_renders.h5, which is missing or damaged)")
                    loaded = None
            start = 0
            if loaded is not None:
                system.load_state_dict(loaded.state, store.frame)
                start = loaded.n_processed
            else:
                ckpts.clear()
            if cfg.decomposition.exports_masks:
                if writer is None:
                    writer = TransientWriter(out_dir, store.width, store.height, resume_at=0)
                system.on_transient = writer
            else:
                remove_transient_outputs(out_dir)
            n = len(store)
            every = cfg.checkpoint.every_frames
            for pos in range(start, n):
                log = system.process(store.frame(pos))
                done = pos + 1
                if progress is not None:
                    progress(done, n, log)
                if every and done % every == 0 and done < n:
                    if writer is not None:
                        writer.commit(done)
                    ckpts.save(done, system.state_dict())
            if writer is not None:
                writer.finish(n)
            result = system.result()
        finally:
            matcher.close()
        write_slam_outputs(out_dir, store, result, cfg)
        write_text_atomic(out_dir / RUN_INFO_NAME, json.dumps({
            "seconds": time.perf_counter() - t0,
            "device": str(system.device),
            "frames": len(result.logs),
            "resumed_from": loaded.n_processed if loaded else None,
            "peak_rss_mb": _peak_rss_mb(),
            "cuda_peak_mb": (torch.cuda.max_memory_allocated(system.device) / 2**20
                             if system.device.type == "cuda" else None),
        }, indent=1) + "\n")
    return SlamStageResult(out_dir, len(result.logs), time.perf_counter() - t0,
                           len(result.mapper.field), len(result.keyframes),
                           matcher.computed_pairs, loaded.n_processed if loaded else None,
                           tuple(notes))
