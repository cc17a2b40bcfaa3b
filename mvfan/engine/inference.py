"""Inference over a dataset split: detections per frame, sharded over ranks, then scored or written."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Iterator, List, Optional, Sequence, Union

import torch
from tqdm import tqdm

from mvfan.data.collate import collate
from mvfan.data.dataset import RadarDataset
from mvfan.datasets import entry_of
from mvfan.engine.distributed import DistContext, all_gather_objects
from mvfan.engine.fast_inference import optimize_for_inference
from mvfan.engine.kernels import KernelPlan
from mvfan.engine.precision import autocast
from mvfan.engine.runtime import init_loader_worker, kill_point
from mvfan.errors import PathLike
from mvfan.model.postprocess import Decoding
from mvfan.structures import Batch, Detections

__all__ = ["iter_predictions", "predict_batch", "predict_dataset", "write_detection_files"]


def _batches(dataset: RadarDataset, indices: Sequence[int], batch_size: int, num_workers: int):
    chunks = [list(indices[i : i + batch_size]) for i in range(0, len(indices), batch_size)]
    return torch.utils.data.DataLoader(dataset, batch_sampler=chunks, collate_fn=collate, num_workers=num_workers,
                                       worker_init_fn=init_loader_worker if num_workers else None)


@torch.no_grad()
def predict_batch(model: torch.nn.Module, batch: Batch, device: torch.device, precision: str,
                  decoding: Optional[Decoding] = None) -> List[Detections]:
    """Detections (on the CPU) of one batch; the model must be in eval mode. ``decoding``: the
    decoding options (default: the model's config)."""
    points = batch.points.to(device)
    with autocast(precision, device):
        output = model(points)
    detections = [d.to("cpu") for d in model.decode(output, batch.frame_ids, decoding)]
    kill_point("batch")  # a test hook: a batch predicted, its detections not yet used
    return detections


@torch.no_grad()
def iter_predictions(model: torch.nn.Module, dataset: RadarDataset, *, batch_size: int = 8, device: torch.device,
                     precision: str = "fp32", indices: Optional[Sequence[int]] = None, num_workers: int = 0,
                     progress: bool = False, desc: str = "predict", optimize: bool = True,
                     kernels: Union[str, KernelPlan] = "auto", decoding: Optional[Decoding] = None) -> Iterator[Detections]:
    """The detections of the frames ``indices`` (default: all) of ``dataset``, one frame at a time, in order.

    Each batch is predicted when the previous one has been consumed and nothing is kept, so that a
    split of any length runs in the memory of one batch (``mvfan predict`` writes each frame's file
    as it comes). Options as for :func:`predict_dataset`. The model's training flag is restored when
    the iteration ends or is abandoned.
    """
    inner = getattr(model, "module", model)  # decode lives on the model itself, not on its DDP wrapper
    indices = list(range(len(dataset))) if indices is None else list(indices)
    was_training = inner.training
    inner.eval()
    try:
        # The optimised copy (folded BatchNorm, channels_last, stored bf16 weights) for fp32 and bf16;
        # fp16 (CUDA) runs the model itself under autocast.
        net = inner
        if optimize and precision in ("fp32", "bf16") and not getattr(inner, "is_exported", False):
            net = optimize_for_inference(inner, precision, device=device, kernels=kernels)
        loader = _batches(dataset, indices, batch_size, num_workers)
        for batch in tqdm(loader, desc=desc, unit="batch", disable=not progress, leave=False, dynamic_ncols=True):
            yield from predict_batch(net, batch, device, precision, decoding)
    finally:
        inner.train(was_training)


@torch.no_grad()
def predict_dataset(model: torch.nn.Module, dataset: RadarDataset, *, batch_size: int = 8, device: torch.device,
                    precision: str = "fp32", ctx: Optional[DistContext] = None, num_workers: int = 0,
                    progress: bool = False, desc: str = "predict", optimize: bool = True,
                    kernels: Union[str, KernelPlan] = "auto", decoding: Optional[Decoding] = None) -> List[Detections]:
    """Detections of every frame of ``dataset``, in its order (empty frames give empty Detections).

    With ``optimize`` (the default) an inference copy of the model runs
    (:func:`mvfan.engine.fast_inference.optimize_for_inference`: equal outputs within rounding, faster),
    its 2D networks in the layout ``kernels`` gives (a setting, or a training run's plan).

    With several ranks each runs its share (frames ``rank::world_size``) and every rank gets the
    whole list back. The model's training flag is restored afterwards.
    """
    rank, world = (ctx.rank, ctx.world_size) if ctx is not None else (0, 1)
    mine = list(iter_predictions(model, dataset, batch_size=batch_size, device=device, precision=precision,
                                 indices=range(rank, len(dataset), world), num_workers=num_workers, progress=progress,
                                 desc=desc, optimize=optimize, kernels=kernels, decoding=decoding))
    if world == 1:
        return mine
    gathered = all_gather_objects(mine, ctx)
    order = {f: i for i, f in enumerate(dataset.frame_ids)}
    return sorted((d for part in gathered for d in part), key=lambda d: order[d.frame_id])


def write_detection_files(dataset: RadarDataset, detections: Iterable[Detections], out_dir: PathLike) -> List[Path]:
    """One detection file per frame: VoD KITTI result files (camera frame) or Astyx JSON.

    ``detections`` may be a stream (:func:`iter_predictions`): each file is written as its frame
    comes, and ``out_dir/INCOMPLETE`` marks the folder until the last one is written.
    """
    return entry_of(dataset).write_detections(dataset, detections, out_dir)
