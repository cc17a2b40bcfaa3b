"""How a training process runs: stopping at a step boundary on a signal, deterministic CPU kernels."""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Any, Dict

import torch

__all__ = ["StopFlag", "deterministic_on_cpu"]


class StopFlag:
    """SIGINT / SIGTERM ask the loop to stop at the next step boundary and save; a second one aborts."""

    def __init__(self) -> None:
        self.requested = False
        self._saved: Dict[int, Any] = {}

    def __enter__(self) -> "StopFlag":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._saved[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc) -> None:
        for sig, handler in self._saved.items():
            signal.signal(sig, handler)


@contextmanager
def deterministic_on_cpu(device: torch.device):
    """On the CPU, use torch's deterministic kernels while training.

    The CPU backward of advanced indexing (``x[idx]`` with repeated indices, as in the 3-NN
    interpolation and the pillar-to-point gathers) adds with atomics in whatever order the threads
    run, so under machine load two runs differ in the last bits. The deterministic variant sorts
    first; benchmarks/bench_train.py measures no difference in step time on a CPU. On CUDA torch's
    default kernels are kept (their deterministic variants are slow or absent).
    """
    if device.type != "cpu":
        yield
        return
    previous, previous_warn = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    previous_fill = torch.utils.deterministic.fill_uninitialized_memory
    torch.use_deterministic_algorithms(True, warn_only=True)
    # Filling every new tensor with NaN (a debugging aid of deterministic mode) only costs time here.
    torch.utils.deterministic.fill_uninitialized_memory = False
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(previous, warn_only=previous_warn)
        torch.utils.deterministic.fill_uninitialized_memory = previous_fill
