"""Small helpers the ops and the model share."""

from __future__ import annotations

from typing import Optional, Tuple

import torch

__all__ = ["autocast_dtype", "pair"]


def autocast_dtype(device: torch.device) -> Optional[torch.dtype]:
    """The dtype autocast casts to on ``device`` here, or None when autocast is off."""
    if hasattr(torch, "get_autocast_dtype"):  # torch >= 2.4
        return torch.get_autocast_dtype(device.type) if torch.is_autocast_enabled(device.type) else None
    if device.type == "cpu":
        return torch.get_autocast_cpu_dtype() if torch.is_autocast_cpu_enabled() else None
    return torch.get_autocast_gpu_dtype() if torch.is_autocast_enabled() else None


def pair(v) -> Tuple[int, int]:
    """A convolution's stride, padding or kernel size as (rows, columns)."""
    return (int(v), int(v)) if isinstance(v, int) else (int(v[0]), int(v[1]))
