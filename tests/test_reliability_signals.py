"""One SIGINT or SIGTERM ends every command: what is resumable is saved, nothing half written looks complete,
the exit status is 130 / 143, and no worker process outlives the command.

Every test runs the real command line in a process group of its own and signals it, from outside
at a moment it waits for (as a user or a scheduler would), or from inside at an exact place
(``MVFAN_TEST_KILL_AT=POINT:N:INT|TERM``, mvfan/reliability.py).
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

import pytest

from mvfan.datasets.vod.detection_files import read_kitti_dir
from mvfan.engine.checkpoint import load_checkpoint
from mvfan.engine.logging import read_metrics
from mvfan.eval.detection_files import INCOMPLETE
from mvfan.reliability import KILL_ENV
from mvfan.sim import write_dataset

from support.engine_helpers import TINY, Launched, run_mvfan, set_args
from support.engine_helpers import tiny_checkpoint as make_tiny_checkpoint

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="process groups read from Linux /proc")

STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sim_signals")
    write_dataset("vod", root, 24, seed=2, progress=False, val_fraction=0.25)  # 18 train (4 steps an epoch), 6 val
    return root


@pytest.fixture(scope="module")
def long_split(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sim_signals_long")
    write_dataset("vod", root, 200, seed=3, progress=False, val_fraction=0.8)  # 160 val frames
    return root


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory, long_split) -> Path:
    return make_tiny_checkpoint(tmp_path_factory.mktemp("ckpt_signals") / "tiny.pt", long_split)


def _train_args(sim: Path, run: Path, *extra: str) -> list:
    """Validation every 5 epochs (the recipe's) unless ``extra`` says otherwise; a checkpoint at each epoch's end."""
    return ["train", "--config", "vod_mvfan", "--data-root", str(sim), "--out", str(run), "--no-progress",
            *set_args(TINY + list(extra))]


def _steps_logged(run: Path) -> int:
    return max((r.get("step", 0) for r in read_metrics(run / "metrics.jsonl")), default=0)


def _one_line(stderr: str, command: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.startswith(f"mvfan {command}: interrupted")]
    assert len(lines) == 1, stderr
    return lines[0]


# --------------------------------------------------------------------------- train and demo


def test_sigterm_from_a_scheduler_stops_training_with_workers_saved_and_no_orphans(sim, tmp_path):
    run = tmp_path / "run"
    cmd = Launched(_train_args(sim, run, "train.num_workers=2") + ["--epochs", "3"], tmp_path, name="train")
    cmd.wait_until(lambda: _steps_logged(run) >= 2, "step 2")
    assert len(cmd.members()) >= 3, "the DataLoader workers are running"  # the trainer and its 2 workers
    sent = time.monotonic()
    cmd.proc.send_signal(signal.SIGTERM)  # to the trainer alone, as `kill PID` does
    assert cmd.wait() == 143, cmd.stderr
    assert time.monotonic() - sent < 60
    cmd.no_orphans_within(10)
    state = load_checkpoint(run / "checkpoints" / "last.pt")
    assert 2 <= state["step"] < 12 and not state["pending_validation"]
    assert f"stopped at step {state['step']} of 12; the checkpoint is saved: `mvfan train --resume {run}`" in cmd.stdout
    done = run_mvfan("train", "--resume", str(run), "--no-progress")
    assert f"{run}: 12 of 12 steps" in done.stdout
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 12


def test_ctrl_c_during_a_validation_ends_it_at_once_and_resume_repeats_it(sim, tmp_path):
    run = tmp_path / "run"
    # The first validation (after step 4) is stopped once its predictions are made, by Ctrl-C to the whole group.
    cmd = Launched(_train_args(sim, run, "train.num_workers=1", "train.eval_every_epochs=1") + ["--epochs", "2"], tmp_path,
                   env={KILL_ENV: "validation:1:INT"}, name="train")
    assert cmd.wait() == 130, cmd.stderr
    cmd.no_orphans_within(10)
    assert (f"stopped by SIGINT during the validation at step 4 of 8; {run / 'checkpoints' / 'last.pt'} holds step 4, saved "
            f"before it: `mvfan train --resume {run}` repeats the validation") in cmd.stdout
    state = load_checkpoint(run / "checkpoints" / "last.pt")
    assert state["step"] == 4 and state["pending_validation"]
    assert not (run / "eval").exists() and not (run / "checkpoints" / "best.pt").exists()  # the validation did not finish
    run_mvfan("train", "--resume", str(run), "--no-progress")
    assert [r["step"] for r in read_metrics(run / "metrics.jsonl") if r["kind"] == "val"] == [4, 8]
    assert sorted(p.name for p in (run / "eval").iterdir()) == ["step_000004.json", "step_000008.json"]


def test_a_signal_in_a_training_step_and_a_second_one_while_saving(sim, tmp_path):
    run = tmp_path / "run"
    # SIGTERM inside step 3: the step finishes, last.pt is written at step 3.
    cmd = Launched(_train_args(sim, run) + ["--epochs", "2"], tmp_path, env={KILL_ENV: "step:3:TERM"}, name="step")
    assert cmd.wait() == 143, cmd.stderr
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 3
    assert "stopped at step 3 of 8; the checkpoint is saved" in cmd.stdout
    # Resumed, a first SIGINT in its first step (4) asks to stop; a second one, while that stop's checkpoint
    # is being written, ends the process at once: the half-written file goes, last.pt keeps step 3.
    cmd = Launched(["train", "--resume", str(run), "--no-progress"], tmp_path,
                   env={KILL_ENV: "step:1:INT,checkpoint:1:INT"}, name="second")
    assert cmd.wait() == 130, cmd.stderr
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 3
    assert not list((run / "checkpoints").glob(".*.tmp-*"))
    assert (f"stopped by a second SIGINT at step 4 of 8; {run / 'checkpoints' / 'last.pt'} holds step 3: "
            f"`mvfan train --resume {run}` continues from there") in cmd.stdout
    run_mvfan("train", "--resume", str(run), "--no-progress")
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 8


def test_a_signal_before_the_first_checkpoint_says_the_same_command_starts_afresh(sim, tmp_path):
    run = tmp_path / "run"
    cmd = Launched(_train_args(sim, run) + ["--epochs", "1"], tmp_path, env={KILL_ENV: "write:1:TERM"}, name="early")
    assert cmd.wait() == 143
    line = _one_line(cmd.stderr, "train")
    assert line == "mvfan train: interrupted by SIGTERM; the run stopped before its first checkpoint: the same command starts it afresh"
    assert not (run / "checkpoints").exists() and not list(run.glob("*.tmp"))


def test_the_demo_ends_on_one_ctrl_c_during_training(tmp_path):
    out = tmp_path / "demo"
    cmd = Launched(["demo", "--out", str(out), "--frames", "24", "--max-steps", "200", "--no-progress"], tmp_path, name="demo")
    cmd.wait_until(lambda: (out / "run" / "runtime.json").is_file(), "the training loop")  # written just before it
    time.sleep(1.0)
    sent = time.monotonic()
    cmd.signal_group(signal.SIGINT)  # Ctrl-C in the terminal: every process of the group gets it
    assert cmd.wait() == 130, cmd.stderr
    assert time.monotonic() - sent < 60
    cmd.no_orphans_within(10)
    step = load_checkpoint(out / "run" / "checkpoints" / "last.pt")["step"]
    assert 1 <= step < 200
    line = _one_line(cmd.stderr, "demo")
    assert line == (f"mvfan demo: interrupted by SIGINT; the demo stopped during training; {out / 'run' / 'checkpoints' / 'last.pt'} "
                    f"holds the training at step {step} of 200: `mvfan train --resume {out / 'run'}` continues it; "
                    f"`mvfan demo --out {out}` starts the demo afresh")
    # It did not go on to predict, evaluate and draw with the half-trained model.
    assert not any((out / name).exists() for name in ("detections", "figures", "results.json", "report.md"))


# --------------------------------------------------------------------------- predict, evaluate, visualize, export


def test_an_interrupted_prediction_folder_is_marked_and_evaluate_refuses_it(tiny_checkpoint, long_split, tmp_path):
    pred = tmp_path / "pred"
    args = ["predict", "--checkpoint", str(tiny_checkpoint), "--out", str(pred), "--batch-size", "4", "--no-progress"]
    cmd = Launched(args, tmp_path, env={KILL_ENV: "batch:3:TERM"}, name="aimed")  # batches 1 and 2 written
    assert cmd.wait() == 143
    assert _one_line(cmd.stderr, "predict") == (
        f"mvfan predict: interrupted by SIGTERM; {pred} holds the 8 of 160 detection files written so far and is marked "
        f"incomplete ({pred / INCOMPLETE}), which `mvfan evaluate` refuses; `mvfan predict ... --out {pred} --overwrite` "
        "writes it again")
    assert len(read_kitti_dir(pred)) == 8 and not list(pred.glob("*.tmp"))  # each file written is whole
    evaluate = ["evaluate", "--dataset", "vod", "--data-root", str(long_split), "--pred-dir", str(pred)]
    refused = run_mvfan(*evaluate, check=False)
    assert refused.returncode == 2 and refused.stderr.strip().splitlines() == [
        f"mvfan evaluate: error: {pred}: the detection files are incomplete ({pred / INCOMPLETE}: incomplete: interrupted by "
        "SIGTERM after 8 of 160 detection files); scoring them would evaluate only the frames written so far: write the "
        "folder again (`mvfan predict ... --overwrite`)"]

    # From outside, at a moment of its own: Ctrl-C once some files are there.
    other = tmp_path / "other"
    cmd = Launched(["predict", "--checkpoint", str(tiny_checkpoint), "--out", str(other), "--batch-size", "1", "--no-progress"],
                   tmp_path, name="outside")
    cmd.wait_until(lambda: len(list(other.glob("*.txt"))) >= 5, "5 detection files")
    cmd.signal_group(signal.SIGINT)
    assert cmd.wait() == 130, cmd.stderr
    assert (other / INCOMPLETE).read_text().startswith("incomplete: interrupted by SIGINT after ")
    assert run_mvfan(*evaluate[:-1], str(other), check=False).returncode == 2

    run_mvfan(*args, "--overwrite")
    assert not (pred / INCOMPLETE).exists() and len(read_kitti_dir(pred)) == 160
    assert "Entire annotated area" in run_mvfan(*evaluate).stdout


def test_evaluate_visualize_and_export_end_on_a_signal_without_a_partial_file(tiny_checkpoint, tmp_path):
    results = tmp_path / "results.json"
    results.write_text('{"earlier": true}\n')
    cmd = Launched(["evaluate", "--checkpoint", str(tiny_checkpoint), "--json", str(results), "--no-progress"], tmp_path,
                   env={KILL_ENV: "batch:2:INT"}, name="evaluate")
    assert cmd.wait() == 130
    assert _one_line(cmd.stderr, "evaluate") == f"mvfan evaluate: interrupted by SIGINT; nothing was written ({results} is as it was)"
    assert json.loads(results.read_text()) == {"earlier": True}

    figures = tmp_path / "figures"
    cmd = Launched(["visualize", "--checkpoint", str(tiny_checkpoint), "--out", str(figures), "--num-frames", "4",
                    "--no-progress"], tmp_path, env={KILL_ENV: "batch:3:TERM"}, name="visualize")
    assert cmd.wait() == 143
    pngs = sorted(figures.glob("*"))
    assert len(pngs) == 2 and all(p.suffix == ".png" and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    assert _one_line(cmd.stderr, "visualize").endswith(f"{figures} holds the figures drawn so far, each complete (2 of 4 asked for)")

    exported = tmp_path / "shared.pt"
    cmd = Launched(["export", str(tiny_checkpoint), str(exported)], tmp_path, env={KILL_ENV: "checkpoint:1:TERM"}, name="export")
    assert cmd.wait() == 143
    assert _one_line(cmd.stderr, "export") == f"mvfan export: interrupted by SIGTERM; {exported} was not written"
    assert [p.name for p in tmp_path.iterdir() if "shared" in p.name] == []


# --------------------------------------------------------------------------- simulate, perturb, bench


def test_an_interrupted_simulation_leaves_no_dataset_a_loader_takes(tmp_path):
    out = tmp_path / "sim"
    write_dataset("vod", out, 10, seed=0, progress=False)  # a complete dataset, then overwritten and interrupted
    # Each frame is three atomic writes: the 40th is in frame 14.
    cmd = Launched(["simulate", "--format", "vod", "--out", str(out), "--frames", "400", "--overwrite", "--no-progress"],
                   tmp_path, env={KILL_ENV: "write:40:INT"}, name="simulate")
    assert cmd.wait() == 130
    assert _one_line(cmd.stderr, "simulate") == (
        f"mvfan simulate: interrupted by SIGINT; the frames written so far in {out} have no split lists, so no command "
        "reads the folder as a dataset: `mvfan simulate ... --overwrite` writes it again")
    assert not (out / "ImageSets" / "train.txt").exists() and not (out / "simulation.json").exists()
    assert len(list((out / "training" / "velodyne").glob("*.bin"))) == 13 and not list(out.rglob("*.tmp"))
    refused = run_mvfan("inspect", "--dataset", "vod", "--root", str(out), check=False)
    assert refused.returncode == 2 and "train.txt" in refused.stderr

    det = tmp_path / "det"
    write_dataset("vod", tmp_path / "complete", 30, seed=1, progress=False, val_fraction=0.5)
    cmd = Launched(["perturb", "--dataset", "vod", "--data-root", str(tmp_path / "complete"), "--out", str(det), "--no-progress"],
                   tmp_path, env={KILL_ENV: "write:6:TERM"}, name="perturb")  # the marker, then 4 files, then the 5th
    assert cmd.wait() == 143
    assert len(list(det.glob("*.txt"))) == 4 and (det / INCOMPLETE).is_file()
    refused = run_mvfan("evaluate", "--dataset", "vod", "--data-root", str(tmp_path / "complete"), "--pred-dir", str(det),
                        check=False)
    assert refused.returncode == 2 and "the detection files are incomplete" in refused.stderr


def test_bench_stops_its_worker_processes_on_sigterm(tmp_path):
    work = tmp_path / "tmp"
    work.mkdir()
    cmd = Launched(["bench", "--inputs", "vod_1scan", "--models", "pointpillars", "--precisions", "fp32", "--frames", "600",
                    "--warmup", "1", "--no-progress"], tmp_path, env={"TMPDIR": str(work)}, name="bench")
    cmd.wait_until(lambda: len(cmd.members()) >= 2, "a bench worker process", poll=0.05)
    sent = time.monotonic()
    cmd.proc.send_signal(signal.SIGTERM)
    assert cmd.wait() == 143, cmd.stderr
    assert time.monotonic() - sent < 30
    cmd.no_orphans_within(5)
    assert _one_line(cmd.stderr, "bench") == "mvfan bench: interrupted by SIGTERM; no figures; the worker processes are stopped"
    assert list(work.glob("mvfan-bench-*")) == []  # the simulated inputs and the workers' logs are removed
