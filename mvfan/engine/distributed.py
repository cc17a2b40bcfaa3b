"""Devices and data parallelism: one process per device, started by ``torchrun`` or alone.

Under ``torchrun --nproc_per_node N -m mvfan train ...`` the environment holds ``RANK``,
``WORLD_SIZE`` and ``LOCAL_RANK``; :func:`setup` then joins the process group (NCCL on CUDA,
gloo on CPU) and every rank trains on its share of each batch. Started alone, the same code runs
with ``world_size == 1`` and never touches ``torch.distributed``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Dict, List, Optional

import torch
import torch.distributed as dist

from mvfan.errors import MvfanError

__all__ = ["DistContext", "all_gather_objects", "barrier", "mean_over_ranks", "select_device", "setup", "teardown"]


@dataclass(frozen=True)
class DistContext:
    """Where this process runs and which share of the work is its own."""

    device: torch.device
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0 logs, writes checkpoints and evaluates."""
        return self.rank == 0


def _env_int(name: str, default: int) -> int:
    text = os.environ.get(name)
    if text is None or text == "":
        return default
    try:
        return int(text)
    except ValueError:
        raise MvfanError(f"environment variable {name}={text!r}: expected an integer (as torchrun sets it)") from None


def select_device(requested: Optional[str], local_rank: int = 0) -> torch.device:
    """``requested`` (``cpu``, ``cuda``, ``cuda:1``, ``mps``) or the best available: CUDA, else CPU."""
    if requested:
        try:
            device = torch.device(requested)
        except RuntimeError:
            raise MvfanError(f"--device {requested!r}: not a device name (expected cpu, cuda, cuda:N or mps)") from None
        if device.type == "cuda":
            if not torch.cuda.is_available():
                raise MvfanError(f"--device {requested}: CUDA is not available on this machine (torch {torch.__version__})")
            if device.index is None:
                device = torch.device("cuda", local_rank)
            if device.index >= torch.cuda.device_count():
                raise MvfanError(f"--device {requested}: only {torch.cuda.device_count()} CUDA device(s) visible")
        elif device.type == "mps" and not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
            raise MvfanError(f"--device {requested}: MPS is not available on this machine")
        return device
    if torch.cuda.is_available():
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    return torch.device("cpu")


def setup(requested_device: Optional[str] = None) -> DistContext:
    """Join the ``torchrun`` process group when there is one; pick this process's device."""
    world_size = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", 0)
    device = select_device(requested_device, local_rank)
    if world_size <= 1:
        return DistContext(device=device)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    elif device.type == "cpu":
        # Processes on one machine share its cores; oversubscribing them slows every rank down.
        local_world = _env_int("LOCAL_WORLD_SIZE", world_size)
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // local_world))
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return DistContext(device=device, rank=rank, world_size=world_size, local_rank=local_rank)


def teardown(ctx: DistContext) -> None:
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()


def barrier(ctx: DistContext) -> None:
    if ctx.distributed:
        dist.barrier()


def mean_over_ranks(values: Dict[str, float], ctx: DistContext) -> Dict[str, float]:
    """Each value averaged over all ranks (every rank gets the same dict)."""
    if not ctx.distributed or not values:
        return dict(values)
    keys = sorted(values)
    device = ctx.device if ctx.device.type == "cuda" else torch.device("cpu")
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    t /= ctx.world_size
    return {k: float(v) for k, v in zip(keys, t.tolist())}


def all_gather_objects(obj: Any, ctx: DistContext) -> List[Any]:
    """Every rank's ``obj``, in rank order (picklable objects; used for detections)."""
    if not ctx.distributed:
        return [obj]
    out: List[Any] = [None] * ctx.world_size
    dist.all_gather_object(out, obj)
    return out
