"""SIGKILL during a training step, a checkpoint write and a validation, then resume: nothing lost, nothing torn.

The short version of benchmarks/kill_resume_loop.py (which runs the same loop with many kills).
"""

from __future__ import annotations

import importlib.util
import sys

import pytest

from mvfan.engine.checkpoint import remove_stale_temporaries, save_checkpoint
from mvfan.engine.runtime import KILL_ENV, kill_point
from mvfan.engine.run_state import prepare_run_dir
from mvfan.errors import MvfanError

from support.engine_helpers import PROJECT


def _loop_module():
    spec = importlib.util.spec_from_file_location("kill_resume_loop", PROJECT / "benchmarks" / "kill_resume_loop.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_runs_killed_anywhere_resume_to_the_uninterrupted_result(tmp_path):
    loop = _loop_module()
    # 8 steps, a checkpoint every 2 and validations after steps 4 and 8. The second checkpoint write
    # (step 4) is torn, the resumed run is killed inside the validation of step 4, the next one inside step 6.
    result = loop.kill_loop(3, epochs=2, work=tmp_path, aims=["checkpoint:2", "validation:1", "step:2"], log=lambda line: None)
    table = loop.format_table(result)
    assert result.total_kills == 3 and result.missed == 0, table
    assert all(result.kills[phase] == 1 for phase in ("checkpoint write", "validation", "training step")), table
    assert result.torn["checkpoint write"] == 1, table  # half a temporary file, next to the intact last.pt of step 2
    assert result.checked >= 3 and result.corrupt == [], table
    assert len(result.rounds) == 1 and all(result.rounds[0].values()), table  # bit for bit, temporaries cleaned up


def test_a_run_killed_before_its_first_checkpoint_starts_afresh_in_the_same_folder(tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "metrics.jsonl").write_text('{"kind": "train", "step": 1}\n')  # logged before the kill
    (run / "checkpoints" / ".last.pt.tmp-123").write_bytes(b"PK\3\4 torn")
    (run / "notes.txt").write_text("mine")
    prepare_run_dir(run, overwrite=False)  # nothing resumable there: the dead run's files go, others stay
    assert not (run / "metrics.jsonl").exists() and not (run / "checkpoints").exists()
    assert (run / "notes.txt").read_text() == "mine"

    save_checkpoint(run / "checkpoints" / "best.pt", {"config": {}, "model": {}})
    with pytest.raises(MvfanError, match="holds checkpoints/best.pt but no last.pt"):
        prepare_run_dir(run, overwrite=False)
    (run / "checkpoints" / ".best.pt.tmp-9").write_bytes(b"")
    assert [p.name for p in remove_stale_temporaries(run / "checkpoints")] == [".best.pt.tmp-9"]
    assert (run / "checkpoints" / "best.pt").exists()


def test_the_kill_hook_is_inert_unless_set_and_refuses_a_bad_value(monkeypatch):
    monkeypatch.delenv(KILL_ENV, raising=False)
    kill_point("step")  # no variable: nothing happens
    monkeypatch.setenv(KILL_ENV, "checkpoint:2")
    kill_point("step")  # another point: nothing happens
    monkeypatch.setenv(KILL_ENV, "evaluation:1")
    with pytest.raises(MvfanError, match="MVFAN_TEST_KILL_AT='evaluation:1': expected NAME:N"):
        kill_point("step")
