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

The operations at the bottom (add, remove, duplicate, reset) edit the parameter tensors and the
optimiser's moment tensors in one place, so the two never fall out of step (the pattern of gsplat's
strategy/ops.py).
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

    # -- optimisation -------------------------------------------------------------------------
    def zero_grad(self) -> None:
        self.optimizer.zero_grad(set_to_none=True)

    def step(self) -> None:
        self.optimizer.step()

    def moments(self, name: str) -> dict[str, torch.Tensor] | None:
        """Adam state of one parameter tensor (None before the first step)."""
        st = self.optimizer.state.get(self.params[name])
        return None if not st else st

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
        return field


# the parameters are the constructor's (which builds the optimiser the moments are loaded into)
_FIELD_STATE = {"isotropic": BOOL, "params": TENSORS, "optimizer": OPTIMIZER}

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
# Operations: each edits the parameters and the Adam moments together.
# ---------------------------------------------------------------------------------------------

_MOMENT_KEYS = ("exp_avg", "exp_avg_sq")


def _edit(field: GaussianField,
          param_fn: Callable[[str, torch.Tensor], torch.Tensor],
          moment_fn: Callable[[str, torch.Tensor], torch.Tensor],
          names: tuple[str, ...] | None = None) -> None:
    """Replace each parameter p by param_fn(name, p) and each of its moments m by moment_fn(name, m)."""
    names = tuple(field.params) if names is None else names
    for group in field.optimizer.param_groups:
        name = group["name"]
        if name not in names:
            continue
        old = group["params"][0]
        new = torch.nn.Parameter(param_fn(name, old.detach()), requires_grad=old.requires_grad)
        state = field.optimizer.state.pop(old, None)
        if state:
            for key in _MOMENT_KEYS:
                if key in state:
                    state[key] = moment_fn(name, state[key])
            field.optimizer.state[new] = state
        group["params"][0] = new
        field.params[name] = new


def add_gaussians(field: GaussianField, new: Mapping[str, torch.Tensor]) -> None:
    """Append Gaussians; their Adam moments start at zero. `new` must hold the field's parameters
    (normals exactly when the field stores them)."""
    new = {k: v for k, v in new.items() if v is not None}
    if set(new) != set(field.params):
        raise InputError(f"new Gaussians have {sorted(new)}, the field has {sorted(field.params)}")
    n_new = _check_shapes(new, field.isotropic)
    if n_new == 0:
        return

    def param_fn(name, p):
        return torch.cat([p, new[name].to(device=p.device, dtype=p.dtype)])

    def moment_fn(name, m):
        return torch.cat([m, m.new_zeros((n_new, *m.shape[1:]))])

    _edit(field, param_fn, moment_fn)


def remove_gaussians(field: GaussianField, mask: torch.Tensor) -> None:
    """Remove the Gaussians where `mask` (N,) is True, with their moments."""
    mask = _as_mask(field, mask)
    if not bool(mask.any()):
        return
    keep = ~mask
    _edit(field, lambda _n, p: p[keep], lambda _n, m: m[keep])


def keep_gaussians(field: GaussianField, mask: torch.Tensor) -> None:
    """Keep only the Gaussians where `mask` (N,) is True."""
    remove_gaussians(field, ~_as_mask(field, mask))


def duplicate_gaussians(field: GaussianField, mask: torch.Tensor) -> None:
    """Append copies of the Gaussians where `mask` is True; the copies' moments start at zero."""
    mask = _as_mask(field, mask)
    sel = mask.nonzero().squeeze(1)
    if sel.numel() == 0:
        return
    _edit(field,
          lambda _n, p: torch.cat([p, p[sel]]),
          lambda _n, m: torch.cat([m, m.new_zeros((sel.numel(), *m.shape[1:]))]))


def reset_gaussians(field: GaussianField, index: torch.Tensor,
                    values: Mapping[str, torch.Tensor]) -> None:
    """Overwrite the rows `index` of the named parameters; those rows' moments become zero.

    `values` may hold a subset of the parameters (e.g. only `logit_opacities`); used to recycle
    Gaussian slots in place (transient maintenance, Eq. 10).
    """
    index = torch.as_tensor(index, device=field.device, dtype=torch.long).reshape(-1)
    unknown = set(values) - set(field.params)
    if unknown:
        raise InputError(f"unknown Gaussian parameters {sorted(unknown)}")
    if index.numel() == 0:
        return
    if index.numel() and (int(index.min()) < 0 or int(index.max()) >= len(field)):
        raise InputError(f"Gaussian index out of range 0..{len(field) - 1}")
    for name, v in values.items():
        want = (index.numel(), *field.params[name].shape[1:])
        if tuple(v.shape) != want:
            raise InputError(f"reset values for {name!r} have shape {tuple(v.shape)}, expected {want}")

    def param_fn(name, p):
        p = p.clone()
        p[index] = values[name].to(device=p.device, dtype=p.dtype)
        return p

    def moment_fn(_name, m):
        m = m.clone()
        m[index] = 0
        return m

    _edit(field, param_fn, moment_fn, names=tuple(values))


def reset_opacities(field: GaussianField, max_opacity: float) -> None:
    """Clamp every opacity to at most `max_opacity` (3DGS opacity reset); changed rows' moments zero."""
    if not 0.0 < max_opacity < 1.0:
        raise InputError(f"max_opacity must lie in (0, 1), got {max_opacity}")
    cap = torch.logit(torch.tensor(max_opacity, dtype=torch.float64)).item()
    changed = (field.logit_opacities.detach() > cap).nonzero().squeeze(1)
    reset_gaussians(field, changed,
                    {"logit_opacities": torch.full((changed.numel(),), cap,
                                                   device=field.device, dtype=field.dtype)})


def _as_mask(field: GaussianField, mask: torch.Tensor) -> torch.Tensor:
    mask = torch.as_tensor(mask, device=field.device)
    if mask.dtype != torch.bool or tuple(mask.shape) != (len(field),):
        raise InputError(f"mask must be a bool tensor of shape ({len(field)},), "
                         f"got {mask.dtype} {tuple(mask.shape)}")
    return mask
