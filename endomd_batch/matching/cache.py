"""HDF5 cache of matcher outputs, beside the (read-only) frame store.

One file per (frame store, matcher identity): `<store stem>.matches.<matcher key>.h5` holding
`pairs/<ref>-<cur>/{uv_cur, uv_ref, conf}` (+ attr n_attempted) and `descriptors/<pos>`. The file
records the matcher key and the store's content hash and is discarded when either differs. The
cache only holds derivable data: a file damaged by a crash mid-write is detected on open and
rebuilt, never trusted.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from endomd_batch.matching.base import Matcher, Matches, MatchImage, matcher_key


def cache_path_for(store_path: Path, key: str) -> Path:
    return store_path.with_name(f"{store_path.stem}.matches.{key}.h5")


class MatchCache:
    def __init__(self, path: Path, key: str, store_hash: str):
        self.path = Path(path)
        self.key = key
        self.store_hash = store_hash
        self._f = self._open()

    def _open(self) -> h5py.File:
        if self.path.exists():
            try:
                f = h5py.File(self.path, "a")
                ok = f.attrs.get("matcher_key") == self.key and f.attrs.get("store_hash") == self.store_hash
                if ok:
                    return f
                f.close()
            except OSError:
                pass  # unreadable (e.g. killed mid-write): rebuild
            self.path.unlink()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        f = h5py.File(self.path, "w")
        f.attrs["matcher_key"] = self.key
        f.attrs["store_hash"] = self.store_hash
        f.create_group("pairs")
        f.create_group("descriptors")
        return f

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._f.close()

    def get_pair(self, ref: int, cur: int) -> Matches | None:
        g = self._f["pairs"].get(f"{ref}-{cur}")
        if g is None or "conf" not in g:
            return None
        return Matches(g["uv_cur"][()], g["uv_ref"][()], g["conf"][()], int(g.attrs["n_attempted"]))

    def put_pair(self, ref: int, cur: int, m: Matches) -> None:
        name = f"{ref}-{cur}"
        pairs = self._f["pairs"]
        if name in pairs:
            del pairs[name]
        g = pairs.create_group(name)
        g.attrs["n_attempted"] = m.n_attempted
        g.create_dataset("uv_cur", data=m.uv_cur)
        g.create_dataset("uv_ref", data=m.uv_ref)
        g.create_dataset("conf", data=m.conf)  # written last: its presence marks the pair complete
        self._f.flush()

    def get_descriptor(self, pos: int) -> np.ndarray | None:
        d = self._f["descriptors"].get(str(pos))
        return None if d is None else d[()]

    def put_descriptor(self, pos: int, desc: np.ndarray) -> None:
        ds = self._f["descriptors"]
        if str(pos) in ds:
            del ds[str(pos)]
        ds.create_dataset(str(pos), data=desc)
        self._f.flush()


@dataclass
class CachedMatcher:
    """A matcher behind the cache: reads a pair or descriptor if present, else computes it."""

    matcher: Matcher
    cache: MatchCache | None
    computed_pairs: int = 0
    computed_descriptors: int = 0

    @classmethod
    def open(cls, matcher: Matcher, store_path: Path, store_hash: str) -> CachedMatcher:
        key = matcher_key(matcher)
        return cls(matcher, MatchCache(cache_path_for(store_path, key), key, store_hash))

    def match(self, ref: MatchImage, cur: MatchImage) -> Matches:
        if self.cache is not None:
            hit = self.cache.get_pair(ref.position, cur.position)
            if hit is not None:
                return hit
        m = self.matcher.match(ref, cur)
        self.computed_pairs += 1
        if self.cache is not None:
            self.cache.put_pair(ref.position, cur.position, m)
        return m

    def descriptor(self, img: MatchImage) -> np.ndarray:
        if self.cache is not None:
            hit = self.cache.get_descriptor(img.position)
            if hit is not None:
                return hit
        d = self.matcher.descriptor(img)
        self.computed_descriptors += 1
        if self.cache is not None:
            self.cache.put_descriptor(img.position, d)
        return d

    def close(self) -> None:
        if self.cache is not None:
            self.cache.close()
