"""The one checkpoint convention: components refuse a state with other attributes, and the
Gaussian field carries its optimiser's own state_dict."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from endomd_batch.checkpoint_codec import Restore
from endomd_batch.config import load_config
from endomd_batch.slam.mapper import StaticMapper
from endomd_batch.splat import Camera, GaussianField

CPU = torch.device("cpu")


def _trained_field() -> GaussianField:
    g = torch.Generator().manual_seed(0)
    f = GaussianField.from_tensors(means=torch.rand(6, 3, generator=g),
                                   log_scales=torch.zeros(6, 1),
                                   logit_opacities=torch.zeros(6),
                                   colors=torch.rand(6, 3, generator=g))
    for _ in range(3):
        f.zero_grad()
        (f.means.square().sum() + f.colors.sum() + f.logit_opacities.sum()).backward()
        f.step()
    return f


def _saved_and_loaded(state: dict) -> dict:
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)


def test_the_field_restores_its_optimizers_own_state():
    f = _trained_field()
    g = GaussianField.from_state_dict(_saved_and_loaded(f.state_dict()), f.settings)
    a, b = f.optimizer.state_dict(), g.optimizer.state_dict()
    assert a["param_groups"] == b["param_groups"]
    # log_scales (group 1) took no gradient: it has no state, and gets none on restore
    assert a["state"].keys() == b["state"].keys() == {0, 2, 3}
    for k in a["state"]:
        assert a["state"][k].keys() == b["state"][k].keys() == {"step", "exp_avg", "exp_avg_sq"}
        for key, v in a["state"][k].items():
            assert torch.equal(v, b["state"][k][key]), (k, key)
    # a copy, not a view: stepping the restored field leaves the original's moments alone
    before = f.optimizer.state[f.means]["exp_avg"].clone()
    g.zero_grad()
    g.means.sum().backward()
    g.step()
    assert torch.equal(f.optimizer.state[f.means]["exp_avg"], before)


def test_the_fields_buffers_travel_with_it():
    f = _trained_field()
    f.add_buffer("source", -1, (2,))
    f.buffers["source"][2] = torch.tensor([5, 7])
    g = GaussianField.from_state_dict(_saved_and_loaded(f.state_dict()), f.settings)
    assert torch.equal(g.buffers["source"], f.buffers["source"])
    assert g.buffer_fill == {"source": -1}


def test_a_field_state_with_other_fields_is_refused():
    state = _trained_field().state_dict()
    state["moments"] = state.pop("optimizer")
    with pytest.raises(ValueError, match="moments"):
        GaussianField.from_state_dict(state)


def test_a_mapper_state_without_an_attribute_is_refused():
    cfg = load_config(None, ["device=cpu"])
    cam = Camera.from_K(np.array([[40.0, 0, 16], [0, 40.0, 12], [0, 0, 1]]), 32, 24)
    mapper = StaticMapper(cfg, cam, CPU, np.random.default_rng(0))
    state = _saved_and_loaded(mapper.state_dict())
    assert set(state) == {"field", "transients", "last_transient", "last_gated",
                          "mapped_frames"}
    assert set(state["field"]["buffers"]) == {"provenance"}  # rides with the field
    del state["mapped_frames"]
    with pytest.raises(ValueError, match="mapped_frames"):
        StaticMapper(cfg, cam, CPU, np.random.default_rng(0)).load_state_dict(state)


def test_state_that_keeps_frames_needs_a_frame_store():
    with pytest.raises(ValueError, match="frame 7"):
        Restore(None, CPU).frame(7)
