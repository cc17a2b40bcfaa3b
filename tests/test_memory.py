"""mvfan.engine.memory: glibc's malloc keeps freed blocks for reuse; MVFAN_MALLOC=default opts out."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

CODE = "from mvfan.engine.memory import retain_freed_memory; print(retain_freed_memory(), retain_freed_memory())"


def _run(env_extra):
    env = {k: v for k, v in os.environ.items() if k != "MVFAN_MALLOC"}
    env.update(env_extra)
    return subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, env=env, check=True).stdout.split()


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_retain_freed_memory_applies_once_on_glibc_and_can_be_turned_off():
    assert _run({}) == ["True", "True"]
    assert _run({"MVFAN_MALLOC": "default"}) == ["False", "False"]



MMAPPED = """
import ctypes, torch
from mvfan.engine.memory import retain_freed_memory
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks",
                                              "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = Info
retain_freed_memory()
x = torch.ones(25 * 2**20)  # 100 MB, above glibc's largest mmap threshold (32 MB)
print(libc.mallinfo2().hblkhd // 2**20)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc"
                    or tuple(int(v) for v in platform.libc_ver()[1].split(".")[:2]) < (2, 33), reason="glibc >= 2.33 (mallinfo2)")
def test_blocks_above_the_mmap_threshold_come_from_the_heap():
    # Training activations are mostly above 32 MB; mmapped, each would be page-faulted anew every step.
    def mapped_mb(env_extra):
        env = {k: v for k, v in os.environ.items() if k != "MVFAN_MALLOC"}
        env.update(env_extra)
        return int(subprocess.run([sys.executable, "-c", MMAPPED], capture_output=True, text=True, env=env, check=True).stdout)

    assert mapped_mb({}) < 50
    assert mapped_mb({"MVFAN_MALLOC": "default"}) >= 100
