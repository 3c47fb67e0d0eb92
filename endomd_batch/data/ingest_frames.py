"""The ingest's frame pipeline: decode, undistort and compress a sequence's frames in a thread
pool and write them to the frame store in frame order.

OpenCV and zlib release the GIL, so the threads run in parallel; one thread (the caller) writes
the chunks. The corner mask and the remap tables come from a few sampled frames, made while the
pool already decodes ahead.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import xxhash

from endomd_batch.data import c3vd
from endomd_batch.data.framestore import FrameStoreWriter
from endomd_batch.data.omni import OmniIntrinsics
from endomd_batch.data.settings import IngestSettings
from endomd_batch.data.undistort import (
    RemapTables,
    build_remap,
    corner_mask,
    fit_pinhole,
    remap_depth,
    remap_rgb,
)
from endomd_batch.errors import InputError


def write_frames(files: c3vd.SequenceFiles, ids: list[int], intr_native: OmniIntrinsics,
                  intr_path: Path, settings: IngestSettings, writer: FrameStoreWriter,
                  content, progress: Callable[[int, int], None] | None) -> FrameGeometry:
    """Decode, undistort and compress the frames `ids` in a thread pool and write them in order
    (their files' hashes into `content`); returns the geometry the sampled frames gave."""
    workers = settings.workers or (os.cpu_count() or 1)
    # A few evenly spaced frames give the corner mask; they are decoded once, first, and kept
    # for the main pass. The pool decodes ahead while the mask and the remap tables are made.
    k = min(settings.fov_mask_frames, len(ids))
    sample_ids = sorted({ids[int(j)] for j in np.linspace(0, len(ids) - 1, k).round()})
    tables_ready: Future[FrameGeometry] = Future()

    def work(i: int, sample: Future[_Decoded] | None) -> tuple[tuple[bytes, ...], bytes, bytes]:
        d = sample.result() if sample is not None else _decode(files, i)
        return _finish_frame(d, tables_ready.result(), settings, writer), d.rgb_hash, d.depth_hash

    pending: deque[Future] = deque()
    with ThreadPoolExecutor(max_workers=workers) as pool:
        try:
            # queued first, so no worker waits for the tables before they are all taken
            samples = {i: pool.submit(_decode, files, i) for i in sample_ids}
            sample_list = list(samples.values())
            order = iter(ids)

            def submit_next() -> None:
                i = next(order, None)
                if i is not None:
                    pending.append(pool.submit(work, i, samples.pop(i, None)))

            # besides two per worker, as many frames as there are samples: the pool decodes them
            # while this thread makes the geometry (≈ 0.2 s at 2 threads, about their decoding)
            # instead of waiting for it
            for _ in range(2 * workers + len(sample_ids)):
                submit_next()
            try:
                geom = _geometry([f.result() for f in sample_list], intr_native,
                                 intr_path, settings)
            except BaseException as exc:
                tables_ready.set_exception(exc)
                raise
            tables_ready.set_result(geom)
            del sample_list
            done = 0
            while pending:
                chunks, hr, hd = pending.popleft().result()
                writer.write_encoded(done, chunks)
                content.update(hr)
                content.update(hd)
                done += 1
                if progress is not None:
                    progress(done, len(ids))
                submit_next()
        finally:
            for f in pending:  # after an error: drop the frames not yet started
                f.cancel()
    return geom


@dataclass(frozen=True)
class _Decoded:
    """One frame's decoded source images and the hashes of their files' bytes."""

    rgb_path: Path
    depth_path: Path
    rgb: np.ndarray  # (H, W, 3) uint8
    code: np.ndarray  # (H, W) uint16 raw depth code
    rgb_hash: bytes
    depth_hash: bytes


@dataclass(frozen=True)
class FrameGeometry:
    """The source frames' size and the remap tables to the target pinhole."""

    source_size: tuple[int, int]
    tables: RemapTables


def _decode(files: c3vd.SequenceFiles, i: int) -> _Decoded:
    rgb_path, depth_path = files.rgb[i], files.depth[i]
    rgb_b = c3vd.read_bytes(rgb_path)
    dep_b = c3vd.read_bytes(depth_path)
    rgb = c3vd.decode_rgb(rgb_b, rgb_path)
    code = c3vd.decode_depth_raw(dep_b, depth_path)
    return _Decoded(rgb_path, depth_path, rgb, code, xxhash.xxh3_128_digest(rgb_b),
                    xxhash.xxh3_128_digest(dep_b))


def _geometry(samples: list[_Decoded], intr_native: OmniIntrinsics, intr_path: Path,
              settings: IngestSettings) -> FrameGeometry:
    """Corner mask, pinhole and remap tables from the sampled frames (the first sets the size)."""
    src_h, src_w = samples[0].rgb.shape[:2]
    for d in samples:
        _check_size(d, (src_w, src_h))
    intr = _match_intrinsics(intr_native, src_w, src_h, intr_path)
    valid_src = corner_mask([d.rgb for d in samples], settings.fov_mask_threshold)
    pinhole = fit_pinhole(intr, settings.width_px, settings.height_px, valid_src,
                          settings.fov_margin_px)
    return FrameGeometry((src_w, src_h), build_remap(intr, pinhole, valid_src))


def _match_intrinsics(intr: OmniIntrinsics, width: int, height: int, path: Path) -> OmniIntrinsics:
    if (intr.width, intr.height) == (width, height):
        return intr
    try:
        return intr.scaled(width, height)
    except InputError:
        raise InputError(
            f"frames are {width}x{height} but the intrinsics are for {intr.width}x{intr.height} "
            "(different aspect ratio)",
            path,
        ) from None


def _check_size(d: _Decoded, size: tuple[int, int]) -> None:
    """The RGB frame has the sequence's size (`size`: the first frame's), its depth the same."""
    h, w = d.rgb.shape[:2]
    if (w, h) != size:
        raise InputError(f"frame size {w}x{h} differs from {size[0]}x{size[1]}", d.rgb_path)
    if d.code.shape != (h, w):
        raise InputError(f"depth is {d.code.shape[1]}x{d.code.shape[0]} but its RGB frame is "
                         f"{w}x{h}", d.depth_path)


def _finish_frame(d: _Decoded, geom: FrameGeometry, settings: IngestSettings,
                  writer: FrameStoreWriter) -> tuple[bytes, ...]:
    """Undistort one decoded frame and compress its chunks."""
    _check_size(d, geom.source_size)
    rgb_out = remap_rgb(d.rgb, geom.tables)
    depth_out, valid_out = remap_depth(d.code, geom.tables, settings.depth_edge_rel_tol,
                                       c3vd.depth_mm_per_code(settings.depth_max_mm))
    return writer.encode(rgb_out, depth_out, valid_out)
