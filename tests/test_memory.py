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

