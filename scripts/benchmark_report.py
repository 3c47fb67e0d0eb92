#!/usr/bin/env python
"""Cost of the report's per-sequence views at real and stress sizes: mesh decimation for the 3D
view, the Gaussians' centres, the three thumbnails, the lens timeline (every EXR read) and the
written page, each timed on its own, with the page's size and the process's peak RSS.

The sequence is an evaluated output folder (e.g. one of `process manifests/demo.yaml`'s); with
`--scale-mesh N` / `--gaussians M` it is copied to a temporary folder first and its mesh
subdivided N times (midpoint: ×4 triangles each, colours interpolated) and its Gaussians
repeated (with 0.3 mm jitter) to M, to see how the views hold at the sizes of long, full-resolution
sequences. Wall-clock times: run it on an otherwise idle machine, or compare rows of one run.

    .venv/bin/python scripts/benchmark_report.py OUTPUT_DIR [--scale-mesh 2] [--gaussians 500000]
"""

from __future__ import annotations

import argparse
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _stress_copy(src: Path, dst: Path, scale_mesh: int, gaussians: int) -> Path:
    import numpy as np
    import open3d as o3d
    from plyfile import PlyData, PlyElement

    from endomd_batch.outputs_contract import CHECKPOINT_DIR, SequenceOutputs

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(CHECKPOINT_DIR, "*.matches.*"))
    if scale_mesh:
        m = o3d.io.read_triangle_mesh(str(SequenceOutputs(dst).mesh))
        m = m.subdivide_midpoint(number_of_iterations=scale_mesh)
        o3d.io.write_triangle_mesh(str(SequenceOutputs(dst).mesh), m, write_ascii=False)
    if gaussians:
        v = PlyData.read(str(SequenceOutputs(dst).static_ply))["vertex"].data
        big = np.concatenate([v] * (gaussians // len(v) + 1))[:gaussians].copy()
        rng = np.random.default_rng(0)
        for c in "xyz":
            big[c] += rng.normal(0, 0.3, len(big)).astype(np.float32)
        PlyData([PlyElement.describe(big, "vertex")], text=False,
                byte_order="<").write(str(SequenceOutputs(dst).static_ply))
    return dst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("output_dir", type=Path, help="an evaluated sequence output folder")
    ap.add_argument("--scale-mesh", type=int, default=0, help="midpoint subdivisions (×4 each)")
    ap.add_argument("--gaussians", type=int, default=0, help="repeat the Gaussians to this many")
    args = ap.parse_args()

    import open3d  # noqa: F401  (imported before the clocks start: seconds on a cold start)
    import plotly.graph_objects  # noqa: F401

    from endomd_batch.data.framestore import FrameStore
    from endomd_batch.evaluate.groundtruth import default_gt_dir, read_labels
    from endomd_batch.evaluate.sequence import run_config
    from endomd_batch.export.frames_csv import read_frames_csv
    from endomd_batch.outputs_contract import SequenceOutputs
    from endomd_batch.report.html import sequence_page
    from endomd_batch.report.lens import lens_timeline
    from endomd_batch.report.thumbnails import write_thumbnails
    from endomd_batch.report.view3d import decimated_mesh, gaussian_points

    with tempfile.TemporaryDirectory(prefix="endomd-report-bench-") as tmp:
        seq = Path(args.output_dir)
        if args.scale_mesh or args.gaussians:
            seq = _stress_copy(seq, Path(tmp) / seq.name, args.scale_mesh, args.gaussians)
        page_dir = Path(tmp) / "page"
        page_dir.mkdir()
        rows = read_frames_csv(SequenceOutputs(seq).frames_csv)
        cfg = run_config(seq)
        out = []

        def timed(name, fn):
            t = time.perf_counter()
            res = fn()
            out.append((name, time.perf_counter() - t))
            return res

        (_, tri, _), n_tri = timed("decimate mesh (3D view)",
                                   lambda: decimated_mesh(SequenceOutputs(seq).mesh))
        (pts, _), n_g = timed("Gaussian centres", lambda: gaussian_points(
            SequenceOutputs(seq).static_ply))
        timed("three thumbnails", lambda: write_thumbnails(SequenceOutputs(seq).mesh, page_dir))
        with FrameStore(SequenceOutputs(seq).frame_store) as store:
            gt = default_gt_dir(store.attrs, seq.name)
        labels = read_labels(gt / "labels.csv") if gt and (gt / "labels.csv").is_file() else None
        timed(f"lens timeline ({len(rows)} EXRs)", lambda: lens_timeline(seq, rows, cfg, labels))
        page = timed("whole sequence page", lambda: sequence_page(seq, page_dir))
        print(f"{seq.name}: mesh {n_tri} -> {len(tri)} triangles, {n_g} Gaussians "
              f"({len(pts)} shown), {len(rows)} frames")
        print(f"{'step':32s} {'s':>8s}")
        for name, s in out:
            print(f"{name:32s} {s:8.2f}")
        print(f"{'page size (MB)':32s} {page.stat().st_size / 2**20:8.2f}")
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"{'peak RSS (MB)':32s} {rss:8.0f}")


if __name__ == "__main__":
    main()
