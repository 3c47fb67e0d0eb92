"""Ingest one C3VDv2 / C3VD v1 sequence into an HDF5 frame store.

Decoding, undistortion and chunk compression run in a thread pool (`ingest_frames.py`); one
thread writes the chunks in frame order. The store is written to a temporary file and
renamed into place, so a crash leaves no partial store. A store whose recorded input fingerprint
(files' names, sizes and mtimes, intrinsics, pose file, ingest parameters but the thread count)
matches is reused.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from endomd_batch.atomic import atomic_path
from endomd_batch.data import c3vd
from endomd_batch.data.framestore import SCHEMA_VERSION, FrameStoreWriter
from endomd_batch.data.ingest_frames import write_frames
from endomd_batch.data.omni import OmniIntrinsics, read_intrinsics
from endomd_batch.data.settings import IngestSettings
from endomd_batch.data.summary import find_summary_sheet, read_summary_sheet
from endomd_batch.errors import InputError
from endomd_batch.fingerprints import ingest_params_for_hash
from endomd_batch.outputs_contract import FRAME_STORE_NAME
from endomd_batch.paths import writable_file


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

    def to_dict(self) -> dict[str, int | None]:
        return {"start": self.start, "stop": self.stop, "stride": self.stride}


def _named(ids: list[int], of: int) -> str:
    shown = ", ".join(str(i) for i in ids[:5]) + (" …" if len(ids) > 5 else "")
    return f"{shown} ({len(ids)} of {of} selected)"


def select_frames(files: c3vd.SequenceFiles, frames: FrameRange | None,
                  n_poses: int | None) -> list[int]:
    """The original indices of the frames to ingest; each must have its RGB, depth and pose.

    Ranges count original frame indices, so a folder holding only some frames of a recording
    (a partial download, every 30th frame) keeps them. Without a range: from the first to the
    last frame present, at the folder's own stride (the gcd of the gaps between the frame
    numbers present: 1 for a full recording, 30 for every 30th frame). A range's stop is clipped
    to the recording's length (its last frame present or, when longer, its pose file); stop None
    means through the last frame present.
    """
    present = list(files.frame_ids)
    if frames is None:
        stride = int(np.gcd.reduce(np.diff(present))) if len(present) > 1 else 1
        frames = FrameRange(present[0], present[-1] + 1, stride)
    length = max(present[-1] + 1, n_poses or 0)
    stop = present[-1] + 1 if frames.stop is None else min(frames.stop, length)
    ids = list(range(frames.start, stop, frames.stride))
    if not ids:
        raise InputError(
            f"frame range {frames.start}:{frames.stop}:{frames.stride} selects no frames "
            f"(frames present: {present[0]}–{present[-1]})", files.root)
    missing_rgb = [i for i in ids if i not in files.rgb]
    if missing_rgb:
        raise InputError(f"missing RGB for frames {_named(missing_rgb, len(ids))}", files.rgb_dir)
    missing_depth = [i for i in ids if i not in files.depth]
    if missing_depth:
        raise InputError(f"missing depth for frames {_named(missing_depth, len(ids))}",
                         files.depth_dir)
    if n_poses is not None and ids[-1] >= n_poses:
        no_pose = [i for i in ids if i >= n_poses]
        raise InputError(f"has {n_poses} poses: no pose for frames {_named(no_pose, len(ids))}",
                         files.pose_path)
    return ids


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


def _intrinsics_path(seq_dir: Path, files: c3vd.SequenceFiles,
                     given: str | Path | None) -> Path:
    path = Path(given) if given else default_intrinsics_path(files.root)
    if given is None and not path.is_file():
        # a wrapped zip puts the sequence one level deeper: look at the dataset root too
        alt = default_intrinsics_path(seq_dir)
        path = alt if alt.is_file() else path
    if not path.is_file():
        raise InputError("camera intrinsics not found (pass --intrinsics)", path)
    return path


def _sheet_tags(files: c3vd.SequenceFiles, sequence_id: str) -> tuple[str, ...]:
    """The sequence's tags in the dataset's summary sheet (none without a sheet or a row)."""
    sheet = find_summary_sheet(files.root.parent)
    if sheet is None:
        return ()
    info = read_summary_sheet(sheet).get(sequence_id)
    return info.tags if info else ()


def _ingest_params(settings: IngestSettings, frames: FrameRange | None,
                   intr_native: OmniIntrinsics) -> dict:
    """What the store records of how it was made (`ingest_params`)."""
    return {
        "settings": settings.model_dump(mode="json"),
        # the range as given (no range: the default's), as before; /frame_index holds the frames
        "frames": (frames or FrameRange()).to_dict(),
        "intrinsics": intr_native.to_dict(),
        "schema_version": SCHEMA_VERSION,
    }


# how `input_content_hash` is made (recorded in the store). The frames' files are hashed with
# xxh3-128 (non-cryptographic, ~20× faster than blake2b: it tells changed inputs apart, it is
# no defence against crafted ones); before, blake2b took every byte, so a store built now has
# another hash than the same input gave then
CONTENT_HASH_METHOD = ("blake2b-256 of the intrinsics file, the pose file and, per frame, the "
                       "xxh3-128 digests of its RGB and depth files")


def _source_hash(intr_path: Path, pose_path: Path | None):
    """The content hash of the sources, begun with the intrinsics and the pose file (the frames'
    files' digests follow as they are written): CONTENT_HASH_METHOD."""
    content = hashlib.blake2b(digest_size=32)
    content.update(intr_path.read_bytes())
    if pose_path is not None:
        content.update(pose_path.read_bytes())
    return content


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
    """Turn one sequence folder into a frame store at `store_path` (atomic; skipped if current).

    The store's fingerprint (and the store hash of `fingerprints.store_hash`) leave out the
    settings that change only the speed (`ingest.workers`): another thread count reuses it."""
    t0 = time.perf_counter()
    seq_dir = Path(seq_dir)
    store_path = Path(store_path)
    files = c3vd.discover_sequence(seq_dir)
    intr_path = _intrinsics_path(seq_dir, files, intrinsics_path)
    intr_native = read_intrinsics(intr_path)
    frames = frames.checked() if frames is not None else None
    poses_all = None if files.pose_path is None else c3vd.read_poses(files.pose_path)
    ids = select_frames(files, frames, None if poses_all is None else len(poses_all))
    sequence_id = sequence_id or files.root.name
    tags = _sheet_tags(files, sequence_id) if tags is None else tags
    params = _ingest_params(settings, frames, intr_native)
    fp_files = [f for i in ids for f in (files.rgb[i], files.depth[i])] + (
        [files.pose_path] if files.pose_path else [])
    fingerprint = _fingerprint(fp_files, ingest_params_for_hash(params))
    if not force and store_path.is_file() and _store_fingerprint(store_path) == fingerprint:
        return IngestResult(store_path, True, len(ids), time.perf_counter() - t0)
    # only a store that will be written needs a writable place (a current one is not touched)
    writable_file(store_path, "frame store", example=FRAME_STORE_NAME)
    content = _source_hash(intr_path, files.pose_path)
    with atomic_path(store_path) as tmp:
        writer = FrameStoreWriter(tmp, len(ids), settings.width_px, settings.height_px,
                                  settings.compression, settings.compression_level)
        try:
            geom = write_frames(files, ids, intr_native, intr_path, settings, writer, content,
                                 progress)
            writer.finish(
                K=geom.tables.pinhole.matrix,
                frame_index=np.asarray(ids),
                poses=None if poses_all is None else poses_all[ids],
                attrs={
                    "sequence_id": sequence_id,
                    "source_path": str(files.root.resolve()),
                    "source_layout": files.layout,
                    "tags": list(tags),
                    "input_fingerprint": fingerprint,
                    "input_content_hash": content.hexdigest(),
                    "input_content_hash_method": CONTENT_HASH_METHOD,
                    "ingest_params": params,
                    "source_size": list(geom.source_size),
                },
            )
        finally:
            writer.close()
    return IngestResult(store_path, False, len(ids), time.perf_counter() - t0)
