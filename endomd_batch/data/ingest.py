"""Ingest one C3VDv2 / C3VD v1 sequence into an HDF5 frame store.

Decoding, undistortion and chunk compression run in a thread pool (OpenCV and zlib release the
GIL); one thread writes the chunks in frame order. The store is written to a temporary file and
renamed into place, so a crash leaves no partial store. A store whose recorded input fingerprint
(files' names, sizes and mtimes, intrinsics, pose file, ingest parameters) matches is reused.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from endomd_batch.atomic import atomic_path
from endomd_batch.config.models import IngestSettings
from endomd_batch.data import c3vd
from endomd_batch.data.framestore import SCHEMA_VERSION, FrameStoreWriter
from endomd_batch.data.omni import OmniIntrinsics, read_intrinsics
from endomd_batch.data.summary import find_summary_sheet, read_summary_sheet
from endomd_batch.data.undistort import (
    RemapTables,
    build_remap,
    corner_mask,
    fit_pinhole,
    remap_depth,
    remap_rgb,
)
from endomd_batch.errors import InputError


@dataclass(frozen=True)
class FrameRange:
    """Frames start ≤ i < stop (stop None = to the end) with the given stride."""

    start: int = 0
    stop: int | None = None
    stride: int = 1

    @classmethod
    def parse(cls, text: str) -> FrameRange:
        """'START:STOP:STRIDE' with any part optional ('::2', '10:', '0:120')."""
        parts = text.split(":")
        if len(parts) > 3:
            raise InputError(f"frame range {text!r}: expected START:STOP:STRIDE")
        try:
            vals = [int(p) if p.strip() else None for p in parts] + [None] * (3 - len(parts))
        except ValueError:
            raise InputError(f"frame range {text!r}: START, STOP and STRIDE must be integers") from None
        start, stop, stride = vals
        return cls(start or 0, stop, stride or 1).checked()

    def checked(self) -> FrameRange:
        if self.start < 0 or self.stride < 1 or (self.stop is not None and self.stop <= self.start):
            raise InputError(
                f"frame range {self.start}:{self.stop}:{self.stride}: need 0 ≤ start < stop, stride ≥ 1"
            )
        return self

    def select(self, n: int) -> list[int]:
        return list(range(self.start, n if self.stop is None else min(self.stop, n), self.stride))

    def to_dict(self) -> dict[str, int | None]:
        return {"start": self.start, "stop": self.stop, "stride": self.stride}


@dataclass(frozen=True)
class IngestResult:
    store_path: Path
    skipped: bool
    n_frames: int
    seconds: float


def default_intrinsics_path(seq_dir: Path) -> Path:
    """C3VDv2 keeps camera_intrinsics.txt at the dataset root, the sequence's parent folder."""
    return seq_dir.resolve().parent / "camera_intrinsics.txt"


def _fingerprint(files: list[Path], extra: dict) -> str:
    h = hashlib.sha256(json.dumps(extra, sort_keys=True).encode())
    for p in files:
        st = p.stat()
        h.update(f"{p.name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def _store_fingerprint(path: Path) -> str | None:
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("schema_version") != SCHEMA_VERSION:
                return None
            fp = f.attrs.get("input_fingerprint")
            return fp.decode() if isinstance(fp, bytes) else fp
    except OSError:
        return None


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


def ingest_sequence(
    seq_dir: str | Path,
    store_path: str | Path,
    settings: IngestSettings,
    intrinsics_path: str | Path | None = None,
    frames: FrameRange | None = None,
    sequence_id: str | None = None,
    tags: tuple[str, ...] | None = None,
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> IngestResult:
    """Turn one sequence folder into a frame store at `store_path` (atomic; skipped if current)."""
    t0 = time.perf_counter()
    seq_dir = Path(seq_dir)
    store_path = Path(store_path)
    files = c3vd.discover_sequence(seq_dir)
    intr_path = Path(intrinsics_path) if intrinsics_path else default_intrinsics_path(files.root)
    if intrinsics_path is None and not intr_path.is_file():
        # a wrapped zip puts the sequence one level deeper: look at the dataset root too
        alt = default_intrinsics_path(seq_dir)
        intr_path = alt if alt.is_file() else intr_path
    if not intr_path.is_file():
        raise InputError("camera intrinsics not found (pass --intrinsics)", intr_path)
    intr_native = read_intrinsics(intr_path)
    frames = (frames or FrameRange()).checked()
    positions = frames.select(len(files))
    if not positions:
        raise InputError(f"frame range selects no frames of {len(files)}", seq_dir)
    sequence_id = sequence_id or files.root.name
    poses_all = None
    if files.pose_path is not None:
        poses_all = c3vd.read_poses(files.pose_path, len(files))
    if tags is None:
        sheet = find_summary_sheet(files.root.parent)
        tags = ()
        if sheet is not None:
            info = read_summary_sheet(sheet).get(sequence_id)
            tags = info.tags if info else ()

    used = [f for i in positions for f in (files.rgb[i], files.depth[i])]
    params = {
        "settings": settings.model_dump(mode="json"),
        "frames": frames.to_dict(),
        "intrinsics": intr_native.to_dict(),
        "schema_version": SCHEMA_VERSION,
    }
    fp_files = used + ([files.pose_path] if files.pose_path else [])
    fingerprint = _fingerprint(fp_files, params)
    if not force and store_path.is_file() and _store_fingerprint(store_path) == fingerprint:
        n = len(positions)
        return IngestResult(store_path, True, n, time.perf_counter() - t0)

    # First frame fixes the source size; a few evenly spaced frames give the corner mask.
    first = c3vd.decode_rgb(c3vd.read_bytes(files.rgb[positions[0]]), files.rgb[positions[0]])
    src_h, src_w = first.shape[:2]
    intr = _match_intrinsics(intr_native, src_w, src_h, intr_path)
    k = min(settings.fov_mask_frames, len(positions))
    sample = [positions[int(j)] for j in np.linspace(0, len(positions) - 1, k).round()]
    samples = [first] + [
        c3vd.decode_rgb(c3vd.read_bytes(files.rgb[i]), files.rgb[i]) for i in sample[1:]
    ]
    for i, img in zip(sample[1:], samples[1:]):
        if img.shape != first.shape:
            raise InputError(f"frame size {img.shape[1]}x{img.shape[0]} differs from {src_w}x{src_h}", files.rgb[i])
    valid_src = corner_mask(samples, settings.fov_mask_threshold)
    pinhole = fit_pinhole(intr, settings.width_px, settings.height_px, valid_src,
                          settings.fov_margin_px)
    tables = build_remap(intr, pinhole, valid_src)

    workers = settings.workers or (os.cpu_count() or 1)
    writer_holder: list[FrameStoreWriter] = []

    def work(i: int) -> tuple[tuple[bytes, ...], bytes, bytes]:
        rgb_b = c3vd.read_bytes(files.rgb[i])
        dep_b = c3vd.read_bytes(files.depth[i])
        return (
            _process_frame(rgb_b, dep_b, files.rgb[i], files.depth[i], (src_w, src_h), tables,
                           settings, writer_holder[0]),
            hashlib.blake2b(rgb_b, digest_size=16).digest(),
            hashlib.blake2b(dep_b, digest_size=16).digest(),
        )

    content = hashlib.blake2b(digest_size=32)
    content.update(intr_path.read_bytes())
    if files.pose_path is not None:
        content.update(files.pose_path.read_bytes())
    with atomic_path(store_path) as tmp:
        writer = FrameStoreWriter(tmp, len(positions), pinhole.width, pinhole.height,
                                  settings.compression, settings.compression_level)
        writer_holder.append(writer)
        try:
            with ThreadPoolExecutor(max_workers=workers) as pool:
                pending: deque = deque()
                it = iter(enumerate(positions))
                done = 0
                for pos, i in it:
                    pending.append((pos, pool.submit(work, i)))
                    if len(pending) >= 2 * workers:
                        break
                while pending:
                    pos, fut = pending.popleft()
                    chunks, hr, hd = fut.result()
                    writer.write_encoded(pos, chunks)
                    content.update(hr)
                    content.update(hd)
                    done += 1
                    if progress is not None:
                        progress(done, len(positions))
                    nxt = next(it, None)
                    if nxt is not None:
                        pending.append((nxt[0], pool.submit(work, nxt[1])))
            writer.finish(
                K=pinhole.K,
                frame_index=np.asarray([files.frame_ids[i] for i in positions]),
                poses=None if poses_all is None else poses_all[positions],
                attrs={
                    "sequence_id": sequence_id,
                    "source_path": str(files.root.resolve()),
                    "source_layout": files.layout,
                    "tags": list(tags),
                    "input_fingerprint": fingerprint,
                    "input_content_hash": content.hexdigest(),
                    "ingest_params": params,
                    "source_size": [src_w, src_h],
                },
            )
        finally:
            writer.close()
    return IngestResult(store_path, False, len(positions), time.perf_counter() - t0)


def _process_frame(
    rgb_bytes: bytes,
    depth_bytes: bytes,
    rgb_path: Path,
    depth_path: Path,
    src_size: tuple[int, int],
    tables: RemapTables,
    settings: IngestSettings,
    writer: FrameStoreWriter,
) -> tuple[bytes, ...]:
    rgb = c3vd.decode_rgb(rgb_bytes, rgb_path)
    if (rgb.shape[1], rgb.shape[0]) != src_size:
        raise InputError(
            f"frame size {rgb.shape[1]}x{rgb.shape[0]} differs from {src_size[0]}x{src_size[1]}",
            rgb_path,
        )
    code = c3vd.decode_depth_raw(depth_bytes, depth_path)
    if code.shape != rgb.shape[:2]:
        raise InputError(
            f"depth is {code.shape[1]}x{code.shape[0]} but its RGB frame is "
            f"{rgb.shape[1]}x{rgb.shape[0]}",
            depth_path,
        )
    z, valid = c3vd.depth_code_to_mm(code, settings.depth_max_mm)
    rgb_out = remap_rgb(rgb, tables)
    depth_out, valid_out = remap_depth(z, valid, tables, settings.depth_edge_rel_tol)
    return writer.encode(rgb_out, depth_out, valid_out)
