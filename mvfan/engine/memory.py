"""Keep freed memory for reuse, and hand back the free pages a forked loader worker inherits.

:func:`retain_freed_memory` tunes glibc's malloc so that the large blocks a forward pass or a
training step frees stay in the heap for the next one instead of being unmapped: the mmap
threshold at 32 MB (glibc's largest), the trim threshold at 1 GB, and no mmap for the main heap
(``M_MMAP_MAX`` 0; glibc still maps memory where the heap cannot grow, and for other threads'
arenas). After its peak the process keeps what it freed below the top of the heap. ``mvfan``
applies it to the commands that run models (train, predict, evaluate, visualize, demo, bench);
library users can call it themselves. ``MVFAN_MALLOC=default`` keeps glibc's defaults. Elsewhere
than Linux with glibc it does nothing.

:func:`release_inherited_memory`, the ``worker_init_fn`` of mvfan's loaders, hands the free pages a
forked DataLoader worker inherited from that heap back right after the fork (``malloc_trim(0)``),
so that only the live data stays shared with the parent.

Why, and what both do to speed and peak memory: docs/speed.md, "Freed memory kept for reuse".
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform
import sys

__all__ = ["release_inherited_memory", "retain_freed_memory"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_MMAP_MAX = -4
_MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's maximum on 64-bit systems
_TRIM_THRESHOLD = 1 << 30
_applied = False


def _libc():
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None


def retain_freed_memory() -> bool:
    """Tune glibc's malloc as described in the module docstring; returns whether it was applied."""
    global _applied
    if _applied:
        return True
    if os.environ.get("MVFAN_MALLOC", "").lower() == "default":
        return False
    libc = _libc()
    mallopt = getattr(libc, "mallopt", None)
    if mallopt is None:
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _applied = (mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD) == 1 and mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD) == 1
                and mallopt(_M_MMAP_MAX, 0) == 1)
    return _applied


def release_inherited_memory(worker_id: int = 0) -> bool:
    """Give the free heap pages of this process back to the system (glibc's ``malloc_trim(0)``).

    The ``worker_init_fn`` of mvfan's DataLoaders: in a freshly forked worker it drops the parent's
    freed blocks from the worker's address space, so that the parent's later writes to them copy
    nothing (module docstring). Live data, the dataset included, stays shared. Returns whether it
    ran (Linux with glibc only); ``worker_id`` is DataLoader's argument and unused.
    """
    trim = getattr(_libc(), "malloc_trim", None)
    if trim is None:
        return False
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    trim(0)
    return True
