"""Which torch device a run uses, decided in one place."""

from __future__ import annotations

import torch

from endomd_batch.errors import ConfigError


def resolve_device(name: str, *, fall_back_to_cpu: bool = False) -> torch.device:
    """The device named in a config (`auto`, `cpu`, `cuda`, `cuda:N`).

    `auto` is CUDA when torch sees a GPU, else the CPU. A named CUDA device on a machine
    without one is an error — a run asked for a GPU should not silently take hours on the CPU —
    unless `fall_back_to_cpu` (reading outputs back, e.g. to evaluate or export them, works on
    either device; the figures differ only by the rasterizers' float rounding).
    """
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        if fall_back_to_cpu:
            return torch.device("cpu")
        raise ConfigError(f"device '{name}' was asked for, but torch sees no CUDA device")
    try:
        return torch.device(name)
    except RuntimeError:
        raise ConfigError(f"unknown device '{name}' (auto, cpu, cuda or cuda:N)") from None
