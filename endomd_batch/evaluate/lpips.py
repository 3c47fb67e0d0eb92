"""LPIPS (Zhang et al. 2018, AlexNet variant) from weights the user installed locally.

Nothing is downloaded: `evaluation.lpips_weights` must name one state-dict file (safetensors, or a
torch file loaded with `weights_only=True`) holding the AlexNet backbone in torchvision's layout
(`features.{0,3,6,8,10}.{weight,bias}`) and the five linear heads in the lpips package's layout
(`lin{0..4}.model.1.weight`, or `lin{k}.weight`). Merge the two published files into one, e.g.
`{**torch.load("alexnet-owt-7be5be79.pth"), **torch.load("lpips/weights/v0.1/alex.pth")}`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from endomd_batch.errors import ConfigError

_CONVS = ((0, 4, 2), (3, 1, 2), (6, 1, 1), (8, 1, 1), (10, 1, 1))  # (index, stride, padding)
_SHIFT = (-0.030, -0.088, -0.188)
_SCALE = (0.458, 0.448, 0.450)


def _load_state(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise ConfigError("evaluation.lpips_weights: file not found", path)
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            return load_file(str(path))
        state = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt file, unknown format, missing safetensors package
        raise ConfigError(f"evaluation.lpips_weights: cannot load ({exc})", path) from None
    if not isinstance(state, dict):
        raise ConfigError("evaluation.lpips_weights: not a state dict", path)
    return state


class LPIPS:
    """d(x, y) = Σ_l mean_hw ‖w_l ⊙ (f̂_l(x) − f̂_l(y))‖², f̂ = channel-normalised AlexNet taps."""

    def __init__(self, state: dict[str, torch.Tensor], device: torch.device, path: Path):
        def get(*names: str) -> torch.Tensor:
            for n in names:
                if n in state:
                    return state[n].to(device=device, dtype=torch.float32)
            raise ConfigError(f"evaluation.lpips_weights: missing {names[0]}", path)

        self.convs = [(get(f"features.{i}.weight"), get(f"features.{i}.bias"), s, p)
                      for i, s, p in _CONVS]
        self.lins = [get(f"lin{k}.model.1.weight", f"lin{k}.weight").reshape(1, -1, 1, 1)
                     for k in range(5)]
        for (w, _, _, _), lin in zip(self.convs, self.lins):
            if lin.shape[1] != w.shape[0]:
                raise ConfigError("evaluation.lpips_weights: linear head and backbone channel "
                                  f"counts differ ({lin.shape[1]} vs {w.shape[0]})", path)
        self.shift = torch.tensor(_SHIFT, device=device).view(1, 3, 1, 1)
        self.scale = torch.tensor(_SCALE, device=device).view(1, 3, 1, 1)
        self.device = device
        self.description = f"LPIPS (AlexNet) with local weights {path}"

    def _taps(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = (x - self.shift) / self.scale
        out = []
        for k, (w, b, s, p) in enumerate(self.convs):
            if k in (1, 2):
                x = F.max_pool2d(x, 3, 2)
            x = F.relu(F.conv2d(x, w, b, stride=s, padding=p))
            out.append(x)
        return out

    @torch.no_grad()
    def __call__(self, a: np.ndarray, b: np.ndarray) -> float:
        """LPIPS of two (H, W, 3) images in [0, 1]."""
        def t(img: np.ndarray) -> torch.Tensor:
            x = torch.as_tensor(np.asarray(img, np.float32), device=self.device)
            return x.permute(2, 0, 1)[None] * 2.0 - 1.0

        d = 0.0
        for fa, fb, lin in zip(self._taps(t(a)), self._taps(t(b)), self.lins):
            na = fa / (fa.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            nb = fb / (fb.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            d += float(((na - nb) ** 2 * lin).sum(1).mean())
        return d


def lpips_metric(weights: Path | None, device: torch.device) -> Callable | None:
    """The LPIPS metric, or None when no weights are configured."""
    if weights is None:
        return None
    path = Path(weights)
    return LPIPS(_load_state(path), device, path)


def _unavailable_reason(weights: Path | None) -> str:
    return ("unavailable: no weights configured (evaluation.lpips_weights); LPIPS weights are "
            "never downloaded")


lpips_metric.unavailable_reason = _unavailable_reason  # type: ignore[attr-defined]
