"""How a training process runs: stopping at a step boundary on a signal, deterministic CPU kernels,
steps skipped for non-finite values, and the kill points of the kill / resume tests."""

from __future__ import annotations

import os
import signal
import threading
from contextlib import contextmanager
from typing import Any, Callable, Dict, List

import torch

from mvfan.errors import MvfanError

__all__ = ["KILL_ENV", "NonFiniteSteps", "StopFlag", "deterministic_on_cpu", "kill_point", "snapshot_batchnorm"]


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


# --------------------------------------------------------------------------- non-finite steps


class NonFiniteSteps:
    """Counts the optimizer steps skipped for a non-finite loss or gradient, and the current streak of them.

    ``limit`` (``train.max_nonfinite_steps``; 0: none) is the streak at which the run stops. Both
    counts travel in the checkpoint, so a resumed run goes on counting.
    """

    def __init__(self, limit: int, total: int = 0, streak: int = 0) -> None:
        self.limit, self.total, self.streak = limit, total, streak

    def record(self, finite: bool) -> None:
        if finite:
            self.streak = 0
        else:
            self.total += 1
            self.streak += 1

    @property
    def exhausted(self) -> bool:
        return self.limit > 0 and self.streak >= self.limit


def snapshot_batchnorm(model: torch.nn.Module) -> Callable[[], None]:
    """Copy the BatchNorm running statistics; the returned function puts them back.

    A training forward pass updates them before the loss is known, so a step skipped for a
    non-finite loss would otherwise leave NaN statistics behind.
    """
    saved: List[tuple] = []
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, torch.nn.modules.batchnorm._BatchNorm) and module.track_running_stats:
                saved += [(buf, buf.clone()) for buf in (module.running_mean, module.running_var, module.num_batches_tracked)
                          if buf is not None]

    def restore() -> None:
        with torch.no_grad():
            for buf, copy in saved:
                buf.copy_(copy)

    return restore


# --------------------------------------------------------------------------- kill points (tests only)

KILL_ENV = "MVFAN_TEST_KILL_AT"
KILL_POINTS = ("step", "checkpoint", "validation")
_passed: Dict[str, int] = {}


def kill_point(name: str) -> None:
    """A place where the kill / resume tests can stop this process with SIGKILL.

    With ``MVFAN_TEST_KILL_AT=NAME:N`` in the environment the process kills itself (SIGKILL, no
    clean-up) the N-th time it passes the point NAME: ``step`` (between backward and the
    optimizer update), ``checkpoint`` (a checkpoint half written to its temporary file) or
    ``validation`` (predictions made, not yet scored). Without the variable, as always outside
    tests, this does nothing.
    """
    spec = os.environ.get(KILL_ENV)
    if not spec:
        return
    target, count = _parse_kill_spec(spec)
    if target != name:
        return
    _passed[name] = _passed.get(name, 0) + 1
    if _passed[name] == count:
        os.kill(os.getpid(), signal.SIGKILL)


def _parse_kill_spec(spec: str) -> tuple:
    name, _, count = spec.partition(":")
    if name not in KILL_POINTS or not count.isdigit() or int(count) < 1:
        raise MvfanError(f"environment variable {KILL_ENV}={spec!r}: expected NAME:N with NAME one of "
                         f"{', '.join(KILL_POINTS)} and N >= 1 (a test hook; unset it to train normally)")
    return name, int(count)
