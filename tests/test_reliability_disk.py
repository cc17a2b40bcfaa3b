"""A full, read-only or protected disk: the command ends with one line naming the file and the cause, every file
written before stays intact and loadable, and ``--resume`` (or the same command) goes on once there is room.

Where the machine allows it (root, ``mount``) a real size-limited tmpfs is filled or remounted read-only;
everywhere, the write at each stage fails through the test hook ``MVFAN_TEST_FAIL_WRITE``
(mvfan/reliability.py), in the process itself.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import List

import pytest

from mvfan.cli import main
from mvfan.datasets.vod.detection_files import read_kitti_dir
from mvfan.engine.checkpoint import load_checkpoint
from mvfan.engine.logging import read_metrics
from mvfan.eval.detection_files import INCOMPLETE
from mvfan.reliability import FAIL_ENV, reset_test_hooks
from mvfan.sim import write_dataset

from support.engine_helpers import TINY, Launched, run_mvfan, set_args, tiny_checkpoint


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sim_disk")
    write_dataset("vod", root, 24, seed=5, progress=False, val_fraction=0.25)  # 18 train (4 steps an epoch), 6 val
    return root


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, sim) -> Path:
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt_disk") / "tiny.pt", sim)


def _error_lines(err: str, command: str) -> List[str]:
    """The lines of stderr that are errors (the precision note and warnings are not)."""
    return [ln for ln in err.splitlines() if ln.startswith(f"mvfan {command}: error:")]


def _no_temporaries(folder: Path) -> bool:
    return not [p for p in folder.rglob("*") if p.name.endswith(".tmp") or ".tmp-" in p.name]


# --------------------------------------------------------------------------- a real small filesystem


class SmallDisk:
    """A tmpfs of a given size mounted on a folder; it can grow (space freed) or turn read-only."""

    def __init__(self, path: Path, size: str) -> None:
        self.path = path
        path.mkdir(parents=True, exist_ok=True)
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True, text=True)
        if done.returncode != 0:
            pytest.skip(f"cannot mount a size-limited tmpfs here: {done.stderr.strip() or done.returncode}")

    def remount(self, options: str) -> None:
        subprocess.run(["mount", "-o", f"remount,{options}", str(self.path)], check=True)

    def unmount(self) -> None:
        subprocess.run(["umount", "-l", str(self.path)], capture_output=True)


@pytest.fixture
def small_disk(tmp_path):
    if not sys.platform.startswith("linux") or os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("a size-limited tmpfs needs Linux, root and mount")
    disks: List[SmallDisk] = []

    def make(size: str) -> SmallDisk:
        disks.append(SmallDisk(tmp_path / f"disk{len(disks)}", size))
        return disks[-1]

    yield make
    for disk in disks:
        disk.unmount()


def _fill(path: Path) -> None:
    """Write ``path`` until the filesystem is full (big blocks, then pages)."""
    with open(path, "wb", buffering=0) as fh:
        for block in (1 << 20, 1 << 12):
            try:
                while True:
                    fh.write(b"\0" * block)
            except OSError as err:
                assert err.errno == 28  # ENOSPC


def test_predict_on_a_full_then_a_read_only_disk(small_disk, checkpoint, sim):
    disk = small_disk("32k")  # 8 pages: the marker and two files of about 10 KB
    pred = disk.path / "pred"
    # Every anchor scores above 0: files of several KB, so that the disk fills after a few of them.
    args = ["predict", "--checkpoint", str(checkpoint), "--out", str(pred), "--score-threshold", "0", "--batch-size", "2",
            "--no-progress"]
    full = run_mvfan(*args, check=False)
    assert full.returncode == 2
    errors = _error_lines(full.stderr, "predict")
    assert len(errors) == 1 and re.fullmatch(rf"mvfan predict: error: cannot write detection file {re.escape(str(pred))}/"
                                             r"\d{5}\.txt: No space left on device", errors[0]), full.stderr
    written = read_kitti_dir(pred)  # every file there reads, whole
    assert 0 < len(written) < 6 and (pred / INCOMPLETE).is_file() and _no_temporaries(pred)
    evaluate = ["evaluate", "--dataset", "vod", "--data-root", str(sim), "--pred-dir", str(pred)]
    assert "the detection files are incomplete" in run_mvfan(*evaluate, check=False).stderr

    disk.remount("size=16m")  # space freed
    run_mvfan(*args, "--overwrite")
    assert len(read_kitti_dir(pred)) == 6 and not (pred / INCOMPLETE).exists()
    before = {p.name: p.read_bytes() for p in pred.iterdir()}
    run_mvfan(*evaluate)

    disk.remount("ro")
    refused = run_mvfan(*args, "--overwrite", check=False)
    assert refused.returncode == 2
    assert _error_lines(refused.stderr, "predict") == [
        f"mvfan predict: error: --out {pred}: cannot remove {pred / '00018.txt'}: Read-only file system"], refused.stderr
    assert {p.name: p.read_bytes() for p in pred.iterdir()} == before


def test_training_on_a_disk_that_fills_up_resumes_once_there_is_room(small_disk, sim):
    disk = small_disk("64m")
    run = disk.path / "run"
    cmd = Launched(["train", "--config", "vod_mvfan", "--data-root", str(sim), "--out", str(run), "--no-progress", "--no-val",
                    *set_args(TINY + ["train.checkpoint_every_steps=2"]), "--epochs", "4"], disk.path.parent, name="train")
    last = run / "checkpoints" / "last.pt"
    cmd.wait_until(last.is_file, "the first checkpoint", poll=0.005)
    os.kill(cmd.proc.pid, signal.SIGSTOP)  # held while the disk is filled, so that its next writes find it full
    try:
        _fill(disk.path / "ballast")
    finally:
        os.kill(cmd.proc.pid, signal.SIGCONT)
    assert cmd.wait() == 2, cmd.stderr
    errors = _error_lines(cmd.stderr, "train")
    assert len(errors) == 1, cmd.stderr
    # Whichever write came first: a checkpoint, metrics.jsonl or the TensorBoard events.
    assert re.fullmatch(rf"mvfan train: error: cannot (write checkpoint|append to|write TensorBoard events in) "
                        rf"{re.escape(str(run))}/\S+: No space left on device", errors[0]), errors[0]
    saved = load_checkpoint(last)["step"]
    assert 2 <= saved < 16 and _no_temporaries(run)

    (disk.path / "ballast").unlink()  # space freed
    done = run_mvfan("train", "--resume", str(run), "--no-progress")
    assert f"{run}: 16 of 16 steps" in done.stdout
    assert [r["step"] for r in read_metrics(run / "metrics.jsonl") if r["kind"] == "train"] == list(range(1, 17))

    config = (run / "config.yaml").read_text()
    disk.remount("ro")
    refused = run_mvfan("train", "--resume", str(run), "--no-progress", check=False)
    assert refused.returncode == 2
    assert _error_lines(refused.stderr, "train") == [
        f"mvfan train: error: cannot write the run's config {run / 'config.yaml'}: Read-only file system"]
    assert (run / "config.yaml").read_text() == config and load_checkpoint(last)["step"] == 16


# --------------------------------------------------------------------------- each write, failed in the process


def _fail(monkeypatch, spec: str) -> None:
    reset_test_hooks()
    monkeypatch.setenv(FAIL_ENV, spec)


def test_training_writes_failing_one_after_the_other_lose_nothing(sim, tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    last, best = run / "checkpoints" / "last.pt", run / "checkpoints" / "best.pt"
    # 4 steps (one epoch): last.pt at steps 2 and 4, then the validation: last.pt (pending), eval/step_000004.json,
    # best.pt, metrics.jsonl's record, last.pt.
    args = ["train", "--config", "vod_mvfan", "--data-root", str(sim), "--out", str(run), "--no-progress",
            *set_args(TINY + ["train.checkpoint_every_steps=2", "train.eval_every_epochs=1"]), "--epochs", "1"]
    resume = ["train", "--resume", str(run), "--no-progress"]

    def fails(argv, spec: str, message: str) -> None:
        _fail(monkeypatch, spec)
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert _error_lines(err, "train") == [f"mvfan train: error: {message}"], err
        assert _no_temporaries(run)

    fails(args, "config.yaml:1:EROFS", f"cannot write the run's config {run / 'config.yaml'}: Read-only file system")
    assert not (run / "config.yaml").exists()
    fails(args, "runtime.json:1:EACCES", f"cannot write the run's runtime record {run / 'runtime.json'}: Permission denied")
    # metrics.jsonl's 5th record is step 3's (each step writes a training and a diagnostics record).
    fails(args, "metrics.jsonl:5:ENOSPC", f"cannot append to {run / 'metrics.jsonl'}: No space left on device")
    assert load_checkpoint(last)["step"] == 2
    fails(resume, "last.pt:1:EDQUOT", f"cannot write checkpoint {last}: {os.strerror(122)}")  # step 4's
    assert load_checkpoint(last)["step"] == 2
    fails(resume, "step_000004.json:1:EROFS", f"cannot write {run / 'eval' / 'step_000004.json'}: Read-only file system")
    state = load_checkpoint(last)
    assert state["step"] == 4 and state["pending_validation"] and not best.exists()
    fails(resume, "best.pt:1:ENOSPC", f"cannot write checkpoint {best}: No space left on device")
    assert load_checkpoint(last)["pending_validation"] and not best.exists()
    fails(resume, "tensorboard:1:EACCES", f"cannot write TensorBoard events in {run / 'tensorboard'}: Permission denied")

    monkeypatch.delenv(FAIL_ENV)
    assert main(resume) == 0  # room again: the validation is repeated once more, and the run ends
    capsys.readouterr()
    records = read_metrics(run / "metrics.jsonl")
    assert [r["step"] for r in records if r["kind"] == "train"] == [1, 2, 3, 4]
    assert [r["step"] for r in records if r["kind"] == "val"] == [4]
    assert load_checkpoint(best)["best"]["step"] == 4 and not load_checkpoint(last)["pending_validation"]
    assert json.loads((run / "eval" / "step_000004.json").read_text())["protocol"] == "vod"


def test_prediction_figure_and_results_writes_that_fail_keep_what_was_there(checkpoint, sim, tmp_path, monkeypatch, capsys):
    pred = tmp_path / "pred"
    _fail(monkeypatch, "00020.txt:1:EACCES")  # the third of the 6 val frames (18..23)
    assert main(["predict", "--checkpoint", str(checkpoint), "--out", str(pred), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert _error_lines(err, "predict") == [f"mvfan predict: error: cannot write detection file {pred / '00020.txt'}: "
                                            "Permission denied"], err
    assert sorted(read_kitti_dir(pred)) == ["00018", "00019"] and _no_temporaries(pred)
    assert (pred / INCOMPLETE).read_text() == "incomplete: stopped by an error after 2 of 6 detection files\n"

    figures = tmp_path / "figures"
    _fail(monkeypatch, "*.png:2:ENOSPC")
    assert main(["visualize", "--checkpoint", str(checkpoint), "--out", str(figures), "--num-frames", "3", "--no-progress"]) == 2
    err = capsys.readouterr().err
    [line] = _error_lines(err, "visualize")
    assert re.fullmatch(rf"mvfan visualize: error: cannot write figure {re.escape(str(figures))}/\d{{5}}\.png: "
                        "No space left on device", line), line
    [png] = list(figures.iterdir())
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    results = tmp_path / "results.json"
    results.write_text('{"earlier": true}\n')
    _fail(monkeypatch, "results.json:1:EROFS")
    assert main(["evaluate", "--checkpoint", str(checkpoint), "--json", str(results), "--no-progress"]) == 2
    assert _error_lines(capsys.readouterr().err, "evaluate") == [
        f"mvfan evaluate: error: cannot write {results}: Read-only file system"]
    assert json.loads(results.read_text()) == {"earlier": True}


def test_the_failing_write_hook_is_inert_unless_set_and_refuses_a_bad_value(monkeypatch, tmp_path):
    from mvfan.errors import MvfanError
    from mvfan.io import write_atomic

    monkeypatch.delenv(FAIL_ENV, raising=False)
    write_atomic(tmp_path / "a.txt", "x")
    _fail(monkeypatch, "b.txt")  # another name: nothing happens
    write_atomic(tmp_path / "a.txt", "y")
    assert (tmp_path / "a.txt").read_text() == "y"
    _fail(monkeypatch, "a.txt:1:EBADF")
    with pytest.raises(MvfanError, match="MVFAN_TEST_FAIL_WRITE='a.txt:1:EBADF': expected PATTERN"):
        write_atomic(tmp_path / "a.txt", "z")
