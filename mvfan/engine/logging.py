"""Run metrics: JSON lines (one record a line, for scripts) and TensorBoard event files.

``RUN_DIR/metrics.jsonl`` holds records such as::

    {"kind": "train", "step": 120, "epoch": 2, "lr": 0.0021, "loss": {"total": 0.91, "cls": 0.3, ...},
     "grad_norm": 3.2, "frames_per_s": 11.4, "time_s": 315.2}
    {"kind": "val", "step": 510, "epoch": 9, "split": "val", "headline": "entire_area.mAP.3d.r11",
     "value": 41.2, "metrics": {...the evaluation JSON...}, "time_s": 1290.0}

and ``RUN_DIR/tensorboard/`` the same scalars (``train/loss_total``, ``val/entire_area/mAP/3d/r11``...).
On resume, records after the checkpoint's step are dropped from both, so the history is that of
one uninterrupted run.
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Dict, Iterator, Optional, Tuple

from mvfan.errors import MvfanError
from mvfan.reliability import write_fault

__all__ = ["MetricsLogger", "flatten_metrics", "read_metrics"]


def flatten_metrics(metrics: Dict[str, Any], prefix: str = "") -> Iterator[Tuple[str, float]]:
    """``("entire_area/Car/3d/r11", 41.2)`` pairs of a nested metrics dict."""
    for key, value in metrics.items():
        name = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(value, dict):
            yield from flatten_metrics(value, name)
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            yield name, float(value)


def read_metrics(path: Path) -> list:
    """The records of a metrics.jsonl file (a torn last line, from a kill, is skipped)."""
    records = []
    if not path.is_file():
        return records
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # only a line cut by a kill can be malformed; the records around it stand
    return records


class MetricsLogger:
    """Appends records on rank 0; every other rank gets a logger that does nothing."""

    def __init__(self, run_dir: Path, *, enabled: bool = True, resume_step: Optional[int] = None,
                 drop_val_at: Optional[int] = None) -> None:
        """``resume_step``: drop the records after it; ``drop_val_at``: also drop the validation
        record of that step (the resumed run repeats a validation the interrupted one may have logged)."""
        self.enabled = enabled
        self.path = run_dir / "metrics.jsonl"
        self.writer = None
        if not enabled:
            return
        if resume_step is not None:
            self._truncate_after(resume_step, drop_val_at)
        from torch.utils.tensorboard import SummaryWriter

        self.tensorboard = run_dir / "tensorboard"
        # purge_step drops events logged after the checkpoint by the interrupted run.
        with self._tensorboard_errors():
            self.writer = SummaryWriter(str(self.tensorboard), purge_step=None if resume_step is None else resume_step + 1)

    def _truncate_after(self, step: int, drop_val_at: Optional[int] = None) -> None:
        kept = [r for r in read_metrics(self.path) if int(r.get("step", 0)) <= step
                and not (r.get("kind") == "val" and r.get("step") == drop_val_at)]
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            write_fault(self.path)  # a test hook: a full or read-only disk
            tmp.write_text("".join(json.dumps(r) + "\n" for r in kept), encoding="utf-8")
            os.replace(tmp, self.path)
        except OSError as err:  # the old file stays as it was
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass
            raise MvfanError(f"cannot write {self.path}: {err.strerror or err}") from None

    @contextmanager
    def _tensorboard_errors(self) -> Iterator[None]:
        """TensorBoard writes in a thread of its own and raises its failure at a later call: as one MvfanError."""
        try:
            yield
        except OSError as err:
            raise MvfanError(f"cannot write TensorBoard events in {self.tensorboard}: {err.strerror or err}") from None

    def log(self, record: Dict[str, Any]) -> None:
        if not self.enabled:
            return
        try:
            write_fault(self.path)  # a test hook: a full or read-only disk
            with open(self.path, "a", encoding="utf-8") as fh:
                fh.write(json.dumps(record) + "\n")
        except OSError as err:
            raise MvfanError(f"cannot append to {self.path}: {err.strerror or err}") from None
        step = int(record.get("step", 0))
        kind = record.get("kind", "train")
        scalars = {k: v for k, v in record.items() if k not in ("kind", "step", "epoch", "split", "headline", "metrics")}
        with self._tensorboard_errors():
            write_fault(self.tensorboard)
            for name, value in flatten_metrics(scalars, kind):
                self.writer.add_scalar(name, value, step)
            if "metrics" in record:
                for name, value in flatten_metrics(record["metrics"], kind):
                    self.writer.add_scalar(name, value, step)

    def close(self, quiet: bool = False) -> None:
        """Flush and close the TensorBoard writer; ``quiet``: ignore its failure (the run is failing already)."""
        if self.writer is None:
            return
        writer, self.writer = self.writer, None
        try:
            with self._tensorboard_errors():
                writer.flush()
                writer.close()
        except MvfanError:
            if not quiet:
                raise
