"""Engine parts: the batch sampler, checkpoints (atomic, safe loading), the run folder, metrics logs."""

from __future__ import annotations

import json
import os
import pickle
import random
from pathlib import Path

import numpy as np
import pytest
import torch

from mvfan.config import config_to_dict, load_config
from mvfan.engine import checkpoint as ckpt
from mvfan.engine.logging import MetricsLogger, read_metrics
from mvfan.engine.precision import check_precision
from mvfan.engine.sampler import TrainBatchSampler
from mvfan.engine.run_state import prepare_run_dir
from mvfan.errors import MvfanError
from mvfan.eval.protocol import metric_at

from support.engine_helpers import TINY


# --------------------------------------------------------------------------- sampler


def test_ranks_together_see_the_single_process_micro_batches():
    single = list(TrainBatchSampler(22, 8, 2, seed=3, epoch=1))
    assert len(single) == 2 * 4  # 22 // 8 steps, 4 micro-batches of 2 each; the partial batch is dropped
    per_rank = [list(TrainBatchSampler(22, 8, 2, seed=3, epoch=1, rank=r, world_size=4)) for r in range(4)]
    for step in range(2):
        assert [per_rank[r][step] for r in range(4)] == single[step * 4 : (step + 1) * 4]
    flat = [i for mb in single for i in mb]
    assert len(set(flat)) == 16 and all(0 <= i < 22 for i in flat)


def test_sampler_epochs_differ_and_resume_skips_exactly():
    a = list(TrainBatchSampler(40, 4, 4, seed=0, epoch=0))
    b = list(TrainBatchSampler(40, 4, 4, seed=0, epoch=1))
    assert a != b and sorted(sum(a, [])) == sorted(sum(b, [])) == list(range(40))
    assert list(TrainBatchSampler(40, 4, 4, seed=0, epoch=0, start_step=7)) == a[7:]
    assert len(TrainBatchSampler(40, 4, 2, seed=0, epoch=0, start_step=7)) == 6


def test_sampler_refuses_batches_that_do_not_split():
    with pytest.raises(MvfanError, match="multiple of the number of processes 3"):
        TrainBatchSampler(40, 8, 1, seed=0, epoch=0, world_size=3)
    with pytest.raises(MvfanError, match="micro_batch_size 3 must divide the per-process batch 4"):
        TrainBatchSampler(40, 8, 3, seed=0, epoch=0, world_size=2)


# --------------------------------------------------------------------------- checkpoints


def _state():
    return {"config": {"a": 1}, "model": {"w": torch.arange(4.0)}, "step": 3}


def test_checkpoint_round_trip_with_rng_states(tmp_path):
    torch.manual_seed(5)
    np.random.seed(5)
    random.seed(5)
    rng = ckpt.capture_rng()
    expected = (torch.rand(3), np.random.rand(3), random.random())
    path = ckpt.save_checkpoint(tmp_path / "c.pt", {**_state(), "rng": rng})
    state = ckpt.load_checkpoint(path)
    assert state["format"] == "mvfan-checkpoint" and state["step"] == 3
    assert torch.equal(state["model"]["w"], torch.arange(4.0))
    torch.rand(10), np.random.rand(10), random.random()
    ckpt.restore_rng(state["rng"])
    assert torch.equal(torch.rand(3), expected[0]) and np.array_equal(np.random.rand(3), expected[1])
    assert random.random() == expected[2]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file left


def test_a_failed_save_leaves_the_previous_checkpoint_usable(tmp_path, monkeypatch):
    path = ckpt.save_checkpoint(tmp_path / "last.pt", _state())
    before = path.read_bytes()
    real_save = torch.save

    def torn_save(obj, fh, *args, **kwargs):  # writes half a file, then the process "dies"
        real_save(obj, fh, *args, **kwargs)
        fh.truncate(fh.tell() // 2)
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", torn_save)
    with pytest.raises(KeyboardInterrupt):
        ckpt.save_checkpoint(path, {**_state(), "step": 4})
    monkeypatch.setattr(torch, "save", real_save)
    assert path.read_bytes() == before
    assert ckpt.load_checkpoint(path)["step"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]


class _RunsCode:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_a_checkpoint_with_pickled_code_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    torch.save({"format": "mvfan-checkpoint", "version": 1, "config": {}, "model": {}, "payload": _RunsCode(marker)}, path)
    with pytest.raises(ckpt.CheckpointError, match="refused: the file holds pickled objects other than tensors"):
        ckpt.load_checkpoint(path)
    assert not marker.exists()
    # A plain pickle (not a torch zip file) with code in it is refused as well.
    path.write_bytes(pickle.dumps(_RunsCode(marker)))
    with pytest.raises(ckpt.CheckpointError, match="evil.pt"):
        ckpt.load_checkpoint(path)
    assert not marker.exists()


def test_unreadable_or_foreign_checkpoints_name_the_file(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match="checkpoint not found"):
        ckpt.load_checkpoint(tmp_path / "none.pt")
    with pytest.raises(ckpt.CheckpointError, match="is a folder"):
        ckpt.load_checkpoint(tmp_path)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ckpt.CheckpointError, match="garbage.pt: not a readable checkpoint .*Unsupported operand"):
        ckpt.load_checkpoint(garbage)
    good = ckpt.save_checkpoint(tmp_path / "good.pt", _state())
    torn = tmp_path / "torn.pt"
    torn.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ckpt.CheckpointError, match="torn.pt: not a readable checkpoint"):
        ckpt.load_checkpoint(torn)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(ckpt.CheckpointError, match="not an mvfan checkpoint"):
        ckpt.load_checkpoint(foreign)


def test_load_model_rebuilds_the_model_from_the_checkpoint_alone(tmp_path):
    from mvfan.model import build_model

    cfg = load_config("vod_mvfan", TINY)
    torch.manual_seed(0)
    model = build_model(cfg)
    path = ckpt.save_checkpoint(tmp_path / "m.pt", {"config": config_to_dict(cfg), "model": ckpt.model_state(model)})
    rebuilt, cfg2, _ = ckpt.load_model(path)
    assert cfg2 == cfg and not rebuilt.training
    for (k, a), (_, b) in zip(model.state_dict().items(), rebuilt.state_dict().items()):
        assert torch.equal(a, b), k
    wrong = dict(ckpt.model_state(model))
    wrong.pop(next(iter(wrong)))
    bad = ckpt.save_checkpoint(tmp_path / "bad.pt", {"config": config_to_dict(cfg), "model": wrong})
    with pytest.raises(ckpt.CheckpointError, match="do not fit the model of its stored config"):
        ckpt.load_model(bad)


def test_export_keeps_the_weights_and_config_only(tmp_path):
    from mvfan.cli import main
    from mvfan.model import build_model

    cfg = load_config("vod_pointpillars", TINY)
    torch.manual_seed(0)
    model = build_model(cfg)
    full = {"config": config_to_dict(cfg), "model": ckpt.model_state(model), "step": 7, "epoch": 1,
            "optimizer": {"state": {}, "param_groups": []}, "rng": ckpt.capture_rng(), "metrics": {"x": 1.0}}
    src = ckpt.save_checkpoint(tmp_path / "last.pt", full)
    assert main(["export", str(src), str(tmp_path / "w.pt")]) == 0
    state = torch.load(tmp_path / "w.pt", weights_only=True)
    assert set(state) == {"format", "version", "mvfan_version", "config", "model"}
    rebuilt, cfg2, _ = ckpt.load_model(tmp_path / "w.pt")
    assert cfg2 == cfg
    for (k, a), (_, b) in zip(model.state_dict().items(), rebuilt.state_dict().items()):
        assert torch.equal(a, b), k
    with pytest.raises(ckpt.CheckpointError, match="exists; pass --overwrite"):
        ckpt.export_weights(src, tmp_path / "w.pt")
    assert main(["export", str(src), str(tmp_path / "w.pt"), "--overwrite"]) == 0
    wrong = dict(full, model={k: v for i, (k, v) in enumerate(full["model"].items()) if i})
    bad = ckpt.save_checkpoint(tmp_path / "bad.pt", wrong)
    with pytest.raises(ckpt.CheckpointError, match="do not fit"):
        ckpt.export_weights(bad, tmp_path / "bad_w.pt")
    assert not (tmp_path / "bad_w.pt").exists()


# --------------------------------------------------------------------------- run folder, logs, precision


def test_run_folder_is_never_overwritten_by_accident(tmp_path):
    run = tmp_path / "run"
    prepare_run_dir(run, overwrite=False)
    ckpt.save_checkpoint(run / "checkpoints" / "last.pt", _state())
    (run / "notes.txt").write_text("mine")
    with pytest.raises(MvfanError, match="holds a run already; `mvfan train --resume"):
        prepare_run_dir(run, overwrite=False)
    prepare_run_dir(run, overwrite=True)
    assert not (run / "checkpoints").exists() and (run / "notes.txt").read_text() == "mine"


def test_metrics_log_drops_records_after_the_resumed_step(tmp_path):
    log = MetricsLogger(tmp_path)
    for step in range(1, 6):
        log.log({"kind": "train", "step": step, "loss": {"total": 1.0 / step}})
    log.close()
    with open(tmp_path / "metrics.jsonl", "a") as fh:
        fh.write('{"kind": "train", "st')  # a line torn by a kill
    log = MetricsLogger(tmp_path, resume_step=3)
    log.log({"kind": "val", "step": 4, "metrics": {"a": {"b": 2.0}}})
    log.close()
    records = read_metrics(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in records] == [1, 2, 3, 4] and records[-1]["kind"] == "val"
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))


def test_precision_choices_are_checked_against_the_device():
    check_precision("bf16", torch.device("cpu"))
    with pytest.raises(MvfanError, match="fp16 needs a CUDA device"):
        check_precision("fp16", torch.device("cpu"))
    with pytest.raises(MvfanError, match="expected fp32, bf16 or fp16"):
        check_precision("fp8", torch.device("cpu"))


def test_metric_paths_name_what_is_there():
    metrics = {"entire_area": {"mAP": {"3d": {"r11": 41.5}}}}
    assert metric_at(metrics, "entire_area.mAP.3d.r11") == 41.5
    with pytest.raises(MvfanError, match="no key 'Car'.*keys there: mAP"):
        metric_at(metrics, "entire_area.Car.3d.r11")
    with pytest.raises(MvfanError, match="'protocol' is not a number \\(it is 'vod'\\)"):
        metric_at({"protocol": "vod", **metrics}, "protocol")


def test_train_config_is_validated():
    with pytest.raises(MvfanError, match="train.micro_batch_size"):
        load_config("vod_mvfan", ["train.micro_batch_size=16"])
    with pytest.raises(MvfanError, match="train.precision"):
        load_config("vod_mvfan", ["train.precision=fp64"])
    with pytest.raises(MvfanError, match="train.eval_protocol: protocol 'astyx-rpfa' does not apply to vod"):
        load_config("vod_mvfan", ["train.eval_protocol=astyx-rpfa"])
    assert load_config("astyx_mvfan", ["train.eval_protocol=astyx-rpfa"]).train.eval_protocol == "astyx-rpfa"
    assert load_config("vod_mvfan").train.eval_protocol == ""  # the dataset's default
    assert load_config("vod_mvfan").train.lr == 0.003 and load_config("astyx_mvfan").train.batch_size == 8
    json.dumps(load_config("demo").train.__dict__)  # plain values only
