"""`mvfan bench`: the JSON layout, the stage breakdown and the scaling run (a few frames only)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from mvfan.bench import STAGES, _percentile, ratios


def _bench(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mvfan", "bench", *args], capture_output=True, text=True, timeout=600)


def test_bench_json_layout_and_ratio():
    proc = _bench("--inputs", "vod_1scan", "--models", "pointpillars,mvfan", "--precisions", "bf16",
                  "--frames", "2", "--warmup", "1", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert list(out) == ["machine", "vod_1scan"] and set(out["vod_1scan"]) == {"pointpillars", "mvfan"}
    machine = out["machine"]
    assert machine["name"] and machine["isa"] and machine["kernels"] and isinstance(machine["native_bf16"], bool)
    assert machine["threads"] >= 1 and machine["torch"]
    for model, per in out["vod_1scan"].items():
        fig = per["bf16"]
        assert 0 < fig["median_ms"] <= fig["p90_ms"] and fig["peak_mem_mb"] > 100 and fig["frames"] == 2
        assert fig["precision_reason"] == "set explicitly" and "backbone" in fig["kernels"]
        assert set(fig["stages_ms"]) <= set(STAGES) and {"preprocess", "bev_view", "bev_backbone", "head", "decode"} <= set(fig["stages_ms"])
        # The stages add up to the end-to-end time of a frame (medians of each, so only roughly).
        assert 0.5 * fig["median_ms"] < sum(fig["stages_ms"].values()) < 1.5 * fig["p90_ms"]
    assert {"cyl_view", "positional_map", "radar_backbone"} <= set(out["vod_1scan"]["mvfan"]["bf16"]["stages_ms"])
    assert "cyl_view" not in out["vod_1scan"]["pointpillars"]["bf16"]["stages_ms"]
    r = ratios(out)["vod_1scan"]["bf16"]
    assert r == out["vod_1scan"]["mvfan"]["bf16"]["median_ms"] / out["vod_1scan"]["pointpillars"]["bf16"]["median_ms"]


def test_bench_scaling_runs_a_fixed_point_count(tmp_path):
    # Points drawn from the frames of an Astyx release: here a simulated one.
    subprocess.run([sys.executable, "-m", "mvfan", "simulate", "--format", "astyx", "--out", str(tmp_path / "astyx"), "--frames", "8",
                    "--no-progress"], check=True, capture_output=True, timeout=600)
    proc = _bench("--scaling", "--points", "300", "--models", "mvfan", "--precisions", "bf16", "--frames", "1", "--warmup", "0", "--json",
                  "--astyx-root", str(tmp_path / "astyx"))
    assert proc.returncode == 0, proc.stderr
    fig = json.loads(proc.stdout)["scaling"]["300"]["mvfan"]["bf16"]
    assert fig["points_mean"] == 300 and fig["median_ms"] > 0


def test_bench_names_both_ways_to_give_the_astyx_release(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "MVFAN_ASTYX_ROOT"}
    for args in (["--inputs", "astyx"], ["--scaling"]):
        proc = subprocess.run([sys.executable, "-m", "mvfan", "bench", *args], capture_output=True, text=True, timeout=600, env=env)
        assert proc.returncode == 2 and "--astyx-root DIR" in proc.stderr and "MVFAN_ASTYX_ROOT" in proc.stderr, proc.stderr
    env["MVFAN_ASTYX_ROOT"] = str(tmp_path)
    proc = subprocess.run([sys.executable, "-m", "mvfan", "bench", "--inputs", "astyx"], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 2 and f"MVFAN_ASTYX_ROOT={tmp_path}: no Astyx release there" in proc.stderr, proc.stderr


def test_bench_refuses_unknown_names():
    proc = _bench("--inputs", "kitti", "--json")
    assert proc.returncode == 2 and "--inputs" in proc.stderr and "vod_1scan" in proc.stderr
    proc = _bench("--scaling", "--points", "10,abc")
    assert proc.returncode == 2 and "--points" in proc.stderr


def test_percentile_interpolates_like_numpy():
    import numpy as np

    values = sorted([5.0, 1.0, 3.0, 10.0, 7.0])
    assert abs(_percentile(values, 0.9) - float(np.percentile(values, 90))) < 1e-12
    assert _percentile([4.0], 0.9) == 4.0


def test_bench_auto_precision_follows_the_machine_and_is_named(tmp_path):
    # Under oneDNN's AVX2 limit (what an AVX2-only CPU runs) bf16 is emulated: auto must pick fp32.
    env = dict(os.environ, ATEN_CPU_CAPABILITY="avx2", ONEDNN_MAX_CPU_ISA="AVX2", MKL_ENABLE_INSTRUCTIONS="AVX2",
               MVFAN_CACHE_DIR=str(tmp_path))
    proc = subprocess.run([sys.executable, "-m", "mvfan", "bench", "--inputs", "vod_1scan", "--models", "pointpillars",
                           "--frames", "3", "--warmup", "0", "--json"], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert list(out["vod_1scan"]["pointpillars"]) == ["fp32"]
    assert out["vod_1scan"]["pointpillars"]["fp32"]["precision_reason"] == "auto: no native bf16 on this CPU"
    assert out["machine"]["native_bf16"] is False and "ONEDNN_MAX_CPU_ISA=AVX2" in out["machine"]["kernels"]
    assert "precision fp32 (auto: no native bf16 on this CPU)" in proc.stderr
    # The table says the same.
    proc = subprocess.run([sys.executable, "-m", "mvfan", "bench", "--inputs", "vod_1scan", "--models", "pointpillars",
                           "--frames", "1", "--warmup", "0", "--no-progress"], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr
    assert "machine: " in proc.stdout and "no native bf16" in proc.stdout and "fp32" in proc.stdout


def test_bench_alternates_backends_and_names_each():
    import pytest

    for module in ("onnxruntime", "openvino", "nncf"):
        pytest.importorskip(module, reason="the deployment extra is not installed: pip install 'mvfan[deploy]'")
    proc = _bench("--inputs", "vod_1scan", "--models", "pointpillars", "--backends", "torch,onnxruntime,openvino",
                  "--precisions", "fp32,int8", "--frames", "2", "--warmup", "1", "--threads", "1", "--json")
    assert proc.returncode == 0, proc.stderr
    figs = json.loads(proc.stdout)["vod_1scan"]["pointpillars"]
    assert list(figs) == ["fp32", "onnxruntime-fp32", "openvino-fp32", "openvino-int8"]
    assert figs["fp32"]["backend"].startswith("torch ") and figs["fp32"]["backend"].endswith("(fp32)")
    assert figs["onnxruntime-fp32"]["backend"].startswith("onnxruntime ") and figs["onnxruntime-fp32"]["backend"].endswith("(fp32)")
    assert figs["openvino-int8"]["backend"].startswith("openvino ") and "(int8, other layers" in figs["openvino-int8"]["backend"]
    for name in ("onnxruntime-fp32", "openvino-fp32", "openvino-int8"):
        fig = figs[name]
        assert {"preprocess", "plan", "network", "decode"} <= set(fig["stages_ms"]) and fig["frames"] == 2
        assert 0 < fig["median_ms"] <= fig["p90_ms"]
        assert 0.5 * fig["median_ms"] < sum(fig["stages_ms"].values()) < 1.5 * fig["p90_ms"]
    assert "bev_backbone" in figs["fp32"]["stages_ms"]


def test_bench_says_which_precisions_a_backend_runs():
    proc = _bench("--inputs", "vod_1scan", "--backends", "onnxruntime", "--precisions", "bf16")
    assert proc.returncode == 2 and "--backends onnxruntime runs fp32, none of --precisions bf16" in proc.stderr, proc.stderr
    proc = _bench("--inputs", "vod_1scan", "--backends", "tensorrt")
    assert proc.returncode == 2 and "--backends" in proc.stderr and "openvino" in proc.stderr, proc.stderr
