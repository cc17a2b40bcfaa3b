"""Segment reductions over packed rows, and the frame index of packed points.

A segment is any group of rows sharing an id (a pillar, a frame). Every reduction returns one
row per segment id in ``[0, num_segments)``; a segment that no row names gives zeros. Pure torch,
differentiable w.r.t. ``values``; outputs follow the device and dtype of ``values``.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _check_index(values: Tensor, index: Tensor, num_segments: int) -> None:
    if index.dim() != 1 or index.shape[0] != values.shape[0]:
        raise ValueError(f"index must be ({values.shape[0]},) to match values {tuple(values.shape)}, got {tuple(index.shape)}")
    if index.dtype != torch.int64:
        raise ValueError(f"index must be int64, got {index.dtype}")
    if num_segments < 0:
        raise ValueError(f"num_segments must be >= 0, got {num_segments}")


def _expand_index(index: Tensor, values: Tensor) -> Tensor:
    """(N,) -> the shape of ``values`` (N, ...), for scatter along dim 0."""
    return index.view(-1, *([1] * (values.dim() - 1))).expand_as(values)


def segment_counts(index: Tensor, num_segments: int) -> Tensor:
    """Number of rows in each segment.

    Args:
        index: (N,) int64 segment id of each row, in ``[0, num_segments)``.
        num_segments: S.

    Returns:
        (S,) int64 counts.
    """
    if index.dim() != 1:
        raise ValueError(f"index must be 1-D, got shape {tuple(index.shape)}")
    # A scatter-add of ones rather than bincount: the same counts, and an operation ONNX has (mvfan.deploy).
    ones = torch.ones_like(index)  # (N,)
    return torch.zeros(num_segments, dtype=torch.int64, device=index.device).index_add_(0, index, ones)  # (S,)


def scatter_max(values: Tensor, index: Tensor, num_segments: int) -> Tensor:
    """Per-segment maximum.

    Args:
        values: (N, C) floating features (any trailing shape works).
        index: (N,) int64 segment id of each row, in ``[0, num_segments)``.
        num_segments: S.

    Returns:
        (S, C) maxima; empty segments give 0. The gradient flows to the rows holding the
        maximum (split evenly between tied rows, as torch's ``amax`` does).
    """
    _check_index(values, index, num_segments)
    out = values.new_zeros((num_segments,) + tuple(values.shape[1:]))  # (S, C)
    out = out.scatter_reduce(0, _expand_index(index, values), values, reduce="amax", include_self=False)  # (S, C)
    # include_self=False already leaves empty segments at their initial 0; the mask makes that
    # explicit and independent of the backend's choice.
    filled = segment_counts(index, num_segments) > 0  # (S,)
    return out * filled.view(-1, *([1] * (values.dim() - 1))).to(values.dtype)  # (S, C)


def scatter_mean(values: Tensor, index: Tensor, num_segments: int) -> Tensor:
    """Per-segment mean.

    Args:
        values: (N, C) floating features (any trailing shape works).
        index: (N,) int64 segment id of each row, in ``[0, num_segments)``.
        num_segments: S.

    Returns:
        (S, C) means; empty segments give 0.
    """
    _check_index(values, index, num_segments)
    total = values.new_zeros((num_segments,) + tuple(values.shape[1:])).index_add(0, index, values)  # (S, C)
    counts = segment_counts(index, num_segments).clamp_min(1).to(values.dtype)  # (S,)
    return total / counts.view(-1, *([1] * (values.dim() - 1)))  # (S, C)


def batch_index_from_offsets(offsets: Tensor, num_rows: int) -> Tensor:
    """Frame index of every packed row.

    Args:
        offsets: (B+1,) int64, ``offsets[0] == 0``, non-decreasing, ``offsets[-1] == num_rows``;
            frame b owns rows ``offsets[b]:offsets[b+1]`` (empty frames allowed).
        num_rows: N.

    Returns:
        (N,) int64 on the device of ``offsets``.
    """
    if offsets.dim() != 1 or offsets.numel() < 1:
        raise ValueError(f"offsets must be a 1-D tensor of B+1 values, got shape {tuple(offsets.shape)}")
    if offsets.dtype != torch.int64:
        raise ValueError(f"offsets must be int64, got {offsets.dtype}")
    first, last = int(offsets[0]), int(offsets[-1])
    if first != 0 or last != num_rows:
        raise ValueError(f"offsets must run from 0 to {num_rows} (the number of rows), got {first} .. {last}")
    counts = offsets[1:] - offsets[:-1]  # (B,)
    if bool((counts < 0).any()):
        raise ValueError("offsets must be non-decreasing")
    frames = torch.arange(counts.numel(), device=offsets.device)  # (B,)
    return torch.repeat_interleave(frames, counts, output_size=num_rows)  # (N,)
