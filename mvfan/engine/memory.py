"""Keep freed memory for reuse: glibc's malloc otherwise unmaps every large block when it is freed.

A forward pass allocates and frees the same large activations (canvases, convolution outputs of a
few MB each) frame after frame. glibc serves blocks above its mmap threshold with a fresh ``mmap``
and gives them back with ``munmap`` on free, so every frame pays the page faults of touching that
memory again. On the 2-core development CPU that was about a quarter of PointPillars' bf16
inference time (benchmarks/RESULTS.md). Raising the mmap threshold to 32 MB (glibc's largest) and
the trim threshold to 1 GB keeps those blocks in the heap for reuse, as jemalloc or tcmalloc would.
Blocks above 32 MB would still be mmapped, and while training nearly every activation is (a
64-channel map of two Astyx frames is 40 MB): a fresh 40 MB block costs about 10 ms of page faults,
more than the operation that fills it (ReLU: 2 ms). So mmap is turned off for the main heap as well
(``M_MMAP_MAX`` 0; glibc still maps memory where the heap cannot grow, and for other threads'
arenas). That made bf16 training steps 1.16x faster and raised their peak memory by 10% (PointPillars,
1.4 -> 1.56 GB at batch 2) to 22% (MVFAN, 2.9 -> 3.5 GB): the heap keeps blocks that a later, larger
request cannot reuse (benchmarks/RESULTS.md). After its peak the process keeps what it freed below
the top of the heap.

``mvfan`` applies it to the commands that run models (train, predict, evaluate, visualize, demo,
bench); library users can call :func:`retain_freed_memory` themselves. Set ``MVFAN_MALLOC=default``
to keep glibc's defaults. Elsewhere than Linux with glibc it does nothing.

A forked DataLoader worker inherits that heap, freed blocks included, shared copy-on-write with the
parent. The parent rewrites its freed blocks at every step, and each write to a shared page leaves
the old copy to the worker: within an epoch the worker held a private copy of the whole heap
(MVFAN at batch 4: 8.85 GB of the parent's 8.92 GB, doubling the run's memory; docs/results.md,
"Where the runs stand"). :func:`release_inherited_memory`, the ``worker_init_fn`` of mvfan's loaders,
hands the free pages back in the worker right after the fork (``malloc_trim(0)``), so that only the
live data stays shared.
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
