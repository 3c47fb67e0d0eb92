"""One convention for every piece of state a checkpoint carries: each value names the `Codec`
that writes it as tensors and plain values (no pickle on load: torch.load(weights_only=True))
and reads it back. A dataclass names them in its fields' metadata (`state_field`), another class
in a table of its attributes; `encode` and `decode_into` walk either, so an attribute without a
codec fails at the first save and a checkpoint with other attributes is refused, not half-loaded.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from endomd_batch.data.framestore import Frame


class Restore:
    """What decoding needs beyond the checkpoint: the device the tensors go to (None: where
    they are) and, for state that keeps frames, the frames by position (each read once)."""

    def __init__(self, frame_at: Callable[[int], Frame] | None, device: torch.device | None):
        self._frame_at = frame_at
        self._cache: dict[int, Frame] = {}
        self.device = device

    def frame(self, position: int) -> Frame:
        if self._frame_at is None:
            raise ValueError(f"frame {position} is needed to restore this state, and no frame "
                             "store was given")
        if position not in self._cache:
            self._cache[position] = self._frame_at(position)
        return self._cache[position]


@dataclass(frozen=True)
class Codec:
    """One value type's checkpoint form. `decode(data, restore, fresh)`: `fresh` is the value in
    a newly built object (it carries what the configuration fixes: deque lengths, settings)."""

    encode: Callable[[Any], Any]
    decode: Callable[[Any, Restore, Any], Any]


def to_tensor(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.array(a, copy=True))


def to_array(t: torch.Tensor) -> np.ndarray:
    return t.numpy().copy()


def cloned(value: Any) -> Any:
    """`value` with every tensor in it (through dicts, lists and tuples) detached and copied."""
    if isinstance(value, torch.Tensor):
        return value.detach().clone()
    if isinstance(value, dict):
        return {k: cloned(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(cloned(v) for v in value)
    return value


def _tensor_decode(t: torch.Tensor, r: Restore) -> torch.Tensor:
    return (t if r.device is None else t.to(r.device)).clone()


def optional(c: Codec) -> Codec:
    return Codec(lambda v: None if v is None else c.encode(v),
                 lambda d, r, fresh: None if d is None else c.decode(d, r, fresh))


INT = Codec(int, lambda d, r, fresh: int(d))
BOOL = Codec(bool, lambda d, r, fresh: bool(d))
OPTIONAL_INT = optional(INT)
INTS = Codec(lambda xs: [int(x) for x in xs], lambda d, r, fresh: list(d))
BOOLS = Codec(lambda xs: [bool(x) for x in xs], lambda d, r, fresh: list(d))
ARRAY = Codec(to_tensor, lambda d, r, fresh: to_array(d))
ARRAYS = Codec(lambda xs: [to_tensor(x) for x in xs], lambda d, r, fresh: [to_array(x) for x in d])
ARRAY_DEQUE = Codec(lambda xs: [to_tensor(x) for x in xs],
                    lambda d, r, fresh: deque((to_array(x) for x in d), maxlen=fresh.maxlen))
TENSOR = Codec(lambda t: t.detach().cpu().clone(), lambda d, r, fresh: _tensor_decode(d, r))
TENSORS = Codec(lambda ts: {k: t.detach().cpu().clone() for k, t in ts.items()},
                lambda d, r, fresh: {k: _tensor_decode(t, r) for k, t in d.items()})


def _optimizer_decode(d: dict, r: Restore, fresh: torch.optim.Optimizer) -> torch.optim.Optimizer:
    # torch moves the moments to their parameters' device and keeps the step counters where they
    # are (on the CPU unless the optimiser is capturable)
    fresh.load_state_dict(cloned(d))
    return fresh


# an optimiser's own state_dict: moments, step counts and hyper-parameters per parameter group;
# decoded into the fresh optimiser of the same parameters
OPTIMIZER = Codec(lambda opt: cloned(opt.state_dict()), _optimizer_decode)


def state_field(codec: Codec, factory: Callable[[], Any] | None = None,
                default: Any = dataclasses.MISSING) -> Any:
    """A dataclass field that travels through checkpoints with `codec`."""
    meta = {"codec": codec}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def field_codecs(obj: Any) -> dict[str, Codec]:
    """The codecs of a dataclass (instance or class), by field name."""
    out = {}
    for f in dataclasses.fields(obj):
        codec = f.metadata.get("codec")
        if codec is None:
            name = obj.__name__ if isinstance(obj, type) else type(obj).__name__
            raise TypeError(f"{name}.{f.name} has no checkpoint codec")
        out[f.name] = codec
    return out


def encode(obj: Any, codecs: Mapping[str, Codec]) -> dict:
    """The attributes of `obj` that `codecs` names, in their checkpoint form."""
    return {name: c.encode(getattr(obj, name)) for name, c in codecs.items()}


def check_names(data: Mapping, codecs: Mapping[str, Codec], what: str) -> None:
    if set(data) != set(codecs):
        raise ValueError(f"checkpoint {what} has fields {sorted(data)}, not {sorted(codecs)}")


def decode_into(obj: Any, data: Mapping, codecs: Mapping[str, Codec], restore: Restore) -> Any:
    """Set the attributes of `obj`, a newly built object, from `data`, in the order of `codecs`
    (a codec may read what an earlier one restored); returns `obj`."""
    check_names(data, codecs, type(obj).__name__)
    for name, c in codecs.items():
        setattr(obj, name, c.decode(data[name], restore, getattr(obj, name)))
    return obj
