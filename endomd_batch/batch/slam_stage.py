"""The SLAM stage: a frame store in, trajectory, per-frame log and maps out.

The SLAM itself never touches the file system; this module reads its input and writes its outputs
(atomically)."""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endomd_batch.atomic import write_text_atomic
from endomd_batch.config import EndoMDConfig, config_to_yaml
from endomd_batch.data.framestore import FrameStore
from endomd_batch.export.frames_csv import write_frames_csv
from endomd_batch.export.transient import MASK_DIR, TransientWriter
from endomd_batch.export.tum import write_tum
from endomd_batch.matching.cache import CachedMatcher
from endomd_batch.matching.registry import build_matcher
from endomd_batch.slam.system import SlamResult, run_sequence
from endomd_batch.splat.ply import write_ply


@dataclass(frozen=True)
class SlamStageResult:
    out_dir: Path
    n_frames: int
    seconds: float
    n_static: int
    n_keyframes: int
    matcher_pairs_computed: int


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


def run_slam_stage(store_path: Path, out_dir: Path, cfg: EndoMDConfig,
                   progress: Callable[[int, int | None, object], None] | None = None
                   ) -> SlamStageResult:
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    with FrameStore(store_path) as store:
        matcher = CachedMatcher.open(build_matcher(cfg.matching), store_path, store_hash(store))
        _remove_transient_outputs(out_dir)  # a fresh run: no earlier run's masks stay behind
        writer = (TransientWriter(out_dir, store.width, store.height)
                  if cfg.decomposition.enabled else None)
        try:
            result = run_sequence(store, cfg, store.K, store.width, store.height, matcher,
                                  progress=progress, on_transient=writer)
            if writer is not None:
                writer.finish()
        finally:
            matcher.close()
            if writer is not None:
                writer.close()
        write_slam_outputs(out_dir, store, result, cfg)
    return SlamStageResult(out_dir, len(result.logs), time.perf_counter() - t0,
                           len(result.mapper.field), len(result.keyframes),
                           matcher.computed_pairs)


def _remove_transient_outputs(out_dir: Path) -> None:
    """A run without the transient field must not leave an earlier run's masks beside its map."""
    import shutil

    from endomd_batch.export.transient import RENDERS_NAME

    shutil.rmtree(out_dir / MASK_DIR, ignore_errors=True)
    (out_dir / RENDERS_NAME).unlink(missing_ok=True)
