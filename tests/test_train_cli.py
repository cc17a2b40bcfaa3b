"""Training end to end through the command line: train, evaluate --checkpoint, predict, visualize, resume."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch

from mvfan.cli import main
from mvfan.config import load_config
from mvfan.engine.checkpoint import load_checkpoint
from mvfan.engine.logging import read_metrics
from mvfan.sim import write_dataset

from support.engine_helpers import PROJECT, TINY, mvfan_cmd, run_mvfan, set_args


@pytest.fixture(scope="module")
def vod_sim(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sim_vod_train")
    write_dataset("vod", root, 24, seed=1, progress=False, val_fraction=0.25)  # 18 train, 6 val frames
    return root


def _val_ids(root: Path):
    return (root / "ImageSets" / "val.txt").read_text().split()


def test_train_then_evaluate_predict_and_visualize_through_the_cli(vod_sim, tmp_path, capsys):
    run = tmp_path / "run"
    # Validation scores with the protocol of train.eval_protocol (here vod-tudelft 1.0.3's).
    args = ["train", "--config", "vod_mvfan", "--data-root", str(vod_sim), "--out", str(run),
            *set_args(TINY + ["train.eval_protocol=vod-devkit-1.0.3"]), "--epochs", "2", "--no-progress"]
    assert main(args) == 0  # 18 // 4 = 4 steps an epoch
    captured = capsys.readouterr()
    out = captured.out
    assert "Entire annotated area" in out and f"{run}: 8 of 8 steps" in out
    # The machine, the precision auto chose and the kernel plan: printed once, in runtime.json and the checkpoints.
    assert captured.err.count("mvfan train: precision ") == 1 and "kernels: " in captured.err
    runtime = json.loads((run / "runtime.json").read_text())
    assert runtime["precision"] in ("fp32", "bf16") and runtime["precision_reason"].startswith("auto: ")
    assert set(runtime["kernels"]["parts"]) == {"views", "backbone"} and len(runtime["sessions"]) == 1
    assert runtime["sessions"][0]["machine"]["name"] and runtime["sessions"][0]["started_at_step"] == 0

    records = read_metrics(run / "metrics.jsonl")
    train = [r for r in records if r["kind"] == "train"]
    assert [r["step"] for r in train] == list(range(1, 9))
    assert all(set(r["loss"]) == {"total", "cls", "loc", "dir", "dir_cls", "ax"} and r["loss"]["total"] > 0 for r in train)
    assert train[0]["lr"] < train[2]["lr"] and train[-1]["lr"] < train[2]["lr"]  # one cycle: warm up, then anneal
    val = [r for r in records if r["kind"] == "val"]
    assert len(val) == 1 and val[0]["step"] == 8 and val[0]["headline"] == "entire_area.mAP.3d.r11"
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    stored = load_config(run / "config.yaml")
    assert stored.data.root == str(vod_sim.resolve()) and stored.model == load_config("vod_mvfan", TINY).model
    assert stored.train.eval_protocol == "vod-devkit-1.0.3"
    last = run / "checkpoints" / "last.pt"
    state = load_checkpoint(last)
    assert state["step"] == 8 and state["epoch"] == 2 and state["optimizer"] is not None
    assert state["runtime"]["precision"] == runtime["precision"] and state["runtime"]["kernels"] == runtime["kernels"]
    assert load_checkpoint(run / "checkpoints" / "best.pt")["best"]["step"] == 8
    # A second `train` into the same folder is refused rather than overwriting the run.
    assert main(args) == 2
    assert "holds a run already" in capsys.readouterr().err

    in_memory = tmp_path / "in_memory.json"
    assert main(["evaluate", "--checkpoint", str(last), "--json", str(in_memory), "--no-progress"]) == 0
    pred = tmp_path / "pred"
    assert main(["predict", "--checkpoint", str(last), "--out", str(pred), "--no-progress"]) == 0
    assert sorted(p.stem for p in pred.iterdir()) == sorted(_val_ids(vod_sim))
    from_files = tmp_path / "from_files.json"
    assert main(["evaluate", "--dataset", "vod", "--data-root", str(vod_sim), "--pred-dir", str(pred), "--json", str(from_files)]) == 0
    a, b = json.loads(in_memory.read_text()), json.loads(from_files.read_text())
    assert a == b and a["protocol"] == "vod"  # the files hold exactly what in-memory evaluation scores
    package = tmp_path / "package.json"
    assert main(["evaluate", "--checkpoint", str(last), "--vod-devkit-1.0.3", "--json", str(package), "--no-progress"]) == 0
    c = json.loads(package.read_text())
    assert c == json.loads((run / "eval" / "step_000008.json").read_text())  # what training's validation saw
    assert c["protocol"] == "vod-devkit-1.0.3" and val[0]["value"] == c["entire_area"]["mAP"]["3d"]["r11"]

    # The highest threshold: every frame still gets its file, empty unless a score reaches 1.0 (a
    # float32 sigmoid does above a logit of about 17, which a few training steps in bf16 can give).
    empty = tmp_path / "empty"
    assert main(["predict", "--checkpoint", str(last), "--out", str(empty), "--score-threshold", "1.0", "--no-progress"]) == 0
    files = sorted(empty.iterdir())
    assert sorted(p.stem for p in files) == sorted(_val_ids(vod_sim))
    assert all(float(line.split()[-1]) >= 1.0 for p in files for line in p.read_text().splitlines())
    assert main(["predict", "--checkpoint", str(last), "--out", str(empty), "--no-progress"]) == 2  # would mix two runs
    assert "use an empty folder or --overwrite" in capsys.readouterr().err

    figs = tmp_path / "figs"
    assert main(["visualize", "--checkpoint", str(last), "--out", str(figs), "--num-frames", "2", "--no-progress"]) == 0
    pngs = sorted(figs.glob("*.png"))
    assert len(pngs) == 2 and all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["train", "--config", "vod", "--out", str(tmp_path / "r"), "--data-root", str(tmp_path)]) == 2
    assert "no model section" in capsys.readouterr().err
    assert main(["train", "--resume", str(tmp_path), "--epochs", "3"]) == 2
    assert "--epochs cannot be combined with it" in capsys.readouterr().err
    assert main(["train", "--resume", str(tmp_path)]) == 2
    assert "no checkpoints/last.pt there" in capsys.readouterr().err
    assert main(["evaluate", "--checkpoint", str(tmp_path / "x.pt")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    assert main(["evaluate", "--data-root", str(tmp_path)]) == 2
    assert "exactly one of --pred-dir" in capsys.readouterr().err


def _wait_for_step(run: Path, step: int, proc: subprocess.Popen, timeout: float = 240.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        records = read_metrics(run / "metrics.jsonl")
        if any(r.get("step", 0) >= step for r in records):
            return
        if proc.poll() is not None:
            raise AssertionError(f"training ended (exit {proc.returncode}) before step {step}: {proc.stderr.read()}")
        time.sleep(0.01)
    raise AssertionError(f"no step {step} within {timeout} s")


def _params(run: Path):
    state = load_checkpoint(run / "checkpoints" / "last.pt")
    return state, state["model"]


def test_killed_and_interrupted_runs_resume_to_the_uninterrupted_parameters(vod_sim, tmp_path):
    common = ["--config", "vod_mvfan", "--data-root", str(vod_sim), *set_args(TINY + ["train.checkpoint_every_steps=3"]),
              "--epochs", "4", "--no-val", "--no-progress"]  # 16 steps
    reference = tmp_path / "reference"
    run_mvfan("train", *common, "--out", str(reference))
    ref_state, ref_model = _params(reference)
    assert ref_state["step"] == 16

    for how, runs in (("kill", "killed"), ("interrupt", "interrupted")):
        run = tmp_path / runs
        proc = subprocess.Popen(mvfan_cmd("train", *common, "--out", str(run)), cwd=PROJECT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        _wait_for_step(run, 7, proc)
        if how == "kill":
            proc.kill()  # SIGKILL: no chance to save anything
            proc.wait()
            assert proc.returncode == -signal.SIGKILL
        else:
            proc.send_signal(signal.SIGINT)  # Ctrl-C: stop at the step boundary and save
            stdout, _ = proc.communicate(timeout=120)
            assert proc.returncode == 130 and "`mvfan train --resume" in stdout
            assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] < 16
        run_mvfan("train", "--resume", str(run), "--no-progress")
        state, model = _params(run)
        assert state["step"] == 16
        # The resumed process kept the precision and kernel plan the run started with.
        runtime = json.loads((run / "runtime.json").read_text())
        assert len(runtime["sessions"]) == 2 and runtime["kernels"]["source"] == "kept from the run's start"
        assert runtime["kernels"]["parts"] == ref_state["runtime"]["kernels"]["parts"]
        assert runtime["precision"] == ref_state["runtime"]["precision"]
        for key, value in ref_model.items():
            assert torch.equal(value, model[key]), (how, key)
        ref_opt, opt = ref_state["optimizer"]["state"], state["optimizer"]["state"]
        assert all(torch.equal(ref_opt[i]["exp_avg"], opt[i]["exp_avg"]) for i in ref_opt)
        losses = lambda r: [(x["step"], x["loss"]["total"]) for x in read_metrics(r / "metrics.jsonl")  # noqa: E731
                            if x["kind"] == "train"]
        assert losses(run) == losses(reference)


def test_loader_workers_change_nothing_the_run_computes(vod_sim, tmp_path):
    # Forked DataLoader workers (training and validation) release the heap they inherit
    # (mvfan.engine.memory.release_inherited_memory); the batches, and so the run, stay the same.
    runs = {}
    for workers in (0, 1):
        run = tmp_path / f"workers_{workers}"
        run_mvfan("train", "--config", "vod_mvfan", "--data-root", str(vod_sim), "--out", str(run),
                  *set_args(TINY + [f"train.num_workers={workers}"]), "--epochs", "1", "--no-progress")
        runs[workers] = (_params(run)[1], [(r["kind"], r["step"], r.get("loss"), r.get("value")) for r in read_metrics(run / "metrics.jsonl")])
    (ref_model, ref_log), (model, log) = runs[0], runs[1]
    assert log == ref_log and any(kind == "val" for kind, *_ in log)
    assert all(torch.equal(value, model[key]) for key, value in ref_model.items())


def test_demo_runs_end_to_end_at_a_small_size(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--frames", "24", "--max-steps", "3", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "Entire annotated area" in printed and "entire-area 3D mAP" in printed
    report = (out / "report.md").read_text()
    assert "## Evaluation" in report and "Entire annotated area" in report
    figures = sorted((out / "figures").glob("*.png"))
    assert figures and all(f"figures/{p.name}" in report for p in figures)
    assert json.loads((out / "results.json").read_text())["entire_area"]["mAP"]["3d"]["r11"] >= 0.0
    val_ids = _val_ids(out / "data")
    assert sorted(p.stem for p in (out / "detections").iterdir()) == sorted(val_ids)
    assert load_checkpoint(out / "run" / "checkpoints" / "last.pt")["step"] == 3


def test_a_crash_during_validation_loses_no_training_and_resume_repeats_it(vod_sim, tmp_path, monkeypatch, capsys):
    import mvfan.engine.validation as validation

    common = ["--config", "vod_mvfan", "--data-root", str(vod_sim), *set_args(TINY + ["train.eval_every_epochs=1"]),
              "--epochs", "2", "--no-progress"]  # 4 steps an epoch; validations after steps 4 and 8
    reference, run = tmp_path / "reference", tmp_path / "crashed"
    assert main(["train", *common, "--out", str(reference)]) == 0
    real = validation.evaluate_detections

    def crash(*args, **kwargs):
        raise RuntimeError("the disk caught fire")

    monkeypatch.setattr(validation, "evaluate_detections", crash)
    with pytest.raises(RuntimeError, match="caught fire"):
        main(["train", *common, "--out", str(run)])
    state = load_checkpoint(run / "checkpoints" / "last.pt")
    assert state["step"] == 4 and state["pending_validation"]  # the epoch's training is saved
    monkeypatch.setattr(validation, "evaluate_detections", real)
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    capsys.readouterr()
    vals = lambda r: [x["step"] for x in read_metrics(r / "metrics.jsonl") if x["kind"] == "val"]  # noqa: E731
    assert vals(run) == vals(reference) == [4, 8]
    assert sorted(p.name for p in (run / "eval").iterdir()) == ["step_000004.json", "step_000008.json"]
    final, ref = load_checkpoint(run / "checkpoints" / "last.pt"), load_checkpoint(reference / "checkpoints" / "last.pt")
    assert final["step"] == 8 and not final["pending_validation"]
    for key, value in ref["model"].items():
        if value.is_floating_point():  # same process, so no MKL reproducibility mode: equal up to rounding
            assert torch.allclose(value, final["model"][key], atol=1e-5), key


def test_a_run_resumed_twice_names_its_precision_once():
    from types import SimpleNamespace

    import torch

    from mvfan.engine.trainer import Trainer

    fake = SimpleNamespace(device=torch.device("cpu"), ctx=SimpleNamespace(is_main=False))
    first = {"runtime": {"precision": "fp32", "precision_reason": "set explicitly", "device_type": "cpu"}}
    precision, reason = Trainer._precision(fake, first)
    assert (precision, reason) == ("fp32", "set explicitly when the run started")
    again = {"runtime": {"precision": "fp32", "precision_reason": reason, "device_type": "cpu"}}
    assert Trainer._precision(fake, again) == ("fp32", "set explicitly when the run started")
