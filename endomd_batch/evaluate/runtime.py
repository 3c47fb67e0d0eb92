"""Runtime figures of a run, from the per-frame timings the SLAM loop logged in frames.csv."""

from __future__ import annotations

import numpy as np

from endomd_batch.export.frames_csv import FrameRow


def runtime_metrics(rows: list[FrameRow], run_info: dict | None = None) -> dict:
    """Tracking and mapping s/frame (mean over processed frames) and the throughput they allow.

    track_ms/map_ms are wall-clock times measured by the SLAM loop per frame on the run's device
    (the mapper synchronises CUDA before reading its timer); frames the gate kept out of mapping
    have map_ms = 0 and count in the mean, so s/frame is what a whole sequence costs per frame.
    """
    if not rows:
        return {"available": False, "reason": "frames.csv has no frames"}
    track = np.asarray([r.track_ms for r in rows], np.float64) / 1000.0
    mapping = np.asarray([r.map_ms for r in rows], np.float64) / 1000.0
    mapped = np.asarray([r.mapped for r in rows])
    total = track + mapping
    return {
        "available": True,
        "n_frames": len(rows),
        "tracking_s_per_frame": float(track.mean()),
        "mapping_s_per_frame": float(mapping.mean()),
        "mapping_s_per_mapped_frame": float(mapping[mapped].mean()) if mapped.any() else None,
        "total_s_per_frame": float(total.mean()),
        "fps": float(1.0 / total.mean()) if total.mean() > 0 else None,
        "slam_seconds": float(total.sum()),
        "peak_memory_mb": (run_info or {}).get("peak_rss_mb"),
        "peak_gpu_memory_mb": (run_info or {}).get("cuda_peak_mb"),
        "peak_memory_note": "slam_run.json: peak resident memory of the process that ran the "
        "SLAM stage (includes what that process did before), and torch's peak CUDA allocation "
        "during the stage" if run_info else "not recorded: no slam_run.json beside the outputs",
        "source": "frames.csv track_ms/map_ms: per-frame wall clock measured inside the SLAM "
        "loop on the run's device (mapping timer after torch.cuda.synchronize on CUDA); "
        "excludes ingest, matching-cache I/O and export",
    }
