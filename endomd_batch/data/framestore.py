"""HDF5 frame store: one file per sequence, written once by ingest, read-only afterwards.

Layout (schema version 1):
  /rgb          uint8   (N, H, W, 3)  one chunk per frame, LZ4 filter (chunks stored in its
                                      layout uncompressed, see FrameStoreWriter.encode), or
                                      gzip / none
  /depth        float32 (N, H, W)     z-depth in mm, 0 where invalid; chunk per frame, shuffle+LZ4
  /valid        uint8   (N, H, W)     1 where depth is valid
  /K            float64 (3, 3)        pinhole intrinsics at (W, H); pixel centres at integers
  /frame_index  int64   (N,)          original frame index in the source sequence
  /poses_gt     float64 (N, 4, 4)     camera-to-world in mm (only when the source has poses)
  attrs: schema_version, sequence_id, source_path, source_layout, tags (JSON list),
         input_fingerprint, input_content_hash, input_content_hash_method (how it is made),
         ingest_params (JSON), width, height, n_frames, endomd_batch_version
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from endomd_batch import __version__
from endomd_batch.errors import InputError

SCHEMA_VERSION = 1


@dataclass(frozen=True)
class Frame:
    """One processed frame (store position `position`, original index `index`)."""

    position: int
    index: int
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 mm, 0 where invalid
    valid: np.ndarray  # (H, W) bool


def encode_chunk(arr: np.ndarray, compression: str, level: int, shuffle: bool,
                 lz4_stored: bool = False) -> bytes:
    """Bytes of one chunk exactly as HDF5's filter pipeline (shuffle → lz4 | deflate) stores them.

    Doing this in worker threads (lz4 and zlib release the GIL) and writing with
    write_direct_chunk keeps compression off the single writing thread. `lz4_stored`: an LZ4
    chunk in the filter's layout but not compressed (the filter reads it back as a block that
    did not shrink).
    """
    raw = np.ascontiguousarray(arr)
    if shuffle and raw.itemsize > 1 and compression != "none":
        data = memoryview(raw.view(np.uint8).reshape(-1, raw.itemsize).T.tobytes())
    else:
        data = memoryview(raw).cast("B")
    if compression == "gzip":
        return zlib.compress(data, level)
    if compression == "lz4":
        import lz4.block

        # HDF5 LZ4 filter (32004) layout: total size (u64 BE), block size (u32 BE), then per
        # block its compressed size (u32 BE) and bytes; a block that does not shrink is stored raw
        comp = data if lz4_stored else lz4.block.compress(data, store_size=False)
        if len(comp) >= len(data):
            comp = data
        return b"".join((struct.pack(">QII", len(data), len(data), len(comp)), comp))
    return data.tobytes()


def _filters(compression: str, level: int) -> dict:
    if compression == "gzip":
        return {"compression": "gzip", "compression_opts": level}
    if compression == "lz4":
        import hdf5plugin

        return dict(hdf5plugin.LZ4(nbytes=0))
    return {}


class FrameStoreWriter:
    """Creates the datasets of a store and writes frames in order via direct chunk writes."""

    def __init__(self, path: Path, n_frames: int, width: int, height: int, compression: str,
                 level: int):
        self.f = h5py.File(path, "w", libver=("v110", "latest"))
        self.compression = compression
        self.level = level
        self.n = n_frames
        comp = _filters(compression, level)
        self.rgb = self.f.create_dataset(
            "rgb", (n_frames, height, width, 3), np.uint8, chunks=(1, height, width, 3), **comp
        )
        self.depth = self.f.create_dataset(
            "depth", (n_frames, height, width), np.float32, chunks=(1, height, width),
            shuffle=compression != "none", **comp,
        )
        self.valid = self.f.create_dataset(
            "valid", (n_frames, height, width), np.uint8, chunks=(1, height, width), **comp
        )

    def encode(self, rgb: np.ndarray, depth: np.ndarray, valid: np.ndarray) -> tuple[bytes, ...]:
        """The three chunks of a frame. With LZ4, RGB is stored in the filter's layout but not
        compressed: LZ4 saved 18 % of the RGB bytes of the synthetic C3VD-sized frames (real
        frames, with sensor noise, are unlikely to do better) for 2.1 ms of CPU a frame at
        675×540, the largest encoding cost; depth (shuffled) and validity compress well."""
        c, lv = self.compression, self.level
        return (
            encode_chunk(rgb, c, lv, False, lz4_stored=True),
            encode_chunk(depth.astype(np.float32, copy=False), c, lv, True),
            encode_chunk(valid.view(np.uint8) if valid.dtype == bool else valid.astype(np.uint8),
                         c, lv, False),
        )

    def write_encoded(self, position: int, chunks: tuple[bytes, ...]) -> None:
        for ds, data in zip((self.rgb, self.depth, self.valid), chunks):
            offset = (position,) + (0,) * (ds.ndim - 1)
            ds.id.write_direct_chunk(offset, data, filter_mask=0)

    def finish(self, K: np.ndarray, frame_index: np.ndarray, poses: np.ndarray | None,
               attrs: dict[str, Any]) -> None:
        self.f.create_dataset("K", data=np.asarray(K, np.float64))
        self.f.create_dataset("frame_index", data=np.asarray(frame_index, np.int64))
        if poses is not None:
            self.f.create_dataset("poses_gt", data=np.asarray(poses, np.float64))
        self.f.attrs["schema_version"] = SCHEMA_VERSION
        self.f.attrs["endomd_batch_version"] = __version__
        self.f.attrs["n_frames"] = self.n
        self.f.attrs["height"], self.f.attrs["width"] = self.rgb.shape[1:3]
        for key, val in attrs.items():
            self.f.attrs[key] = json.dumps(val) if isinstance(val, (dict, list, tuple)) else val
        self.f.close()

    def close(self) -> None:
        if self.f.id.valid:
            self.f.close()


class FrameStore:
    """Read-only access to a frame store."""

    def __init__(self, path: str | Path):
        import hdf5plugin  # noqa: F401  (registers the LZ4 filter the store's chunks use)

        self.path = Path(path)
        if not self.path.is_file():
            raise InputError("frame store not found", self.path)
        try:
            self._f = h5py.File(self.path, "r")
        except OSError:
            raise InputError("not a readable HDF5 frame store", self.path) from None
        version = self._f.attrs.get("schema_version")
        if version != SCHEMA_VERSION:
            self._f.close()
            raise InputError(
                f"frame store schema version {version} is not {SCHEMA_VERSION}; re-run ingest",
                self.path,
            )
        self.K = self._f["K"][()]
        self.frame_index = self._f["frame_index"][()]
        self.poses_gt = self._f["poses_gt"][()] if "poses_gt" in self._f else None
        self.width = int(self._f.attrs["width"])
        self.height = int(self._f.attrs["height"])

    def __len__(self) -> int:
        return len(self.frame_index)

    def __enter__(self) -> FrameStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._f.id.valid:
            self._f.close()

    @property
    def attrs(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, val in self._f.attrs.items():
            if isinstance(val, bytes):
                val = val.decode()
            if isinstance(val, str) and val[:1] in "[{":
                try:
                    val = json.loads(val)
                except json.JSONDecodeError:
                    pass
            out[key] = val.item() if isinstance(val, np.generic) else val
        return out

    def frame(self, position: int) -> Frame:
        if not 0 <= position < len(self):
            raise IndexError(position)
        return Frame(
            position=position,
            index=int(self.frame_index[position]),
            rgb=self._f["rgb"][position],
            depth=self._f["depth"][position],
            valid=self._f["valid"][position].astype(bool),
        )

    def __iter__(self):
        for i in range(len(self)):
            yield self.frame(i)
