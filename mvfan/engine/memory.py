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
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform
import sys

__all__ = ["retain_freed_memory"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_MMAP_MAX = -4
_MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's maximum on 64-bit systems
_TRIM_THRESHOLD = 1 << 30
_applied = False


def retain_freed_memory() -> bool:
    """Tune glibc's malloc as described in the module docstring; returns whether it was applied."""
    global _applied
    if _applied:
        return True
    if os.environ.get("MVFAN_MALLOC", "").lower() == "default":
        return False
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _applied = (mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD) == 1 and mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD) == 1
                and mallopt(_M_MMAP_MAX, 0) == 1)
    return _applied
