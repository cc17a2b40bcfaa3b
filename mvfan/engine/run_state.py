"""A run's folder and the state its checkpoints hold: starting the folder, building and restoring the state, resuming.

    RUN_DIR/checkpoints/last.pt    everything needed to continue: the state below, optimizer, schedule, RNG
    RUN_DIR/checkpoints/best.pt    the state below and the validation's metrics (no optimizer: not resumable)
    RUN_DIR/runtime.json           the precision and kernel plan the run uses, one entry per session that ran it

engine/trainer.py decides when to save; this module decides what a checkpoint holds and how a run
continues from one. The keys are those of every checkpoint written so far, so older runs resume.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

import torch
from tqdm import tqdm

from mvfan.config import Config, config_to_dict
from mvfan.engine import checkpoint as ckpt
from mvfan.engine.runtime import NonFiniteSteps
from mvfan.errors import MvfanError
from mvfan.io import write_output

__all__ = ["RUN_ARTEFACTS", "Position", "checkpoint_state", "load_for_resume", "prepare_run_dir", "record_session",
           "restore", "save_best", "save_last", "with_training_state"]

RUN_ARTEFACTS = ("checkpoints", "tensorboard", "eval", "metrics.jsonl", "config.yaml", "runtime.json")


def prepare_run_dir(run_dir: Path, overwrite: bool) -> None:
    """Create RUN_DIR; refuse to start over an existing run unless ``overwrite`` (then remove only its files)."""
    if run_dir.exists() and not run_dir.is_dir():
        raise MvfanError(f"--out {run_dir}: exists and is not a folder")
    if (run_dir / "checkpoints" / "last.pt").exists() and not overwrite:
        raise MvfanError(f"--out {run_dir}: holds a run already; `mvfan train --resume {run_dir}` continues it, "
                         f"--overwrite starts it afresh")
    if (run_dir / "checkpoints" / "best.pt").exists() and not overwrite:
        raise MvfanError(f"--out {run_dir}: holds checkpoints/best.pt but no last.pt (not resumable); --overwrite starts afresh")
    # Without last.pt, what is there is the log of a run killed before its first checkpoint: it goes too.
    try:
        if overwrite or any((run_dir / name).exists() for name in RUN_ARTEFACTS):
            for name in RUN_ARTEFACTS:
                path = run_dir / name
                if path.is_dir():
                    shutil.rmtree(path)
                elif path.exists():
                    path.unlink()
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise MvfanError(f"--out {run_dir}: cannot prepare the run folder: {err.filename or run_dir}: {err.strerror or err}") from None


def load_for_resume(run_dir: Path, is_main: bool) -> Tuple[Dict[str, Any], Config]:
    """The state in RUN_DIR/checkpoints/last.pt and the config it was written with (``is_main``: also tidy the folder)."""
    path = run_dir / "checkpoints" / "last.pt"
    if not path.is_file():
        raise MvfanError(f"--resume {run_dir}: no checkpoints/last.pt there (is it a run folder?)")
    state = ckpt.load_checkpoint(path)
    cfg = ckpt.checkpoint_config(state, path)
    if is_main:  # a kill inside save_checkpoint leaves its temporary file
        ckpt.remove_stale_temporaries(path.parent)
    return state, cfg


@dataclass
class Position:
    """Where a run stands: the counters a checkpoint records and a resumed run continues from."""

    step: int
    epoch: int
    step_in_epoch: int
    best: Optional[Dict[str, Any]]  # the best validation so far: metric, value, step, epoch
    elapsed_s: float  # training time of every session so far
    pending_validation: bool  # saved just before a validation that has not finished


def checkpoint_state(cfg: Config, model: torch.nn.Module, position: Position, *, total_steps: int, validate: bool,
                     dropped_frames: Dict[str, List[str]], runtime: Dict[str, Any]) -> Dict[str, Any]:
    """What every checkpoint of a run holds: config, weights, position, and what a resumed run must agree with.

    ``dropped_frames``: the frame ids the start-up check left out, per split (``train``, ``val``);
    ``runtime``: the precision and kernel plan (Trainer.runtime_record).
    """
    return {
        "config": config_to_dict(cfg), "model": ckpt.model_state(model), "step": position.step,
        "epoch": position.epoch, "step_in_epoch": position.step_in_epoch, "total_steps": total_steps,
        "best": position.best, "elapsed_s": position.elapsed_s, "validate": validate,
        "pending_validation": position.pending_validation, "dropped_frames": dropped_frames,
        "runtime": runtime,
    }


def with_training_state(state: Dict[str, Any], optimizer: torch.optim.Optimizer, scheduler: Any, scaler: Optional[Any],
                        nonfinite: NonFiniteSteps) -> Dict[str, Any]:
    """``state`` (checkpoint_state) with what continuing exactly needs besides: the last.pt layout."""
    state.update(optimizer=optimizer.state_dict(), scheduler=scheduler.state_dict(),
                 scaler=None if scaler is None else scaler.state_dict(), rng=ckpt.capture_rng(),
                 skipped_steps=nonfinite.total, nonfinite_streak=nonfinite.streak)
    return state


def restore(state: Dict[str, Any], model: torch.nn.Module, optimizer: torch.optim.Optimizer, scheduler: Any,
            scaler: Optional[Any], nonfinite: NonFiniteSteps, *, total_steps: int,
            dropped_frames: Dict[str, List[str]]) -> Position:
    """Load last.pt's ``state`` into the run's objects (``nonfinite``'s counts and the RNG too); returns its position.

    Refuses a model-only checkpoint, and one whose schedule or left-out training frames are not this run's.
    """
    if state.get("optimizer") is None:
        raise MvfanError("this checkpoint holds a model only (best.pt); resume from checkpoints/last.pt")
    if state.get("total_steps") != total_steps:
        raise MvfanError(f"checkpoint planned {state.get('total_steps')} steps but this run plans {total_steps}: the training "
                         "split or the schedule changed since it was written")
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    if scaler is not None and state.get("scaler"):
        scaler.load_state_dict(state["scaler"])
    step, epoch, step_in_epoch = int(state["step"]), int(state["epoch"]), int(state["step_in_epoch"])
    nonfinite.total = int(state.get("skipped_steps", 0))
    nonfinite.streak = int(state.get("nonfinite_streak", 0))
    if state.get("dropped_frames", {}).get("train", []) != dropped_frames["train"]:
        raise MvfanError(f"the start-up check now leaves out training frames {dropped_frames['train'][:5]} but the "
                         f"checkpoint's run left out {state.get('dropped_frames', {}).get('train', [])[:5]}: the training "
                         "split's files changed since it was written, so the run cannot continue exactly")
    position = Position(step, epoch, step_in_epoch, best=state.get("best"), elapsed_s=float(state.get("elapsed_s", 0.0)),
                        pending_validation=bool(state.get("pending_validation", False)))
    ckpt.restore_rng(state.get("rng"))
    return position


def save_last(run_dir: Path, model: torch.nn.Module, state: Callable[[], Dict[str, Any]], step: int, saved_step: int) -> bool:
    """Write RUN_DIR/checkpoints/last.pt from ``state()``; returns whether it was written.

    Not when ``model`` holds non-finite values: then the previous last.pt (step ``saved_step``, a good state) stays.
    """
    if not all(bool(torch.isfinite(v).all()) for v in model.state_dict().values() if v.is_floating_point()):
        tqdm.write(f"mvfan train: step {step}: the model holds non-finite values; checkpoints/last.pt is not "
                   f"overwritten and keeps step {saved_step}", file=sys.stderr)
        return False
    ckpt.save_checkpoint(run_dir / "checkpoints" / "last.pt", state())
    return True


def save_best(run_dir: Path, state: Dict[str, Any], metrics: Dict[str, Any]) -> None:
    """Write RUN_DIR/checkpoints/best.pt: ``state`` (checkpoint_state) with the validation's ``metrics``."""
    state["metrics"] = metrics
    ckpt.save_checkpoint(run_dir / "checkpoints" / "best.pt", state)


def record_session(run_dir: Path, runtime: Dict[str, Any], step: int, machine: Dict[str, Any]) -> None:
    """Write RUN_DIR/runtime.json: ``runtime`` and the sessions so far, this one (from ``step``, on ``machine``) added."""
    path = run_dir / "runtime.json"
    try:
        sessions = json.loads(path.read_text()).get("sessions", []) if path.is_file() else []
    except (OSError, ValueError, AttributeError):
        sessions = []
    record = {**runtime, "sessions": sessions + [{"started_at_step": step, "time": time.strftime("%Y-%m-%d %H:%M:%S"),
                                                  "machine": machine}]}
    write_output(path, json.dumps(record, indent=1) + "\n", "the run's runtime record")
