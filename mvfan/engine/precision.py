"""Mixed precision: bf16 autocast (CPU and CUDA), fp16 AMP with a gradient scaler (CUDA), and
``auto``, which picks bf16 where the device computes it natively and fp32 elsewhere.

bf16 is several times faster than fp32 on CPUs with AMX and on recent GPUs, and several times
*slower* where it is emulated (measured on an AVX2-only AMD EPYC: a training step 8x slower than
fp32; benchmarks/RESULTS.md). So ``auto`` (the default of every command) asks the hardware, see
:func:`mvfan.engine.machine.native_bf16`.
"""

from __future__ import annotations

import contextlib
import sys
from typing import ContextManager, Optional, Tuple

import torch

from mvfan.engine.machine import native_bf16
from mvfan.errors import MvfanError

__all__ = ["PRECISIONS", "autocast", "check_precision", "make_grad_scaler", "resolve_precision"]

PRECISIONS = ("auto", "fp32", "bf16", "fp16")
_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def resolve_precision(precision: str, device: torch.device, *, what: str = "precision", warn: bool = True) -> Tuple[str, str]:
    """The precision to run (``fp32``, ``bf16`` or ``fp16``) and why, for a requested one.

    ``auto`` gives bf16 where the device computes bf16 natively (a CUDA GPU with bf16, a CPU where
    oneDNN has bf16 instructions: AMX or AVX512-BF16 on x86), fp32 elsewhere. An explicit choice
    is kept; with ``warn``, bf16 on a CPU without native bf16 prints a one-line warning.

    Returns:
        ``(precision, reason)``, e.g. ``("fp32", "auto: no native bf16 on this CPU")``.
    """
    device = torch.device(device)
    if precision not in PRECISIONS:
        raise MvfanError(f"{what}: expected one of {', '.join(PRECISIONS)}, got {precision!r}")
    native = native_bf16(device)
    if precision == "auto":
        where = "GPU" if device.type == "cuda" else "CPU" if device.type == "cpu" else device.type
        return ("bf16", f"auto: native bf16 on this {where}") if native else ("fp32", f"auto: no native bf16 on this {where}")
    if precision == "bf16" and device.type == "cpu" and not native and warn:
        print(f"mvfan: warning: {what} bf16 on a CPU without native bf16 (no AMX or AVX512-BF16 in use): bf16 is emulated "
              f"there and runs several times slower than fp32 (8x for a training step on an AVX2 CPU); "
              f"'auto' picks fp32 on this machine", file=sys.stderr)
    return precision, "set explicitly"


def check_precision(precision: str, device: torch.device) -> None:
    """Refuse combinations that do not run (or run badly) with a message saying what to use.

    ``precision`` is a resolved one (see :func:`resolve_precision`).
    """
    if precision not in ("fp32", "bf16", "fp16"):
        raise MvfanError(f"train.precision: expected fp32, bf16 or fp16 (or auto), got {precision!r}")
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
