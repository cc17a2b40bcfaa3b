"""What machine a command runs on: the CPU (or GPU), the instruction sets torch's kernels use, and
whether it computes bf16 natively. Every speed figure mvfan prints names it (`mvfan bench`,
`mvfan train`, benchmarks/RESULTS.md).

The instruction sets torch uses can be lowered below what the CPU has: ``ATEN_CPU_CAPABILITY``
(ATen's vectorised kernels), ``ONEDNN_MAX_CPU_ISA`` (oneDNN's convolutions and bf16 matrix
products) and ``MKL_ENABLE_INSTRUCTIONS`` (MKL's float32 matrix products). With all three set to
AVX2 an AVX-512 machine runs the kernels an AVX2-only CPU runs (what CI does for the model tests);
:func:`describe` reports the lowered sets, and :func:`native_bf16` follows oneDNN's.
"""

from __future__ import annotations

import os
import platform
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Dict

import torch

__all__ = ["ISA_ENV", "MachineInfo", "describe", "native_bf16"]

ISA_ENV = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_ENABLE_INSTRUCTIONS")
# oneDNN ISA limits under which its bf16 kernels use bf16 instructions (AVX512_CORE_BF16 and up,
# AMX, AVX10); a lower limit (AVX2, AVX512_CORE, ...) leaves bf16 emulated in float32.
_ONEDNN_BF16_ISAS = ("ALL", "AVX512_CORE_BF16", "AVX512_CORE_FP16", "AVX512_CORE_AMX", "AVX512_CORE_AMX_FP16",
                     "AVX10_1_512", "AVX10_1_512_AMX", "AVX10_1_512_AMX_FP16", "AVX10_2_512", "AVX10_2_512_AMX_2")


@dataclass(frozen=True)
class MachineInfo:
    """A machine as speed figures name it.

    Attributes:
        device: ``cpu``, ``cuda:0``, ...
        name: CPU model (``/proc/cpuinfo``) or GPU name.
        isa: the CPU's vector instruction sets, e.g. ``AVX-512 + AMX-BF16`` or ``AVX2 + FMA``.
        kernels: what torch's CPU kernels run as here: ATen's capability, and the limits set by the
            environment variables of :data:`ISA_ENV` (``AVX2 (ONEDNN_MAX_CPU_ISA=AVX2, ...)``).
        native_bf16: bf16 runs in bf16 instructions (AMX / AVX512-BF16 on x86, BF16 on ARM, a
            bf16-capable CUDA GPU), so bf16 is the fast precision.
        threads: torch's intra-op threads.
        torch: torch's version.
    """

    device: str
    name: str
    isa: str
    kernels: str
    native_bf16: bool
    threads: int
    torch: str

    def as_dict(self) -> Dict[str, object]:
        return asdict(self)

    def line(self) -> str:
        """One line for logs and tables."""
        bf16 = "native bf16" if self.native_bf16 else "no native bf16"
        return f"{self.name} ({self.isa}; kernels {self.kernels}; {bf16}; {self.threads} threads; torch {self.torch})"


@lru_cache(maxsize=None)
def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.lower().startswith(("model name", "hardware", "cpu model")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def _cpu_flag(name: str) -> bool:
    check = getattr(torch.cpu, f"_is_{name}_supported", None)  # torch >= 2.3 on x86
    return bool(check()) if check is not None else False


def _cpu_isa() -> str:
    machine = platform.machine().lower()
    if machine in ("x86_64", "amd64", "i386", "i686"):
        parts = ["AVX-512" if _cpu_flag("avx512") else "AVX2 + FMA" if _cpu_flag("avx2") else "SSE"]
        if _cpu_flag("amx_tile"):
            parts.append("AMX-BF16")
        elif _cpu_flag("avx512_bf16"):
            parts.append("AVX512-BF16")
        return " + ".join(parts)
    return machine or "unknown"


def _onednn_bf16_instructions() -> bool:
    """oneDNN runs bf16 in bf16 instructions here (not emulated, not limited away by the environment)."""
    if not (torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()):
        return False
    limit = os.environ.get("ONEDNN_MAX_CPU_ISA", os.environ.get("DNNL_MAX_CPU_ISA", "")).strip().upper()
    if limit and limit not in _ONEDNN_BF16_ISAS:
        return False
    if platform.machine().lower() in ("x86_64", "amd64"):
        # oneDNN also reports bf16 "support" on plain AVX-512, where it emulates it in float32.
        return _cpu_flag("amx_tile") or _cpu_flag("avx512_bf16")
    return True


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bf16 natively (then ``precision: auto`` trains and infers in bf16)."""
    device = torch.device(device)
    if device.type == "cuda":  # Ampere (sm_80) and newer; torch.cuda.is_bf16_supported() also counts emulation
        index = device.index if device.index is not None else torch.cuda.current_device()
        return torch.cuda.get_device_capability(index)[0] >= 8
    if device.type == "cpu":
        return _onednn_bf16_instructions()
    return False


def describe(device: torch.device) -> MachineInfo:
    """The machine behind ``device`` (see :class:`MachineInfo`)."""
    device = torch.device(device)
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        major, minor = torch.cuda.get_device_capability(index)
        return MachineInfo(device=f"cuda:{index}", name=torch.cuda.get_device_name(index), isa=f"CUDA sm_{major}{minor}",
                           kernels="cuDNN" if torch.backends.cudnn.is_available() else "CUDA",
                           native_bf16=native_bf16(device), threads=torch.get_num_threads(), torch=torch.__version__)
    limits = [f"{k}={os.environ[k]}" for k in ISA_ENV if os.environ.get(k)]
    kernels = torch.backends.cpu.get_cpu_capability() + (f" ({', '.join(limits)})" if limits else "")
    return MachineInfo(device=str(device), name=_cpu_name() if device.type == "cpu" else device.type, isa=_cpu_isa(),
                       kernels=kernels, native_bf16=native_bf16(device), threads=torch.get_num_threads(),
                       torch=torch.__version__)
