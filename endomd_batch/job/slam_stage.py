"""The SLAM stage: a frame store in, trajectory, per-frame log and maps out.

The SLAM itself never touches the file system; this module reads its input and writes its outputs
(atomically)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from endomd_batch.atomic import write_text_atomic
from endomd_batch.config import EndoMDConfig, config_to_yaml
from endomd_batch.data.framestore import FrameStore
from endomd_batch.export.frames_csv import write_frames_csv
from endomd_batch.export.transient import TransientWriter, remove_transient_outputs
from endomd_batch.export.tum import write_tum
from endomd_batch.fingerprints import store_hash
from endomd_batch.job.checkpoints import CheckpointStore, Loaded, result_config_hash
from endomd_batch.job.transient_resume import open_transient
from endomd_batch.matching.cache import CachedMatcher
from endomd_batch.matching.registry import build_matcher
from endomd_batch.outputs_contract import SequenceOutputs
from endomd_batch.slam.system import SlamResult, SlamSystem
from endomd_batch.splat.ply import write_ply
from endomd_batch.splat.render import resolve_backend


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


def write_slam_outputs(out_dir: Path, store: FrameStore, result: SlamResult,
                       cfg: EndoMDConfig) -> None:
    outs = SequenceOutputs(out_dir)
    outs.root.mkdir(parents=True, exist_ok=True)
    write_tum(outs.trajectory, result.frame_index, result.poses)
    if store.poses_gt is not None:
        # ground truth expressed in the estimate's world frame convention (first camera = origin)
        gt = np.linalg.inv(store.poses_gt[0]) @ store.poses_gt
        write_tum(outs.trajectory_gt, store.frame_index, gt)
    write_frames_csv(outs.frames_csv, result.logs)
    write_ply(outs.static_ply, result.mapper.field)
    write_text_atomic(outs.config, config_to_yaml(cfg))


def _peak_rss_mb() -> float | None:
    """Peak resident memory of this process so far (MB; Linux reports KiB), or None."""
    try:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    except (ImportError, OSError):
        return None


def _write_run_info(out_dir: Path, seconds: float, system: SlamSystem, n_frames: int,
                    loaded: Loaded | None) -> None:
    write_text_atomic(SequenceOutputs(out_dir).run_info, json.dumps({
        "seconds": seconds,
        "device": str(system.device),
        "frames": n_frames,
        "resumed_from": loaded.n_processed if loaded else None,
        "peak_rss_mb": _peak_rss_mb(),
        "cuda_peak_mb": (torch.cuda.max_memory_allocated(system.device) / 2**20
                         if system.device.type == "cuda" else None),
    }, indent=1) + "\n")


def try_restore(fresh: SlamSystem, store: FrameStore, candidate: Loaded) -> SlamSystem | str:
    """A new system like `fresh` holding `candidate`'s state, or why that state cannot be
    restored (e.g. a loop-state field added or removed since it was written)."""
    system = SlamSystem(fresh.cfg, store.K, store.width, store.height, fresh.matcher,
                        device=fresh.device)
    try:
        system.load_state_dict(candidate.state, store.frame)
    except torch.cuda.OutOfMemoryError:
        raise  # the machine's trouble, not the checkpoint's: keep it for the next attempt
    except (KeyError, ValueError, TypeError, IndexError, AttributeError, RuntimeError) as exc:
        detail = str(exc).splitlines()[0] if str(exc) else "no detail"
        return f"{type(exc).__name__}: {detail}"[:300]
    return system


def _resume(fresh: SlamSystem, store: FrameStore, ckpts: CheckpointStore, out_dir: Path,
            cfg: EndoMDConfig, resume: bool, transient_intact: bool, note: Callable[[str], None]
            ) -> tuple[SlamSystem, Loaded | None, TransientWriter | None]:
    """The system to run: restored from the newest usable checkpoint (with its transient rows),
    or `fresh` with the checkpoints cleared; what was loaded; the transient writer (None when
    the run exports no masks). A candidate is restored before any file is moved, so a state
    this version cannot restore is skipped like a truncated checkpoint."""
    found = ckpts.load_latest(note, lambda c: try_restore(fresh, store, c)) if resume else None
    loaded, system = found if found is not None else (None, fresh)
    writer = None
    if loaded is not None and cfg.decomposition.exports_masks:
        writer = open_transient(out_dir, store, loaded.n_processed, transient_intact)
        if writer is None:
            note(f"{loaded.path}: not resuming from it: the transient rows before it are "
                 "gone (merged into transient_renders.h5, which is missing or damaged)")
            loaded, system = None, fresh
    if loaded is None:
        ckpts.clear()
    if cfg.decomposition.exports_masks:
        if writer is None:
            writer = TransientWriter(out_dir, store.width, store.height, resume_at=0)
        system.on_transient = writer
    else:
        remove_transient_outputs(out_dir)
    return system, loaded, writer


def run_slam_stage(store_path: Path, out_dir: Path, cfg: EndoMDConfig,
                   progress: Callable[[int, int | None, object], None] | None = None,
                   resume: bool = True, report: Callable[[str], None] | None = None,
                   transient_intact: bool = True) -> SlamStageResult:
    """Run the SLAM over a frame store and write the sequence's outputs.

    Every `checkpoint.every_frames` frames the complete state goes to `<out_dir>/checkpoints/`
    (with the transient rows processed so far); with `resume`, a run finds the newest checkpoint
    of the same frame store, configuration and rasterizer backend and continues from it, giving
    the same result as an uninterrupted run. `report` receives a line for every checkpoint that
    could not be used. `transient_intact`: whether a finished run's transient outputs may seed a
    resume (False when the caller found them damaged: the run then starts over).
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    notes: list[str] = []

    def note(msg: str) -> None:
        notes.append(msg)
        if report is not None:
            report(msg)

    with FrameStore(store_path) as store:
        sh = store_hash(store.attrs)
        matcher = CachedMatcher.open(build_matcher(cfg.matching), store_path, sh)
        try:
            system = SlamSystem(cfg, store.K, store.width, store.height, matcher)
            if system.device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(system.device)
            ckpts = CheckpointStore(out_dir, sh, result_config_hash(cfg),
                                    resolve_backend(cfg.render, system.device),
                                    cfg.checkpoint.keep)
            system, loaded, writer = _resume(system, store, ckpts, out_dir, cfg, resume,
                                             transient_intact, note)
            n = len(store)
            every = cfg.checkpoint.every_frames
            for pos in range(0 if loaded is None else loaded.n_processed, n):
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
        _write_run_info(out_dir, time.perf_counter() - t0, system, len(result.logs), loaded)
    return SlamStageResult(out_dir, len(result.logs), time.perf_counter() - t0,
                           len(result.mapper.field), len(result.keyframes),
                           matcher.computed_pairs, loaded.n_processed if loaded else None,
                           tuple(notes))
