"""mvfan.engine.kernels, machine and precision: plans chosen, cached, applied and kept; auto
precision by the machine (AVX2-only CPUs emulated with the instruction-set variables)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

import mvfan.engine.kernels as kernels
from mvfan.config import load_config
from mvfan.engine.kernels import KernelPlan, PartPlan, apply_plan, choose_plan
from mvfan.engine.machine import describe
from mvfan.engine.precision import resolve_precision
from mvfan.errors import MvfanError
from mvfan.model import build_model
from mvfan.ops.conv import Conv2d, ConvTranspose2d
from mvfan.structures import GridSpec

CPU = torch.device("cpu")
AVX2 = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_ENABLE_INSTRUCTIONS": "AVX2"}


def _model(width: int = 16, **overrides):
    sets = [f"model.pfn_channels={width}", f"model.view_channels={width}", f"model.pm_channels={width}",
            "model.backbone_layer_nums=[1,1,1]", f"model.backbone_filters=[{width},{width},{width}]",
            f"model.backbone_upsample_filters=[{width},{width},{width}]", "data.point_range_m=[0,-6.4,-3,12.8,6.4,2]",
            "grid.cylinder_range=[0,0,-3,14.4,pi,2]", "grid.cylinder_cell=[14.4,pi/64,0.25]"]
    sets += [f"{k}={v}" for k, v in overrides.items()]
    return build_model(load_config("vod_mvfan", sets)).train()


def test_fixed_settings_and_the_narrow_rule(tmp_path, monkeypatch):
    monkeypatch.setenv("MVFAN_CACHE_DIR", str(tmp_path))
    wide, narrow = _model(16), _model(8)
    plan = choose_plan(wide, CPU, "fp32", "gemm")
    assert plan.source == "set" and set(plan.parts) == {"views", "backbone"}
    assert all(p == PartPlan(True, "gemm") for p in plan.parts.values())
    assert choose_plan(wide, CPU, "fp32", "contiguous").parts["backbone"] == PartPlan(False, "native")
    # Networks narrower than 16 channels keep the default layout on the CPU (oneDNN's narrow channels_last bug).
    assert choose_plan(narrow, CPU, "fp32", "native").parts["views"] == PartPlan(False, "native")
    with pytest.raises(MvfanError, match="train.kernels"):
        choose_plan(wide, CPU, "fp32", "fastest")
    assert not (tmp_path / "kernels.json").exists()  # explicit settings measure nothing


def test_auto_picks_the_fastest_measured_candidate_and_caches_it(tmp_path, monkeypatch):
    monkeypatch.setenv("MVFAN_CACHE_DIR", str(tmp_path))
    calls = []

    def fake_measure(model, part, candidates, precision, device, training, cap, rounds):
        calls.append(part)
        times = {"channels_last": 30.0, "channels_last+gemm": 10.0, "contiguous": 20.0}
        return {k: times[k] for k in candidates if k != "contiguous"}, {k: times[k] for k in candidates}

    monkeypatch.setattr(kernels, "_measure", fake_measure)
    model = _model(16)
    lines = []
    plan = choose_plan(model, CPU, "fp32", "auto", log=lines.append)
    assert plan.source == "measured" and plan.parts["views"] == PartPlan(True, "gemm") == plan.parts["backbone"]
    assert sorted(calls) == ["backbone", "views"] and len(lines) == 2
    assert plan.timings_ms["views"]["channels_last+gemm"] == 10.0 and "warm-up" in plan.timings_ms["views"]["contiguous"]
    cache = json.loads((tmp_path / "kernels.json").read_text())
    assert sorted(r["choice"] for r in cache.values()) == ["channels_last+gemm"] * 2
    again = choose_plan(_model(16), CPU, "fp32", "auto")
    assert again.source == "cached" and again.parts == plan.parts and len(calls) == 2
    # Another precision, mode or shape is another key: measured again.
    choose_plan(_model(16), CPU, "bf16", "auto")
    assert len(calls) == 4
    inference = choose_plan(_model(16), CPU, "fp32", "auto", training=False)
    assert all(not p.weight_grad == "gemm" for p in inference.parts.values())  # no GEMM candidate without a backward


def test_the_default_layout_of_a_wide_part_needs_a_clear_margin(tmp_path, monkeypatch):
    monkeypatch.setenv("MVFAN_CACHE_DIR", str(tmp_path))
    times = {}
    monkeypatch.setattr(kernels, "_measure", lambda *a: (dict(times), dict(times)))
    times.update({"channels_last": 30.0, "channels_last+gemm": 11.0, "contiguous": 10.0})  # 10% faster: not enough
    assert choose_plan(_model(16), CPU, "fp32", "auto", use_cache=False).parts["backbone"] == PartPlan(True, "gemm")
    times.update({"channels_last+gemm": 13.0})  # 30% faster: taken
    assert choose_plan(_model(16), CPU, "fp32", "auto", use_cache=False).parts["backbone"] == PartPlan(False)
    # A narrow part has only default-layout candidates: the fastest of them.
    times.clear()
    times.update({"contiguous": 10.0, "contiguous+gemm": 9.0})
    assert choose_plan(_model(8), CPU, "fp32", "auto", use_cache=False).parts["backbone"] == PartPlan(False, "gemm")


def test_a_malformed_cache_record_is_measured_again(tmp_path, monkeypatch):
    monkeypatch.setenv("MVFAN_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(kernels, "_measure", lambda *a: ({"channels_last": 1.0, "channels_last+gemm": 2.0}, {"channels_last": 1.0, "channels_last+gemm": 2.0, "contiguous": 9.0}))
    model = _model(16)
    keys = [kernels._cache_key(model, part, "fp32", CPU, True, kernels.PROBE_PIXELS) for part in ("views", "backbone")]
    (tmp_path / "kernels.json").write_text(json.dumps({keys[0]: {"choice": ["channels_last"]}, keys[1]: {"choice": "contiguous", "timings_ms": 3}}))
    plan = choose_plan(model, CPU, "fp32", "auto")
    assert plan.source == "measured" and all(p == PartPlan(True) for p in plan.parts.values())
    (tmp_path / "kernels.json").write_text("[1, 2")  # not JSON at all
    assert choose_plan(model, CPU, "fp32", "auto").source == "measured"


def test_the_probe_canvas_is_coarsened_to_the_cap_for_any_grid():
    grid = GridSpec((0.0, -31.25, -3.0), (62.5, 31.25, 2.0), (0.1, 0.1, 5.0))  # 625 x 625: odd cell counts
    probe = kernels._probe_grid(grid, 100_000)
    assert probe.shape[0] * probe.shape[1] <= 100_000 and probe.shape[2] == grid.shape[2]
    assert all(u >= g for u, g in zip(probe.upper, grid.upper)) and probe.lower == grid.lower  # covers the grid
    assert kernels._probe_grid(grid, 10 ** 6) is grid


def test_the_real_probe_runs_and_its_plan_applies(tmp_path, monkeypatch):
    monkeypatch.setenv("MVFAN_CACHE_DIR", str(tmp_path))
    model = _model(16)
    plan = choose_plan(model, CPU, "fp32", "auto", rounds=1)
    assert plan.source == "measured" and set(plan.timings_ms) == {"views", "backbone"}
    apply_plan(model, KernelPlan({"views": PartPlan(False, "gemm"), "backbone": PartPlan(True, "gemm")}, "set"))
    assert model.backbone.channels_last and model.bev_view.resnet.channels_last is False
    convs = [m for m in model.modules() if isinstance(m, (Conv2d, ConvTranspose2d))]
    assert convs and all(m.weight_grad == "gemm" for m in convs)
    assert next(model.backbone.parameters()).is_contiguous(memory_format=torch.channels_last)


def test_plan_records_round_trip_and_bad_records_are_refused():
    plan = KernelPlan({"views": PartPlan(True, "native"), "backbone": PartPlan(True, "gemm")}, "measured", {"views": {"channels_last": 1.0}})
    again = KernelPlan.from_dict(json.loads(json.dumps(plan.as_dict())))
    assert again == plan
    assert "backbone channels_last + GEMM weight gradients" in plan.describe()
    with pytest.raises(MvfanError, match="kernel plan"):
        KernelPlan.from_dict({"parts": {"views": {"channels_last": True, "weight_grad": "fast"}}})
    with pytest.raises(MvfanError, match="kernel plan"):
        KernelPlan.from_dict({"source": "x"})


def test_explicit_precisions_are_kept_and_bad_ones_refused(monkeypatch, capsys):
    assert resolve_precision("fp32", CPU) == ("fp32", "set explicitly")
    assert resolve_precision("auto", CPU)[0] == ("bf16" if describe(CPU).native_bf16 else "fp32")
    for native, expected in ((True, "bf16"), (False, "fp32")):
        monkeypatch.setattr("mvfan.engine.precision.native_bf16", lambda device, n=native: n)
        assert resolve_precision("auto", CPU) == (expected, f"auto: {'native' if native else 'no native'} bf16 on this CPU")
        capsys.readouterr()
        assert resolve_precision("bf16", CPU) == ("bf16", "set explicitly")
        assert ("warning" in capsys.readouterr().err) is not native  # emulated bf16 is named, once
    with pytest.raises(MvfanError, match="train.precision: expected one of auto, fp32, bf16, fp16"):
        resolve_precision("fp8", CPU, what="train.precision")


def test_auto_precision_is_fp32_where_onednn_is_limited_to_avx2():
    code = ("import torch; from mvfan.engine.precision import resolve_precision; from mvfan.engine.machine import describe;"
            "print(resolve_precision('auto', torch.device('cpu'))); resolve_precision('bf16', torch.device('cpu'));"
            "print(describe(torch.device('cpu')).kernels)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=dict(os.environ, **AVX2), check=True)
    assert "('fp32', 'auto: no native bf16 on this CPU')" in proc.stdout
    assert "AVX2" in proc.stdout and "ONEDNN_MAX_CPU_ISA=AVX2" in proc.stdout
    # Explicit bf16 there costs a one-line warning.
    warnings = [line for line in proc.stderr.splitlines() if "warning" in line]
    assert len(warnings) == 1 and "bf16" in warnings[0] and "slower than fp32" in warnings[0]


def test_machine_description_names_cpu_isa_and_threads():
    info = describe(CPU)
    assert info.name and info.isa and info.kernels and info.threads == torch.get_num_threads()
    assert info.torch == torch.__version__ and info.name in info.line()
    assert set(info.as_dict()) == {"device", "name", "isa", "kernels", "native_bf16", "threads", "torch"}
