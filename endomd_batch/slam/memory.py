"""Keyframe memory: a bounded bank of reliable keyframes with a descriptor retrieval index.

Eviction (when the bank is full): the newest `protect_recent` keyframes are kept (tracking and
mapping use them); among the others, the one whose global descriptor is most similar to another
keyframe's is dropped — it is the most redundant view, so coverage of the colon is kept as long
as possible. Hour-long sequences therefore hold at most `bank_size` keyframes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Keyframe:
    position: int  # frame-store position
    pose: np.ndarray  # 4×4 camera-to-world (estimated)
    rgb: np.ndarray
    depth: np.ndarray
    valid: np.ndarray
    descriptor: np.ndarray


class KeyframeBank:
    def __init__(self, max_size: int, protect_recent: int):
        if max_size < 2:
            raise ValueError("bank_size must be at least 2")
        self.max_size = max_size
        self.protect_recent = min(protect_recent, max_size - 1)
        self._kfs: list[Keyframe] = []
        self.evicted = 0

    def __len__(self) -> int:
        return len(self._kfs)

    def __iter__(self):
        return iter(self._kfs)

    def restore(self, keyframes: list[Keyframe], evicted: int) -> None:
        """Refill the bank as a checkpoint left it (oldest first), without evicting."""
        if len(keyframes) > self.max_size:
            raise ValueError(f"{len(keyframes)} keyframes do not fit a bank of {self.max_size}")
        self._kfs = list(keyframes)
        self.evicted = evicted

    def add(self, kf: Keyframe) -> None:
        self._kfs.append(kf)
        if len(self._kfs) > self.max_size:
            self._evict()

    def _evict(self) -> None:
        n = len(self._kfs)
        D = np.stack([k.descriptor for k in self._kfs]).astype(np.float64)
        S = D @ D.T
        np.fill_diagonal(S, -np.inf)
        redundancy = S.max(axis=1)
        candidates = np.arange(n - self.protect_recent)
        victim = int(candidates[np.argmax(redundancy[candidates])])
        del self._kfs[victim]
        self.evicted += 1

    def retrieve(self, descriptor: np.ndarray, k: int) -> list[Keyframe]:
        """Up to k keyframes ranked by descriptor cosine similarity (ties: newest first)."""
        pool = self._kfs
        if not pool:
            return []
        D = np.stack([kf.descriptor for kf in pool]).astype(np.float64)
        sim = D @ descriptor.astype(np.float64)
        order = sorted(range(len(pool)), key=lambda i: (-sim[i], -pool[i].position))
        return [pool[i] for i in order[:k]]
