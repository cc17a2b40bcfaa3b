"""How a training process runs: stopping at a step boundary on a signal, deterministic CPU kernels,
and steps skipped for non-finite values (the kill points of the kill / resume tests: mvfan.reliability)."""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Any, Callable, Dict, Iterator, List

import torch

# The kill points live with the other test hooks; imported from here by older code and tests.
from mvfan.engine.memory import release_inherited_memory
from mvfan.reliability import KILL_ENV, STOP_SIGNALS, Interrupted, kill_point, quiet_worker_signals

__all__ = ["KILL_ENV", "NonFiniteSteps", "StopFlag", "deterministic_on_cpu", "init_loader_worker", "kill_point", "snapshot_batchnorm"]


def init_loader_worker(worker_id: int = 0) -> None:
    """The ``worker_init_fn`` of mvfan's DataLoaders: signals left to the main process, inherited heap released.

    SIGINT is ignored and SIGTERM ends the worker quietly (mvfan.reliability.quiet_worker_signals),
    so that a Ctrl-C or a scheduler's SIGTERM to the process group is handled by the main process
    alone, which then shuts its workers down; the free heap pages of the parent are handed back
    (mvfan.engine.memory.release_inherited_memory).
    """
    quiet_worker_signals()
    release_inherited_memory(worker_id)


class StopFlag:
    """SIGINT / SIGTERM ask the loop to stop at the next step boundary and save; a second one aborts.

    Inside :meth:`abortable` (a validation: nothing there is lost, ``--resume`` repeats it) the
    first signal raises :class:`mvfan.reliability.Interrupted` at once. ``signum`` is the signal
    that asked to stop (0: none).
    """

    def __init__(self) -> None:
        self.requested = False
        self.signum = 0
        self._abortable = False
        self._saved: Dict[int, Any] = {}

    def __enter__(self) -> "StopFlag":
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._saved[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        first = not self.requested
        self.requested = True
        self.signum = self.signum or signum
        if not first or self._abortable:
            raise Interrupted(signum)

    @contextmanager
    def abortable(self) -> Iterator[None]:
        """A stretch that a signal may end at once (raising Interrupted), also one that came just before it."""
        if self.requested:
            raise Interrupted(self.signum)
        self._abortable = True
        try:
            yield
        finally:
            self._abortable = False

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
