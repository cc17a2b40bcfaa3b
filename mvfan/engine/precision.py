"""Mixed precision: bf16 autocast (CPU and CUDA) and fp16 AMP with a gradient scaler (CUDA)."""

from __future__ import annotations

import contextlib
from typing import ContextManager, Optional

import torch

from mvfan.errors import MvfanError

__all__ = ["autocast", "check_precision", "make_grad_scaler"]

_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def check_precision(precision: str, device: torch.device) -> None:
    """Refuse combinations that do not run (or run badly) with a message saying what to use."""
    if precision not in ("fp32", "bf16", "fp16"):
        raise MvfanError(f"train.precision: expected fp32, bf16 or fp16, got {precision!r}")
    if precision == "fp16" and device.type != "cuda":
        raise MvfanError(f"train.precision fp16 needs a CUDA device (AMP with a gradient scaler); on {device.type} use bf16 or fp32")
    if precision == "bf16" and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise MvfanError(f"train.precision bf16: {torch.cuda.get_device_name(device)} has no bf16 support; use fp16 or fp32")


def autocast(precision: str, device: torch.device) -> ContextManager:
    """The forward pass's autocast context (a no-op for fp32). Losses are computed outside it."""
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=_DTYPES[precision])


def make_grad_scaler(precision: str, device: torch.device) -> Optional["torch.amp.GradScaler"]:
    """A GradScaler for fp16 on CUDA; None otherwise (bf16 has fp32's range and needs none)."""
    if precision != "fp16":
        return None
    return torch.amp.GradScaler(device.type)
