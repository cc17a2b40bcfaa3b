"""Checkpoints: written atomically, read with ``torch.load(weights_only=True)``, self-describing.

A checkpoint is a dict of tensors and plain data only::

    {"format": "mvfan-checkpoint", "version": 1, "mvfan_version": str,
     "config": the resolved config as plain data (mvfan.config.config_to_dict),
     "model": state_dict, "step": int, "epoch": int, "step_in_epoch": int,
     "optimizer", "scheduler", "scaler": state dicts or None (absent from model-only files),
     "rng": {"torch", "cuda", "numpy", "python"} or None, "best": {...} or None, "metrics": {...}}

Writing goes to a temporary file in the same folder, is flushed to disk and then renamed over the
target, so a kill at any moment leaves either the old or the new file, never a torn one. Loading
never unpickles code: a file holding anything but tensors and plain containers is refused.
"""

from __future__ import annotations

import io
import os
import pickle
import random
import zipfile
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch

from mvfan import __version__
from mvfan.config import Config, config_from_dict
from mvfan.reliability import kill_point, write_fault
from mvfan.errors import MvfanError, PathLike

__all__ = ["CheckpointError", "capture_rng", "export_weights", "load_checkpoint", "load_model", "remove_stale_temporaries",
           "restore_rng", "save_checkpoint"]

FORMAT = "mvfan-checkpoint"
VERSION = 1


class CheckpointError(MvfanError):
    """A checkpoint that cannot be read, is not an mvfan checkpoint, or holds pickled code."""


def save_checkpoint(path: PathLike, state: Dict[str, Any]) -> Path:
    """Write ``state`` (plus the format header) to ``path`` atomically; returns the path.

    The file is serialised in memory first and then written with plain writes, so that a full,
    read-only or protected disk gives its own cause (torch.save writing to a file reports only "file
    write failed"). Whatever fails (the disk, an interruption), the temporary file is removed and
    the previous checkpoint at ``path`` stays as it was.

    Raises:
        CheckpointError: the folder or the file cannot be written (``cannot write checkpoint PATH: CAUSE``).
    """
    path = Path(path)
    payload = {"format": FORMAT, "version": VERSION, "mvfan_version": __version__, **state}
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    data = buffer.getbuffer()
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_fault(path)  # a test hook: a full or read-only disk
        with open(tmp, "wb") as fh:
            half = len(data) // 2
            fh.write(data[:half])
            fh.flush()
            kill_point("checkpoint")  # a test hook: the file half written
            fh.write(data[half:])
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as err:
        _remove_quietly(tmp)
        raise CheckpointError(f"cannot write checkpoint {path}: {err.strerror or err}") from None
    except BaseException:
        _remove_quietly(tmp)
        raise
    finally:
        del data
        buffer.close()
    _fsync_dir(path.parent)
    return path


def _remove_quietly(path: Path) -> None:
    """Remove a temporary file if it is there (a read-only disk refuses even that: nothing to remove then)."""
    try:
        path.unlink(missing_ok=True)
    except OSError:
        pass


def remove_stale_temporaries(folder: PathLike) -> List[Path]:
    """Delete the temporary files (``.NAME.tmp-PID``) that a process killed inside :func:`save_checkpoint` left in ``folder``.

    Call it only when no other process writes checkpoints there (a run resuming or starting).
    """
    removed = []
    for path in sorted(Path(folder).glob(".*.tmp-*")):
        if path.is_file():
            try:
                path.unlink(missing_ok=True)
            except OSError:  # a read-only disk: the next write reports it
                continue
            removed.append(path)
    return removed


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def load_checkpoint(path: PathLike, map_location: Any = "cpu") -> Dict[str, Any]:
    """Read a checkpoint safely (``weights_only=True``) and check its header.

    Raises:
        CheckpointError: the file is missing, truncated, not a torch file, holds pickled objects
            other than tensors and plain data (refused, never executed), or is not an mvfan checkpoint.
    """
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path}: is a folder; give a checkpoint file such as {path / 'checkpoints' / 'last.pt'}")
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        detail = _unpickler_detail(err)
        if "global" in detail.lower():
            raise CheckpointError(
                f"{path}: refused: the file holds pickled objects other than tensors and plain data, and mvfan loads "
                f"checkpoints with weights_only=True so that no code in them can run ({detail})"
            ) from None
        raise CheckpointError(f"{path}: not a readable checkpoint (not written by torch.save, or damaged): {detail}") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as err:
        raise CheckpointError(f"{path}: not a readable checkpoint (truncated, or not written by torch.save): "
                              f"{str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__}") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an mvfan checkpoint (expected a dict with format {FORMAT!r})")
    if state.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {state.get('version')!r}; this mvfan reads version {VERSION}")
    for key in ("config", "model"):
        if key not in state:
            raise CheckpointError(f"{path}: checkpoint lacks {key!r}")
    return state


def _unpickler_detail(err: Exception) -> str:
    """The specific line of torch's weights-only error, without its generic advice."""
    boilerplate = ("Weights only load failed", "Please file an issue", "Check the documentation", "WeightsUnpickler error")
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip() and not ln.strip().startswith(boilerplate)]
    return "; ".join(lines) or type(err).__name__


def checkpoint_config(state: Dict[str, Any], path: PathLike) -> Config:
    """The resolved config stored in a checkpoint (validated like a YAML file)."""
    return config_from_dict(state["config"], f"{path} (stored config)")


def load_model(path: PathLike, device: Any = "cpu") -> Tuple[torch.nn.Module, Config, Dict[str, Any]]:
    """Rebuild the model of a checkpoint from the checkpoint alone, in eval mode.

    Returns:
        ``(model, cfg, state)``: the model on ``device``, its config, and the checkpoint dict.
    """
    from mvfan.model import build_model

    state = load_checkpoint(path)
    cfg = checkpoint_config(state, path)
    model = build_model(cfg)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as err:
        raise CheckpointError(f"{path}: the weights do not fit the model of its stored config: {str(err).splitlines()[0]}") from None
    return model.to(device).eval(), cfg, state


def export_weights(src: PathLike, dst: PathLike, *, overwrite: bool = False) -> Tuple[Path, Dict[str, Any]]:
    """Write the model state and resolved config of checkpoint ``src`` alone to ``dst`` (a file to share).

    The result has the checkpoint header, ``config`` and ``model`` and nothing else (no optimizer,
    RNG, metrics or run history); :func:`load_model` and every inference command read it.

    Returns:
        ``(dst, state)``: the file written and the checkpoint dict read from ``src``.

    Raises:
        CheckpointError: ``src`` is not a readable checkpoint, its weights do not fit its config, or
            ``dst`` exists and ``overwrite`` is False.
    """
    dst = Path(dst)
    if dst.exists() and not overwrite:
        raise CheckpointError(f"{dst}: exists; pass --overwrite to replace it")
    state = load_checkpoint(src)
    cfg = checkpoint_config(state, src)
    from mvfan.model import build_model

    try:
        build_model(cfg).load_state_dict(state["model"])
    except RuntimeError as err:
        raise CheckpointError(f"{src}: the weights do not fit the model of its stored config: {str(err).splitlines()[0]}") from None
    return save_checkpoint(dst, {"config": state["config"], "model": state["model"]}), state


def model_state(model: torch.nn.Module) -> Dict[str, torch.Tensor]:
    """The state dict of a model, unwrapped from DistributedDataParallel, on the CPU."""
    inner = getattr(model, "module", model)
    return {k: v.detach().to("cpu") for k, v in inner.state_dict().items()}


# --------------------------------------------------------------------------- RNG states


def capture_rng() -> Dict[str, Any]:
    """Every random generator a training step may touch, as tensors and plain data."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached": float(cached)},
        "python": random.getstate(),
    }


def restore_rng(rng: Optional[Dict[str, Any]]) -> None:
    if not rng:
        return
    torch.set_rng_state(rng["torch"])
    if rng.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    n = rng["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    version, internal, gauss = rng["python"]
    random.setstate((version, tuple(internal), gauss))
