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


FORKED = """
import multiprocessing as mp, sys, torch
from mvfan.engine.memory import release_inherited_memory, retain_freed_memory
assert retain_freed_memory()
def anon_mb():
    with open("/proc/self/smaps_rollup") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("Anonymous:")) // 1024
def worker(release, ready, q):
    if release:
        release_inherited_memory()
    q.put(anon_mb())
    ready.wait()
    q.put(anon_mb())
xs = [torch.ones(16 * 2**20) for _ in range(8)]  # 512 MB in the heap, then freed: kept for reuse
del xs
ctx = mp.get_context("fork")
ready, q = ctx.Event(), ctx.Queue()
p = ctx.Process(target=worker, args=(sys.argv[1] == "1", ready, q))
p.start()
q.get()
for _ in range(2):  # the parent's next steps rewrite its freed blocks
    ys = [torch.empty(16 * 2**20).fill_(2.0) for _ in range(8)]
    del ys
ready.set()
print(q.get())
p.join()
"""


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_a_forked_worker_gives_back_the_parents_freed_heap():
    # Without the release the worker keeps every page of the parent's 512 MB of freed blocks mapped:
    # shared at first, its own copy as soon as the parent writes the page again. With it, the worker
    # maps only the memory the interpreter and torch themselves hold (about 100-200 MB).
    def worker_anon_mb(release):
        env = {k: v for k, v in os.environ.items() if k != "MVFAN_MALLOC"}
        out = subprocess.run([sys.executable, "-c", FORKED, release], capture_output=True, text=True, env=env, check=True)
        return int(out.stdout)

    kept, released = worker_anon_mb("0"), worker_anon_mb("1")
    assert kept >= 512
    assert released <= kept - 400


def test_mvfans_loaders_release_in_their_workers():
    import inspect

    from mvfan.engine.inference import _batches
    from mvfan.engine.runtime import init_loader_worker

    assert _batches(list(range(4)), [0, 1, 2, 3], 2, num_workers=1).worker_init_fn is init_loader_worker
    assert "release_inherited_memory(worker_id)" in inspect.getsource(init_loader_worker)
    assert _batches(list(range(4)), [0, 1, 2, 3], 2, num_workers=0).worker_init_fn is None
