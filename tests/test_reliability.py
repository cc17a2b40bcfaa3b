"""Numerical faults in training (non-finite losses and gradients) and frames that are empty in every way."""

from __future__ import annotations

import dataclasses

import math
from pathlib import Path
from typing import Dict, Set

import numpy as np
import pytest
import torch

from mvfan.ops.pillar_conv import PillarCanvas

import mvfan.engine.trainer as trainer_module
from mvfan.cli import main
from mvfan.config import load_config
from mvfan.datasets.evaluate import evaluate_detections
from mvfan.engine.checkpoint import load_checkpoint, load_model
from mvfan.engine.distributed import DistContext
from mvfan.engine.inference import predict_dataset
from mvfan.engine.logging import read_metrics
from mvfan.engine.run_state import prepare_run_dir
from mvfan.engine.trainer import RunOptions, Trainer
from mvfan.sim import write_dataset

from support.engine_helpers import TINY, set_args

CPU = DistContext(device=torch.device("cpu"))


@pytest.fixture(scope="module")
def sim_vod(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sim_vod_faults")
    write_dataset("vod", root, 20, seed=4, progress=False, val_fraction=0.2)  # 16 train frames: 4 steps an epoch
    return root


def _state(model: torch.nn.Module) -> Dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _equal(a: Dict[str, torch.Tensor], b: Dict[str, torch.Tensor]) -> bool:
    return all(torch.equal(a[k], b[k]) for k in a)


def _finite(state: Dict[str, torch.Tensor]) -> bool:
    return all(bool(torch.isfinite(v).all()) for v in state.values() if v.is_floating_point())


def _poison(model: torch.nn.Module, step_of, loss_steps: Set[int] = frozenset(), grad_steps: Set[int] = frozenset()) -> None:
    """NaN into the BEV canvas (so NaN BatchNorm statistics and a NaN loss) at ``loss_steps``, and into one
    weight's gradient (the loss stays finite) at ``grad_steps``; ``step_of()`` is the step being computed."""
    def canvas_hook(module, args):
        if module.training and step_of() in loss_steps:
            canvas = args[0]
            if isinstance(canvas, PillarCanvas):  # the canvas kept as its pillars' values
                return (dataclasses.replace(canvas, values=canvas.values * float("nan")), *args[1:])
            return (canvas * float("nan"), *args[1:])
        return None

    model.backbone.register_forward_pre_hook(canvas_hook)
    weight = next(model.head.parameters())
    weight.register_hook(lambda grad: grad * float("nan") if step_of() in grad_steps else grad)


def _trainer(sim_vod: Path, run: Path, *overrides: str) -> Trainer:
    prepare_run_dir(run, overwrite=True)
    cfg = load_config("vod_mvfan", TINY + list(overrides))
    return Trainer(cfg, run, RunOptions(data_root=str(sim_vod), progress=False, validate=False), CPU)


def _record_states(trainer: Trainer) -> Dict[int, Dict[str, torch.Tensor]]:
    states = {0: _state(trainer.model)}
    step = trainer.train_step

    def recorded(batches, **kwargs):
        stats = step(batches, **kwargs)
        states[trainer.step + 1] = _state(trainer.model)
        return stats

    trainer.train_step = recorded
    return states


def test_a_non_finite_loss_or_gradient_skips_the_update_and_changes_nothing(sim_vod, tmp_path, capsys):
    trainer = _trainer(sim_vod, tmp_path / "run", "train.max_steps=6")
    _poison(trainer.model, lambda: trainer.step + 1, loss_steps={2, 3}, grad_steps={5})
    states = _record_states(trainer)
    summary = trainer.run()
    assert summary.steps == 6 and summary.skipped_steps == 3
    # Skipped steps leave parameters and BatchNorm statistics exactly as they were.
    assert _equal(states[1], states[3]) and _equal(states[4], states[5])
    assert not _equal(states[0], states[1]) and not _equal(states[5], states[6])  # the good ones do move them
    assert all(_finite(s) for s in states.values())
    records = [r for r in read_metrics(tmp_path / "run" / "metrics.jsonl") if r["kind"] == "train"]
    assert [r["skipped_steps"] for r in records] == [0, 1, 2, 2, 3, 3]
    assert records[1]["loss"]["total"] is None and records[2]["loss"]["total"] is None  # JSON null, not NaN
    assert math.isfinite(records[4]["loss"]["total"]) and records[4]["grad_norm"] == -1.0
    err = capsys.readouterr().err
    assert "step 2: non-finite loss total nan" in err and "(1 skipped so far, 1 in a row; the run stops at 20)" in err
    assert "step 5: non-finite gradient norm nan" in err
    state = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert state["skipped_steps"] == 3 and state["nonfinite_streak"] == 0


def test_too_many_in_a_row_stop_the_run_with_a_good_resumable_checkpoint(sim_vod, tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    # No attention probe: its training-mode forward passes would count as steps in the hook below.
    args = ["--config", "vod_mvfan", "--data-root", str(sim_vod), *set_args(TINY + ["train.max_nonfinite_steps=3", "train.diagnostics_frames=0"]),
            "--max-steps", "8", "--no-val", "--no-progress"]
    real_build = trainer_module.build_model
    before_bad: Dict[str, Dict[str, torch.Tensor]] = {}

    def poisoned_from(first_bad: int):
        def build(cfg):
            model = real_build(cfg)
            calls = []

            def count(module, args):
                if module.training:
                    calls.append(1)
                    if len(calls) == first_bad and "state" not in before_bad:
                        before_bad["state"] = _state(module)

            model.register_forward_pre_hook(count)
            _poison(model, lambda: len(calls), loss_steps=set(range(first_bad, 100)))
            return model
        return build

    monkeypatch.setattr(trainer_module, "build_model", poisoned_from(3))
    assert main(["train", *args, "--out", str(run)]) == 2
    err = capsys.readouterr().err
    assert "step 5: 3 optimizer steps in a row had a non-finite loss or gradient (train.max_nonfinite_steps = 3)" in err
    assert "holds step 5 with finite parameters (the last update was at step 2)" in err and f"--resume {run}" in err
    model, _, state = load_model(run / "checkpoints" / "last.pt")
    assert state["step"] == 5 and state["skipped_steps"] == 3 and state["nonfinite_streak"] == 3
    assert _equal(before_bad["state"], {k: v for k, v in model.state_dict().items()})  # the last good state

    # Resumed, the count goes on: one more bad step is the fourth in a row.
    monkeypatch.setattr(trainer_module, "build_model", poisoned_from(1))
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2
    assert "step 6: 4 optimizer steps in a row" in capsys.readouterr().err
    # With the fault gone the run finishes, the skipped steps still counted.
    monkeypatch.setattr(trainer_module, "build_model", real_build)
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert "8 of 8 steps" in (out := capsys.readouterr().out) and "; 4 steps skipped (non-finite loss or gradient)" in out
    state = load_checkpoint(run / "checkpoints" / "last.pt")
    assert state["step"] == 8 and state["skipped_steps"] == 4 and state["nonfinite_streak"] == 0


def test_the_gradient_scaler_skips_an_overflow_once_and_lowers_its_scale(sim_vod, tmp_path):
    # fp16 needs CUDA; its GradScaler protocol (scale, unscale_, step, update) is the same on the CPU.
    trainer = _trainer(sim_vod, tmp_path / "run", "train.max_steps=3")
    trainer.scaler = torch.amp.GradScaler("cpu", init_scale=2.0 ** 16)
    _poison(trainer.model, lambda: trainer.step + 1, grad_steps={2})
    states = _record_states(trainer)
    summary = trainer.run()
    assert summary.skipped_steps == 1 and _equal(states[1], states[2]) and not _equal(states[2], states[3])
    assert trainer.scaler.get_scale() == 2.0 ** 15  # backed off once, for the one overflow
    assert load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")["scaler"]["scale"] == 2.0 ** 15


# --------------------------------------------------------------------------- empty frames


@pytest.fixture(scope="module")
def empty_frames(sim_vod, tmp_path_factory) -> Path:
    """A copy of the data with splits of 4 frames each: no points, no boxes, every point outside the range."""
    import shutil

    root = tmp_path_factory.mktemp("empty_frames") / "vod"
    shutil.copytree(sim_vod, root)
    velodyne, labels = root / "training" / "velodyne", root / "training" / "label_2"
    kinds = {"no_points": ["00000", "00001", "00002", "00003"], "no_boxes": ["00004", "00005", "00006", "00007"],
             "outside": ["00008", "00009", "00010", "00011"]}
    for frame in kinds["no_points"]:
        (velodyne / f"{frame}.bin").write_bytes(b"")
    for frame in kinds["no_boxes"]:
        (labels / f"{frame}.txt").write_text("")
    for frame in kinds["outside"]:
        points = np.fromfile(velodyne / f"{frame}.bin", dtype="<f4").reshape(-1, 7)
        points[:, 0] += 40.0  # beyond the 25.6 m range, still in the camera view
        points.tofile(velodyne / f"{frame}.bin")
    for name, ids in kinds.items():
        (root / "ImageSets" / f"{name}.txt").write_text("\n".join(ids) + "\n")
    return root


@pytest.mark.parametrize("config", ["vod_mvfan", "vod_pointpillars"])
@pytest.mark.parametrize("split", ["no_points", "no_boxes", "outside"])
def test_batches_of_empty_frames_train_predict_and_evaluate(empty_frames, tmp_path, config, split):
    run = tmp_path / "run"
    prepare_run_dir(run, overwrite=True)
    cfg = load_config(config, TINY + ["train.max_steps=2", f"data.train_split={split}", f"data.val_split={split}"])
    trainer = Trainer(cfg, run, RunOptions(data_root=str(empty_frames), progress=False), CPU)
    summary = trainer.run()  # two steps on batches made only of such frames, then a validation on them
    assert summary.steps == 2 and summary.skipped_steps == 0 and _finite(_state(trainer.model))
    records = [r for r in read_metrics(run / "metrics.jsonl") if r["kind"] == "train"]
    assert all(math.isfinite(v) for r in records for v in r["loss"].values())
    if split == "no_boxes":
        assert all(r["loss"]["loc"] == 0.0 and r["loss"]["dir"] == 0.0 and r["loss"]["cls"] > 0 for r in records)
    assert summary.final is not None and summary.final.metrics["entire_area"]["mAP"]["3d"]["r11"] == 0.0

    model, _, _ = load_model(run / "checkpoints" / "last.pt")
    dets = predict_dataset(model, trainer.val_ds, batch_size=3, device=torch.device("cpu"))
    assert [d.frame_id for d in dets] == list(trainer.val_ds.frame_ids)
    assert all(bool(torch.isfinite(d.boxes.tensor).all()) and bool(torch.isfinite(d.scores).all()) for d in dets)
    result = evaluate_detections(trainer.val_ds, dets)
    assert result.metrics == summary.final.metrics
