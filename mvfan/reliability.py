"""How every command ends on SIGINT / SIGTERM, and the test hooks of the reliability tests.

Every ``mvfan`` command runs under :func:`stop_on_signals`: the first SIGINT (Ctrl-C) or SIGTERM
(``kill``, a job scheduler) raises :class:`Interrupted` in the main thread, the command cleans up
what it started (temporary files, worker processes) and says what it kept, and the process exits
with the shell's status for the signal (130 for SIGINT, 143 for SIGTERM). Training instead stops at
the next step boundary and saves (mvfan.engine.runtime.StopFlag). Worker processes (DataLoader
workers, bench workers) leave the decision to the main process (:func:`quiet_worker_signals`).

The hooks, inert unless their environment variable is set (tests only):

* ``MVFAN_TEST_KILL_AT=NAME:N[:SIGNAL][,...]``: the N-th time the process passes the point NAME it sends
  itself SIGNAL (``KILL``, the default: no clean-up; ``INT``; ``TERM``), so a test can stop a real
  process at an exact place (:func:`kill_point`).
* ``MVFAN_TEST_FAIL_WRITE=PATTERN[:N[:ERRNO]]``: the N-th write (default 1st) of a file whose name
  matches the glob PATTERN fails with OSError ERRNO (``ENOSPC``, the default; ``EROFS``,
  ``EACCES``), as a full, read-only or protected disk would (:func:`write_fault`).
"""

from __future__ import annotations

import errno as errno_codes
import fnmatch
import os
import signal
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Dict, Iterator, List, Tuple

from mvfan.errors import MvfanError

__all__ = ["FAIL_ENV", "Interrupted", "KILL_ENV", "KILL_POINTS", "STOP_SIGNALS", "kill_point",
           "quiet_worker_signals", "reset_test_hooks", "stop_on_signals", "write_fault"]

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    """The command was asked to stop by SIGINT or SIGTERM.

    A KeyboardInterrupt, so that ``except Exception`` never swallows it. ``notes`` collect, on the
    way out, what the interrupted command kept and how to continue; ``status`` is the exit status
    a shell reports for the signal (128 + its number).
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum
        self.notes: List[str] = []

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def status(self) -> int:
        return 128 + self.signum

    def note(self, text: str) -> "Interrupted":
        """Add what was kept (one sentence); returns self, to re-raise."""
        self.notes.append(text)
        return self


def _raise_interrupted(signum, frame) -> None:
    raise Interrupted(signum)


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """While inside, SIGINT and SIGTERM raise :class:`Interrupted` in the main thread (elsewhere: no change).

    Without it SIGTERM would end the process at once, leaving temporary files and worker processes
    behind, and SIGINT would raise a plain KeyboardInterrupt.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    saved = {sig: signal.signal(sig, _raise_interrupted) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)


def _exit_quietly(signum, frame) -> None:
    os._exit(0)


def quiet_worker_signals() -> None:
    """In a worker process: ignore SIGINT and end at once, with status 0, on SIGTERM.

    A Ctrl-C reaches every process of the terminal's process group; the main process decides what
    it means (training finishes its step and saves) and shuts its workers down. SIGTERM (a job
    scheduler signals the whole group) ends a worker with status 0, so that the main process, which
    got the same signal, reports the interruption rather than a worker "killed by signal" (torch's
    DataLoader raises that for a worker that dies of a signal).
    """
    if threading.current_thread() is not threading.main_thread():
        return
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _exit_quietly)


# --------------------------------------------------------------------------- kill points (tests only)

KILL_ENV = "MVFAN_TEST_KILL_AT"
KILL_POINTS = ("step", "checkpoint", "validation", "batch", "write")
_KILL_SIGNALS = {"KILL": signal.SIGKILL, "INT": signal.SIGINT, "TERM": signal.SIGTERM}
_passed: Dict[str, int] = {}


def kill_point(name: str) -> None:
    """A place where the kill / signal tests can stop this process.

    With ``MVFAN_TEST_KILL_AT=NAME:N[:SIGNAL]`` in the environment the process sends itself SIGNAL
    (default KILL: no clean-up) the N-th time it passes the point NAME: ``step`` (between backward
    and the optimizer update), ``checkpoint`` (a checkpoint half written to its temporary file),
    ``validation`` (predictions made, not yet scored), ``batch`` (an inference batch predicted, its
    detections not yet used) or ``write`` (a file written to its temporary name, not yet renamed).
    Several aims are separated by commas (``step:1:INT,checkpoint:1:INT``: a second signal while the
    stop is being saved). Without the variable, as always outside tests, this does nothing.
    """
    spec = os.environ.get(KILL_ENV)
    if not spec:
        return
    aims = [_parse_kill_spec(part) for part in spec.split(",")]
    if all(target != name for target, _, _ in aims):
        return
    _passed[name] = _passed.get(name, 0) + 1
    for target, count, signum in aims:
        if target == name and _passed[name] == count:
            os.kill(os.getpid(), signum)


def _parse_kill_spec(spec: str) -> Tuple[str, int, int]:
    name, _, rest = spec.partition(":")
    count, _, sig = rest.partition(":")
    if name not in KILL_POINTS or not count.isdigit() or int(count) < 1 or (sig and sig not in _KILL_SIGNALS):
        raise MvfanError(f"environment variable {KILL_ENV}={spec!r}: expected NAME:N or NAME:N:SIGNAL with NAME one of "
                         f"{', '.join(KILL_POINTS)}, N >= 1 and SIGNAL one of {', '.join(_KILL_SIGNALS)} (a test hook; "
                         "unset it to run normally)")
    return name, int(count), _KILL_SIGNALS[sig or "KILL"]


# --------------------------------------------------------------------------- failing writes (tests only)

FAIL_ENV = "MVFAN_TEST_FAIL_WRITE"
_FAIL_ERRNOS = ("ENOSPC", "EROFS", "EACCES", "EDQUOT", "EIO")
_writes: Dict[str, int] = {}


def write_fault(path: Path) -> None:
    """Raise the OSError a failing disk would, when ``MVFAN_TEST_FAIL_WRITE`` asks for it (see the module docstring).

    Called by every writer of mvfan's outputs just before it writes ``path``: the atomic writer
    (mvfan.io.write_atomic), checkpoints, metrics.jsonl, TensorBoard's folder. The N-th
    call for a matching name raises; the others, and every call without the variable, do nothing.
    """
    spec = os.environ.get(FAIL_ENV)
    if not spec:
        return
    pattern, count, code = _parse_fail_spec(spec)
    name = Path(path).name
    if not fnmatch.fnmatchcase(name, pattern):
        return
    key = f"{spec}\0{pattern}"
    _writes[key] = _writes.get(key, 0) + 1
    if _writes[key] == count:
        number = getattr(errno_codes, code)
        raise OSError(number, os.strerror(number), str(path))


def _parse_fail_spec(spec: str) -> Tuple[str, int, str]:
    pattern, _, rest = spec.partition(":")
    count, _, code = rest.partition(":")
    if not pattern or (count and (not count.isdigit() or int(count) < 1)) or (code and code not in _FAIL_ERRNOS):
        raise MvfanError(f"environment variable {FAIL_ENV}={spec!r}: expected PATTERN[:N[:ERRNO]] with N >= 1 and ERRNO one "
                         f"of {', '.join(_FAIL_ERRNOS)} (a test hook; unset it to run normally)")
    return pattern, int(count or 1), code or "ENOSPC"


def reset_test_hooks() -> None:
    """Forget how often the hooks' points were passed (for tests that set the variables in-process)."""
    _passed.clear()
    _writes.clear()
