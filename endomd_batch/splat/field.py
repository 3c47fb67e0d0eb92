"""A Gaussian field: the parameters of a set of 3D Gaussians and their Adam optimiser.

Parameters (N Gaussians):
  means            (N, 3)  mm, world frame
  log_scales       (N, 1) isotropic or (N, 3) anisotropic; scale = exp(.) is one sigma in mm
  quats            (N, 4)  w-first, unnormalised (anisotropic fields only)
  logit_opacities  (N,)    opacity = sigmoid(.)
  colors           (N, 3)  linear RGB, unconstrained (no spherical harmonics, as the paper)
  normals          (N, 3)  optional: unit surface normal, world frame, from the depth the Gaussian
                           was created from (for Lambert shading); never optimised (lr 0, and the
                           renderer reads it detached); zero = unknown

Beside them a field may keep buffers: per-Gaussian tensors that are not optimised (the static
map's provenance). The operations at the bottom (add, remove, reset) edit every per-Gaussian
tensor in one place — the parameters, every optimiser state tensor of a parameter's shape and
the buffers — so none falls out of step (the pattern of gsplat's strategy/ops.py).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch

from endomd_batch.checkpoint_codec import (
    BOOL,
    OPTIMIZER,
    TENSORS,
    Codec,
    Restore,
    check_names,
    encode,
)
from endomd_batch.errors import InputError
from endomd_batch.splat.settings import FieldSettings

LR_KEYS = {
    "means": "lr_means_mm",
    "log_scales": "lr_log_scales",
    "quats": "lr_quats",
    "logit_opacities": "lr_logit_opacities",
    "colors": "lr_colors",
}


@dataclass
class Gaussians:
    """Plain tensors of a set of Gaussians, what the renderer reads (a field or a snapshot)."""

    means: torch.Tensor
    log_scales: torch.Tensor
    logit_opacities: torch.Tensor
    colors: torch.Tensor
    quats: torch.Tensor | None = None
    normals: torch.Tensor | None = None


def param_names(isotropic: bool, normals: bool = False) -> tuple[str, ...]:
    names = ("means", "log_scales", "logit_opacities", "colors") if isotropic else (
        "means", "log_scales", "quats", "logit_opacities", "colors")
    return names + ("normals",) if normals else names


def _check_shapes(params: Mapping[str, torch.Tensor], isotropic: bool) -> int:
    names = param_names(isotropic, "normals" in params)
    if set(params) != set(names):
        raise InputError(f"Gaussian parameters must be {sorted(names)}, got {sorted(params)}")
    n = params["means"].shape[0]
    want = {
        "means": (n, 3),
        "log_scales": (n, 1) if isotropic else (n, 3),
        "quats": (n, 4),
        "logit_opacities": (n,),
        "colors": (n, 3),
        "normals": (n, 3),
    }
    for name in names:
        if tuple(params[name].shape) != want[name]:
            raise InputError(
                f"Gaussian parameter {name!r} has shape {tuple(params[name].shape)}, "
                f"expected {want[name]}"
            )
    return n


class GaussianField:
    """Parameters of one field plus their Adam optimiser (one parameter group per tensor)."""

    def __init__(self, params: Mapping[str, torch.Tensor], settings: FieldSettings | None = None):
        self.settings = settings if settings is not None else FieldSettings()
        self.isotropic = self.settings.isotropic
        _check_shapes(params, self.isotropic)
        self.params: dict[str, torch.nn.Parameter] = {
            # normals are data, not parameters: no gradient, and lr 0 in the optimiser
            name: torch.nn.Parameter(params[name].detach().clone(), requires_grad=name != "normals")
            for name in param_names(self.isotropic, "normals" in params)
        }
        s = self.settings
        self.optimizer = torch.optim.Adam(
            [
                {"params": [p], "lr": getattr(s, LR_KEYS[name]) if name in LR_KEYS else 0.0,
                 "name": name}
                for name, p in self.params.items()
            ],
            betas=(s.adam_beta1, s.adam_beta2),
            eps=s.adam_eps,
        )
        # per-Gaussian tensors that are not optimised, (N, ...) each, and the value of the rows
        # of Gaussians added without one
        self.buffers: dict[str, torch.Tensor] = {}
        self.buffer_fill: dict[str, int | float] = {}

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def empty(cls, settings: FieldSettings | None = None, *, device: torch.device | str = "cpu",
              dtype: torch.dtype = torch.float32, normals: bool = False) -> GaussianField:
        """A field with no Gaussians; `normals`: it stores a surface normal per Gaussian."""
        settings = settings if settings is not None else FieldSettings()
        return cls(_empty_params(settings.isotropic, device, dtype, normals), settings)

    @classmethod
    def from_tensors(cls, means: torch.Tensor, log_scales: torch.Tensor,
                     logit_opacities: torch.Tensor, colors: torch.Tensor,
                     quats: torch.Tensor | None = None,
                     settings: FieldSettings | None = None,
                     normals: torch.Tensor | None = None) -> GaussianField:
        """Build a field; `quats` must be given exactly when the settings are anisotropic."""
        settings = settings if settings is not None else FieldSettings()
        params = {"means": means, "log_scales": log_scales,
                  "logit_opacities": logit_opacities, "colors": colors}
        if not settings.isotropic:
            if quats is None:
                raise InputError("an anisotropic field needs quaternions")
            params["quats"] = quats
        elif quats is not None:
            raise InputError("an isotropic field has no quaternions")
        if normals is not None:
            params["normals"] = normals
        return cls(params, settings)

    # -- views --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.params["means"].shape[0]

    # the parameter tensors by name (views of `params`, still attached to autograd)
    means = property(lambda self: self.params["means"])
    log_scales = property(lambda self: self.params["log_scales"])
    logit_opacities = property(lambda self: self.params["logit_opacities"])
    colors = property(lambda self: self.params["colors"])
    quats = property(lambda self: self.params.get("quats"))  # None: isotropic
    normals = property(lambda self: self.params.get("normals"))  # None: not stored

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    def scales(self) -> torch.Tensor:
        """(N, 3) one-sigma extents in mm."""
        return self.log_scales.exp().expand(len(self), 3)

    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.logit_opacities)

    def gaussians(self) -> Gaussians:
        """The current parameters (still attached to autograd)."""
        return Gaussians(self.means, self.log_scales, self.logit_opacities, self.colors, self.quats,
                         self.normals)

    def add_buffer(self, name: str, fill: int | float, row_shape: tuple[int, ...] = (),
                   dtype: torch.dtype = torch.int64) -> None:
        """Keep a per-Gaussian tensor (N, *row_shape) that is not optimised, every row `fill`
        (also the rows of Gaussians added later without one)."""
        if name in self.params or name in self.buffers:
            raise InputError(f"the field already holds a per-Gaussian tensor {name!r}")
        self.buffers[name] = torch.full((len(self), *row_shape), fill, dtype=dtype,
                                        device=self.device)
        self.buffer_fill[name] = fill

    # -- optimisation -------------------------------------------------------------------------
    def zero_grad(self) -> None:
        self.optimizer.zero_grad(set_to_none=True)

    def step(self) -> None:
        self.optimizer.step()

    # -- checkpoints --------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything needed to continue bit-for-bit: the parameters and the optimiser's own
        state_dict (moments, step counts), in the codecs of endomd_batch/checkpoint_codec.py."""
        return encode(self, _FIELD_STATE)

    @classmethod
    def from_state_dict(cls, state: Mapping, settings: FieldSettings | None = None,
                        device: torch.device | str | None = None) -> GaussianField:
        """Rebuild a field from state_dict(); `device`: where the parameters and moments go
        (default: where the state's tensors are). Adam's step counters stay where they are
        (torch keeps them on the CPU unless the optimiser is capturable)."""
        settings = settings if settings is not None else FieldSettings()
        check_names(state, _FIELD_STATE, "Gaussian field")
        if bool(state["isotropic"]) != settings.isotropic:
            raise InputError(
                f"checkpointed field isotropic={state['isotropic']} does not match the settings "
                f"(isotropic={settings.isotropic})"
            )
        restore = Restore(None, None if device is None else torch.device(device))
        field = cls(TENSORS.decode(state["params"], restore, None), settings)
        OPTIMIZER.decode(state["optimizer"], restore, field.optimizer)
        field.buffers = TENSORS.decode(state["buffers"], restore, None)
        field.buffer_fill = dict(state["buffer_fill"])
        return field


# the parameters are the constructor's (which builds the optimiser the moments are loaded into)
_FIELD_STATE = {"isotropic": BOOL, "params": TENSORS, "optimizer": OPTIMIZER,
                "buffers": TENSORS,
                "buffer_fill": Codec(dict, lambda d, r, fresh: dict(d))}

# a field as one value of a larger state; decoded with the settings of the fresh one
FIELD = Codec(lambda f: f.state_dict(),
              lambda d, r, fresh: GaussianField.from_state_dict(d, fresh.settings, r.device))


def _empty_params(isotropic: bool, device, dtype, normals: bool = False) -> dict[str, torch.Tensor]:
    z = lambda *s: torch.zeros(*s, device=device, dtype=dtype)  # noqa: E731
    p = {"means": z(0, 3), "log_scales": z(0, 1 if isotropic else 3),
         "logit_opacities": z(0), "colors": z(0, 3)}
    if not isotropic:
        p["quats"] = z(0, 4)
    if normals:
        p["normals"] = z(0, 3)
    return p


# ---------------------------------------------------------------------------------------------
# Operations: each edits every per-Gaussian tensor together.
# ---------------------------------------------------------------------------------------------

def _edit(field: GaussianField,
          rows: Callable[[str, torch.Tensor], torch.Tensor],
          state_rows: Callable[[torch.Tensor], torch.Tensor],
          names: tuple[str, ...] | None = None) -> None:
    """Replace each parameter of `names` (default: all) and each buffer t by rows(name, t), and
    each tensor of a replaced parameter's optimiser state that has the parameter's shape (Adam's
    moments, whatever the optimiser keeps per element; not a step count) m by state_rows(m)."""
    names = tuple(field.params) if names is None else names
    for group in field.optimizer.param_groups:
        name = group["name"]
        if name not in names:
            continue
        old = group["params"][0]
        new = torch.nn.Parameter(rows(name, old.detach()), requires_grad=old.requires_grad)
        state = field.optimizer.state.pop(old, None)
        if state:
            for key, value in state.items():
                if torch.is_tensor(value) and value.shape == old.shape:
                    state[key] = state_rows(value)
            field.optimizer.state[new] = state
        group["params"][0] = new
        field.params[name] = new
    for name, buf in field.buffers.items():
        field.buffers[name] = rows(name, buf)


def add_gaussians(field: GaussianField, new: Mapping[str, torch.Tensor]) -> None:
    """Append Gaussians; their optimiser state starts at zero. `new` must hold the field's
    parameters (normals exactly when the field stores them) and may hold rows of its buffers
    (the others get their fill value)."""
    new = {k: v for k, v in new.items() if v is not None}
    params = {k: v for k, v in new.items() if k not in field.buffers}
    if set(params) != set(field.params):
        raise InputError(f"new Gaussians have {sorted(params)}, the field has "
                         f"{sorted(field.params)}")
    n_new = _check_shapes(params, field.isotropic)
    if n_new == 0:
        return
    for name, buf in field.buffers.items():
        want = (n_new, *buf.shape[1:])
        if name not in new:
            new[name] = buf.new_full(want, field.buffer_fill[name])
        elif tuple(new[name].shape) != want:
            raise InputError(f"new rows of {name!r} have shape {tuple(new[name].shape)}, "
                             f"expected {want}")

    def rows(name, t):
        return torch.cat([t, new[name].to(device=t.device, dtype=t.dtype)])

    def state_rows(m):
        return torch.cat([m, m.new_zeros((n_new, *m.shape[1:]))])

    _edit(field, rows, state_rows)


def remove_gaussians(field: GaussianField, mask: torch.Tensor) -> None:
    """Remove the Gaussians where `mask` (N,) is True, with all they hold."""
    mask = _as_mask(field, mask)
    if not bool(mask.any()):
        return
    keep = ~mask
    _edit(field, lambda _n, t: t[keep.to(t.device)], lambda m: m[keep])


def reset_gaussians(field: GaussianField, index: torch.Tensor,
                    values: Mapping[str, torch.Tensor]) -> None:
    """Overwrite the rows `index` of the named parameters (their optimiser state becomes zero);
    the buffers' rows take `values` where named, else their fill value (a recycled slot is a
    new Gaussian). Used to recycle Gaussian slots in place (transient maintenance, Eq. 10).
    """
    index = torch.as_tensor(index, device=field.device, dtype=torch.long).reshape(-1)
    unknown = set(values) - set(field.params) - set(field.buffers)
    if unknown:
        raise InputError(f"unknown Gaussian parameters {sorted(unknown)}")
    if index.numel() == 0:
        return
    if index.numel() and (int(index.min()) < 0 or int(index.max()) >= len(field)):
        raise InputError(f"Gaussian index out of range 0..{len(field) - 1}")
    for name, v in values.items():
        t = field.params.get(name, field.buffers.get(name))
        want = (index.numel(), *t.shape[1:])
        if tuple(v.shape) != want:
            raise InputError(f"reset values for {name!r} have shape {tuple(v.shape)}, expected {want}")

    def rows(name, t):
        t = t.clone()
        at = index.to(t.device)
        if name in values:
            t[at] = values[name].to(device=t.device, dtype=t.dtype)
        else:  # a buffer not named
            t[at] = field.buffer_fill[name]
        return t

    def state_rows(m):
        m = m.clone()
        m[index] = 0
        return m

    _edit(field, rows, state_rows, names=tuple(k for k in values if k in field.params))


def _as_mask(field: GaussianField, mask: torch.Tensor) -> torch.Tensor:
    mask = torch.as_tensor(mask, device=field.device)
    if mask.dtype != torch.bool or tuple(mask.shape) != (len(field),):
        raise InputError(f"mask must be a bool tensor of shape ({len(field)},), "
                         f"got {mask.dtype} {tuple(mask.shape)}")
    return mask
