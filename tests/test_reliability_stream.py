"""`mvfan predict` over a stream of 1,000 frames keeps its memory, open files and threads flat after the warm-up.

The short version of benchmarks/predict_stream.py (whose 10,000-frame figures are in docs/reliability.md):
the tiny MVFAN on 1,000 simulated frames, in a process of its own, with mvfan's heap setting
(mvfan/engine/memory.py: freed blocks kept). oneDNN and ideep cache a kernel for every input shape
they meet, up to 1,024 each; points per frame vary, so with those capacities the caches fill over
the first ~1,000 frames (a bounded growth, docs/reliability.md). Here they hold 64 each, so that
they are full after the warm-up and what grows after it would be a leak: a frame's points
(about 9 KB) or detections kept per frame would add 7 MB or more over the 800 frames measured.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from support.engine_helpers import PROJECT

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


def test_predict_over_a_long_stream_keeps_memory_files_and_threads_flat(tmp_path):
    figures = tmp_path / "stream.json"
    env = {**os.environ, "LRU_CACHE_CAPACITY": "64", "ONEDNN_PRIMITIVE_CACHE_CAPACITY": "64"}
    env.pop("MVFAN_MALLOC", None)
    subprocess.run([sys.executable, str(PROJECT / "benchmarks" / "predict_stream.py"), "--frames", "1000", "--config", "tiny",
                    "--warmup", "200", "--work", str(tmp_path / "work"), "--json", str(figures)], cwd=PROJECT, env=env,
                   check=True, capture_output=True, text=True, timeout=600)
    fig = json.loads(figures.read_text())
    assert fig["frames"] == 1000 and fig["warmup_frames"] == 200
    rss = fig["rss_mb"]
    # Resident memory after 1,000 frames against after 200: within 5 MB (5 KB a frame).
    assert rss["growth_after_warmup"] < 5.0, fig
    assert rss["slope_kb_per_1000_frames"] < 5000, fig
    assert rss["peak"] < rss["after_warmup"] + 10, fig
    for what in ("fds", "threads"):
        assert fig[what]["end"] == fig[what]["after_warmup"] and fig[what]["max"] - fig[what]["min"] <= 1, (what, fig[what])
    assert fig["latency_ms"]["p50"] > 0 and fig["latency_ms"]["p99"] >= fig["latency_ms"]["p50"]
