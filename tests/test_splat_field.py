"""Gaussian field and its operations: parameters and Adam moments stay aligned."""

import pytest
import torch

from endomd_batch.errors import InputError
from endomd_batch.splat import FieldSettings, GaussianField
from endomd_batch.splat.field import add_gaussians, remove_gaussians, reset_gaussians

F64 = torch.float64

pytestmark = pytest.mark.usefixtures("one_torch_thread")



def _params(n, isotropic, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = {
        "means": torch.randn(n, 3, generator=g, dtype=F64),
        "log_scales": torch.randn(n, 1 if isotropic else 3, generator=g, dtype=F64),
        "logit_opacities": torch.randn(n, generator=g, dtype=F64),
        "colors": torch.rand(n, 3, generator=g, dtype=F64),
    }
    if not isotropic:
        p["quats"] = torch.randn(n, 4, generator=g, dtype=F64)
    return p


def _loss(field, target):
    """A loss touching every parameter differently per Gaussian (only rows present count)."""
    n = len(field)
    total = 0.0
    for name, p in field.params.items():
        total = total + ((p - target[name][:n]) ** 2 * torch.arange(1, n + 1, dtype=F64).reshape(
            -1, *([1] * (p.ndim - 1)))).sum()
    return total


def _steps(field, target, k):
    for _ in range(k):
        field.zero_grad()
        _loss(field, target).backward()
        field.step()


def _trained(n, isotropic, n_target, seed, steps):
    """A field of n Gaussians after `steps` Adam steps toward a seeded target (moments non-zero)."""
    s = FieldSettings(isotropic=isotropic)
    field = GaussianField(_params(n, isotropic), s)
    target = _params(n_target, isotropic, seed=seed)
    _steps(field, target, steps)
    return s, field, target


def _fresh_like(field, settings):
    """A new field with the same parameters and explicitly copied Adam moments and step."""
    fresh = GaussianField({k: v.detach().clone() for k, v in field.params.items()}, settings)
    for name, p in field.params.items():
        st = field.optimizer.state[p]
        fresh.optimizer.state[fresh.params[name]] = {
            "step": st["step"].clone(),
            "exp_avg": st["exp_avg"].clone(),
            "exp_avg_sq": st["exp_avg_sq"].clone(),
        }
    return fresh


def _assert_same_step(field, settings, target):
    fresh = _fresh_like(field, settings)
    _steps(field, target, 1)
    _steps(fresh, target, 1)
    for name in field.params:
        torch.testing.assert_close(field.params[name], fresh.params[name], atol=0, rtol=0)
        for key in ("exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(field.optimizer.state[field.params[name]][key],
                                       fresh.optimizer.state[fresh.params[name]][key],
                                       atol=0, rtol=0)


@pytest.mark.parametrize("isotropic", [True, False])
def test_remove_keeps_moments_aligned(isotropic):
    s, field, target = _trained(10, isotropic, 20, 1, 3)
    mask = torch.tensor([True, False] * 5)
    before = {n: field.optimizer.state[p]["exp_avg"].clone() for n, p in field.params.items()}
    remove_gaussians(field, mask)
    assert len(field) == 5
    for name, p in field.params.items():
        torch.testing.assert_close(field.optimizer.state[p]["exp_avg"], before[name][~mask])
        assert field.optimizer.param_groups[[g["name"] for g in field.optimizer.param_groups]
                                            .index(name)]["params"][0] is p
    _assert_same_step(field, s, target)


def test_a_step_after_removal_equals_a_step_on_the_kept_rows():
    s, field, target = _trained(8, False, 8, 2, 2)
    keep = torch.tensor([True, True, False, True, False, True, True, False])
    # reference: slice everything by hand, build a fresh field with those moments
    ref = GaussianField({k: v.detach()[keep] for k, v in field.params.items()}, s)
    for name, p in field.params.items():
        st = field.optimizer.state[p]
        ref.optimizer.state[ref.params[name]] = {
            "step": st["step"].clone(), "exp_avg": st["exp_avg"][keep].clone(),
            "exp_avg_sq": st["exp_avg_sq"][keep].clone()}
    remove_gaussians(field, ~keep)
    sub_target = {k: v[keep] for k, v in target.items()}
    _steps(field, sub_target, 1)
    _steps(ref, sub_target, 1)
    for name in field.params:
        torch.testing.assert_close(field.params[name], ref.params[name], atol=0, rtol=0)


@pytest.mark.parametrize("isotropic", [True, False])
def test_add_starts_new_rows_with_zero_moments(isotropic):
    s, field, target = _trained(6, isotropic, 20, 3, 2)
    old = {n: field.optimizer.state[p]["exp_avg_sq"].clone() for n, p in field.params.items()}
    add_gaussians(field, _params(3, isotropic, seed=4))
    assert len(field) == 9
    for name, p in field.params.items():
        m = field.optimizer.state[p]["exp_avg_sq"]
        torch.testing.assert_close(m[:6], old[name])
        assert bool((m[6:] == 0).all())
    _assert_same_step(field, s, target)


def test_reset_rows_zero_their_moments():
    s = FieldSettings()
    field = GaussianField(_params(5, True), s)
    target = _params(5, True, seed=5)
    _steps(field, target, 2)
    reset_gaussians(field, torch.tensor([1, 3]),
                    {"colors": torch.zeros(2, 3, dtype=F64), "means": torch.ones(2, 3, dtype=F64)})
    assert bool((field.colors[[1, 3]] == 0).all())
    st = field.optimizer.state[field.params["colors"]]
    assert bool((st["exp_avg"][[1, 3]] == 0).all()) and bool((st["exp_avg"][[0, 2, 4]] != 0).all())
    untouched = field.optimizer.state[field.params["log_scales"]]["exp_avg"]
    assert bool((untouched != 0).all())
    _assert_same_step(field, s, target)


def test_state_dict_round_trip_continues_bit_for_bit():
    s, a, target = _trained(7, False, 7, 6, 3)
    b = GaussianField.from_state_dict(a.state_dict(), s)
    _steps(a, target, 2)
    _steps(b, target, 2)
    for name in a.params:
        torch.testing.assert_close(a.params[name], b.params[name], atol=0, rtol=0)


def test_bad_shapes_and_masks_are_input_errors():
    with pytest.raises(InputError, match="log_scales"):
        GaussianField({**_params(3, True), "log_scales": torch.zeros(3, 3)}, FieldSettings())
    with pytest.raises(InputError, match="quats"):
        GaussianField(_params(3, True), FieldSettings(isotropic=False))
    field = GaussianField(_params(3, True))
    with pytest.raises(InputError, match="mask"):
        remove_gaussians(field, torch.tensor([1, 0, 1]))
    with pytest.raises(InputError, match="out of range"):
        reset_gaussians(field, torch.tensor([3]), {"colors": torch.zeros(1, 3, dtype=F64)})
    with pytest.raises(InputError, match="isotropic"):
        GaussianField.from_state_dict(field.state_dict(), FieldSettings(isotropic=False))


def test_empty_field_and_learning_rates_from_settings():
    s = FieldSettings(lr_means_mm=0.5, lr_colors=0.25)
    field = GaussianField.empty(s, dtype=F64)
    assert len(field) == 0 and field.quats is None
    lrs = {g["name"]: g["lr"] for g in field.optimizer.param_groups}
    assert lrs["means"] == 0.5 and lrs["colors"] == 0.25
    add_gaussians(field, _params(4, True))
    assert len(field) == 4 and field.scales().shape == (4, 3)


def test_buffers_follow_every_edit():
    """A per-Gaussian buffer keeps its rows aligned through add, remove and reset; added or
    recycled rows without a value take its fill."""
    s, field, target = _trained(5, True, 5, 2, 1)
    field.add_buffer("source", -1, (2,))
    field.buffers["source"][:] = torch.arange(10).reshape(5, 2)
    add_gaussians(field, _params(2, True, seed=3))
    add_gaussians(field, {**_params(1, True, seed=4), "source": torch.tensor([[40, 41]])})
    assert field.buffers["source"][5:].tolist() == [[-1, -1], [-1, -1], [40, 41]]
    remove_gaussians(field, torch.tensor([True, False, True, False, False, True, False, False]))
    assert field.buffers["source"].tolist() == [[2, 3], [6, 7], [8, 9], [-1, -1], [40, 41]]
    reset_gaussians(field, torch.tensor([0, 4]), {"colors": torch.zeros(2, 3, dtype=F64)})
    assert field.buffers["source"].tolist() == [[-1, -1], [6, 7], [8, 9], [-1, -1], [-1, -1]]
    reset_gaussians(field, torch.tensor([1]), {"source": torch.tensor([[9, 9]])})
    assert field.buffers["source"][1].tolist() == [9, 9] and len(field) == 5
    with pytest.raises(InputError, match="source"):
        field.add_buffer("source", 0)


def test_every_per_element_optimizer_state_follows_an_edit():
    """No moment is named in the edits: AMSGrad's running maximum is sliced like the moments,
    and the step count is left alone."""
    s, field, target = _trained(6, True, 6, 4, 0)
    for group in field.optimizer.param_groups:
        group["amsgrad"] = True
    _steps(field, target, 2)
    st = field.optimizer.state[field.colors]
    before = {k: v.clone() for k, v in st.items()}
    assert set(before) == {"step", "exp_avg", "exp_avg_sq", "max_exp_avg_sq"}
    keep = torch.tensor([True, False, True, True, False, True])
    remove_gaussians(field, ~keep)
    st = field.optimizer.state[field.colors]
    for key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq"):
        assert torch.equal(st[key], before[key][keep]), key
    assert torch.equal(st["step"], before["step"])
    add_gaussians(field, _params(2, True, seed=5))
    st = field.optimizer.state[field.colors]
    assert st["max_exp_avg_sq"].shape == (6, 3) and not st["max_exp_avg_sq"][4:].any()
