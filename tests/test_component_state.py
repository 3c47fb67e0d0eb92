"""Every piece of state of the mapper, the transient sets and the lens evidence survives a
checkpoint: after a few frames, a fresh system loaded from the state dict holds the same values
in every attribute, found by walking the objects (so an attribute added later but left out of a
component's state_dict fails here, as a loop-state field fails in test_loop_state.py)."""

from __future__ import annotations

import dataclasses
import io
from collections import deque
from enum import Enum
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import BaseModel
from slamfactory import flush_store

from endomd_batch.config import load_config
from endomd_batch.data.framestore import FrameStore
from endomd_batch.matching.registry import build_matcher
from endomd_batch.slam.system import SlamSystem

pytestmark = pytest.mark.slow
OVERRIDES = ["device=cpu", "mapping.iterations=2", "densify.pixel_stride_px=2",
             "decomposition.transient_per_frame=40", "decomposition.lens_evidence.enabled=true",
             "mapping.prune_every_frames=3", "decomposition.recycle_every_iterations=1",
             "render.light_falloff_exponent=0.9", "render.light_cosine_exponent=0.45",
             "gate.min_valid_pairs=50"]  # 64×51 pixels: the default 500 would close the gate


def _differences(a, b, path: str, seen: set[int]) -> list[str]:
    """Where two object graphs differ (values, not identity)."""
    if type(a) is not type(b):
        return [f"{path}: {type(a).__name__} vs {type(b).__name__}"]
    if isinstance(a, torch.Tensor):
        same = a.shape == b.shape and a.dtype == b.dtype and torch.equal(a.cpu(), b.cpu())
        return [] if same else [f"{path}: tensors differ"]
    if isinstance(a, np.ndarray):
        return [] if a.shape == b.shape and np.array_equal(a, b) else [f"{path}: arrays differ"]
    if isinstance(a, np.random.Generator):
        return [] if a.bit_generator.state == b.bit_generator.state else [f"{path}: rng state"]
    if isinstance(a, torch.optim.Optimizer):
        return _differences(a.state_dict(), b.state_dict(), path + ".state_dict()", seen)
    if isinstance(a, dict):
        if a.keys() != b.keys():
            return [f"{path}: keys {sorted(map(str, a))} vs {sorted(map(str, b))}"]
        return [d for k in a for d in _differences(a[k], b[k], f"{path}[{k!r}]", seen)]
    if isinstance(a, (list, tuple, deque)):
        if len(a) != len(b):
            return [f"{path}: length {len(a)} vs {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _differences(x, y, f"{path}[{i}]", seen)]
    if isinstance(a, (int, float, str, bool, type(None), torch.device, torch.dtype)):
        same = a == b or (isinstance(a, float) and np.isnan(a) and np.isnan(b))
        return [] if same else [f"{path}: {a!r} vs {b!r}"]
    if id(a) in seen:  # an object reached twice (e.g. the last transient set): compared once
        return []
    seen.add(id(a))
    if isinstance(a, (Enum, BaseModel)):  # settings and modes: compared by value
        return [] if a == b else [f"{path}: {a!r} vs {b!r}"]
    if dataclasses.is_dataclass(a) or hasattr(a, "__dict__"):
        return _differences(vars(a), vars(b), path, seen)
    raise TypeError(f"{path}: no comparison for {type(a).__name__}")  # a new kind of state


def _system(cfg, store: FrameStore) -> SlamSystem:
    return SlamSystem(cfg, store.K, store.width, store.height, build_matcher(cfg.matching))


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    return flush_store(tmp_path_factory.mktemp("state"), seed=11, frames=14, flush_frames=3,
                       debris_count=1, width_px=64, height_px=51)


def test_mapper_transients_and_lens_evidence_survive_a_checkpoint_in_every_attribute(
        store, one_torch_thread):
    cfg = load_config(None, OVERRIDES)
    with FrameStore(store) as fs:
        system = _system(cfg, fs)
        for pos in range(10):
            system.process(fs.frame(pos))
        buf = io.BytesIO()
        torch.save(system.state_dict(), buf)
        buf.seek(0)
        state = torch.load(buf, weights_only=True)
        fresh = _system(cfg, fs)
        fresh.load_state_dict(state, fs.frame)
        assert system.mapper.mapped_frames >= 6 and system.mapper.transients
        assert system.lens is not None
        for name in ("mapper", "lens", "rng"):
            diffs = _differences(getattr(system, name), getattr(fresh, name), name, set())
            assert diffs == [], diffs[:5]
        # and the restored system goes on exactly as the original
        for pos in range(10, 14):
            a, b = system.process(fs.frame(pos)), fresh.process(fs.frame(pos))
            assert (a.rho, a.n_valid, a.n_static, a.map_loss) == (b.rho, b.n_valid, b.n_static,
                                                                   b.map_loss)
