"""Validation during training: precise BatchNorm statistics, the val split predicted and scored, its figures on disk.

    RUN_DIR/eval/step_NNNNNN.json  each validation's figures (the evaluation JSON layout)

engine/trainer.py decides when to validate (and saves around it, so that ``--resume`` repeats an
interrupted one), logs the result and writes best.pt (engine/run_state.py) when it improved.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, Optional

import torch

from mvfan.data.dataset import RadarDataset
from mvfan.datasets.evaluate import evaluate_detections
from mvfan.engine.distributed import DistContext
from mvfan.engine.inference import predict_dataset
from mvfan.engine.kernels import KernelPlan
from mvfan.engine.precision import autocast
from mvfan.engine.runtime import kill_point
from mvfan.errors import MvfanError
from mvfan.eval.protocol import ProtocolResult, metric_at
from mvfan.model.norm import recompute_batchnorm_stats
from mvfan.structures import Batch

__all__ = ["Validated", "Validator", "eval_path", "precise_bn"]


def precise_bn(model: torch.nn.Module, loader: Callable[[], Iterable[Batch]], num_batches: int, precision: str,
               device: torch.device) -> None:
    """Recompute the BatchNorm statistics of ``model`` over the first ``num_batches`` micro-batches of ``loader()``.

    ``num_batches`` 0 keeps the running statistics as they are (and makes no loader).
    """
    if num_batches == 0:
        return
    batches = (b for i, b in zip(range(num_batches), loader()))

    def forward(model, batch):
        with autocast(precision, device):
            return model(batch.points.to(device))

    recompute_batchnorm_stats(model, batches, forward)


def eval_path(run_dir: Path, step: int) -> Path:
    """RUN_DIR/eval/step_NNNNNN.json, its folder created."""
    path = run_dir / "eval" / f"step_{step:06d}.json"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise MvfanError(f"cannot create {path.parent}: {err.strerror or err}") from None
    return path


@dataclass(frozen=True)
class Validated:
    """One validation's outcome (rank 0)."""

    result: ProtocolResult
    value: float  # the headline metric
    best: Dict[str, Any]  # the best validation so far (this one when ``improved``): metric, value, step, epoch
    improved: bool


class Validator:
    """Predicts the val split (each rank its share), scores it on rank 0 and writes RUN_DIR/eval/step_NNNNNN.json.

    Args:
        val_ds: the val split, as the start-up check left it.
        metric: the headline metric that decides the best validation (a key path of the metrics).
        protocol: the dataset protocol to score with (None: its first).
        batch_size, num_workers, precision, kernels: how to predict (those of training).
        progress: show a progress bar (on a terminal only: it is nested in the training bar).
    """

    def __init__(self, val_ds: RadarDataset, run_dir: Path, ctx: DistContext, *, metric: str, protocol: Optional[str],
                 batch_size: int, num_workers: int, precision: str, kernels: KernelPlan, progress: bool) -> None:
        self.val_ds, self.run_dir, self.ctx = val_ds, run_dir, ctx
        self.metric, self.protocol = metric, protocol
        self.batch_size, self.num_workers, self.precision, self.kernels = batch_size, num_workers, precision, kernels
        self.progress = progress

    def __call__(self, model: torch.nn.Module, step: int, epoch: int, best: Optional[Dict[str, Any]]) -> Optional[Validated]:
        """Validate ``model`` at ``step`` of ``epoch`` against the ``best`` so far; None on the other ranks."""
        dets = predict_dataset(model, self.val_ds, batch_size=self.batch_size, device=self.ctx.device,
                               precision=self.precision, kernels=self.kernels, ctx=self.ctx, num_workers=self.num_workers,
                               # A bar nested in the training bar is only readable on a terminal.
                               progress=self.progress and sys.stderr.isatty(), desc="validate")
        kill_point("validation")
        if not self.ctx.is_main:
            return None
        result = evaluate_detections(self.val_ds, dets, protocol=self.protocol)
        value = metric_at(result.metrics, self.metric)
        result.write_json(eval_path(self.run_dir, step))
        improved = best is None or value > best["value"]
        if improved:
            best = {"metric": self.metric, "value": value, "step": step, "epoch": epoch}
        return Validated(result, value, best, improved)
