"""Farthest point sampling over the frames of a packed batch, all frames at once."""

from __future__ import annotations

import math
from typing import Tuple

import numpy as np
import torch
from torch import Tensor

from mvfan.ops.scatter import batch_index_from_offsets


def num_samples(num_points: int, ratio: float) -> int:
    """Points FPS keeps of a frame of ``num_points``: ``ceil(num_points * ratio)``.

    The product is rounded to 9 decimals first so that float noise (10 * 0.3 =
    3.0000000000000004) does not add a point.
    """
    return math.ceil(round(num_points * ratio, 9))


def farthest_point_sample(xyz: Tensor, offsets: Tensor, ratio: float = 0.5) -> Tuple[Tensor, Tensor]:
    """Farthest point sampling within each frame.

    Frame b keeps ``num_samples(n_b, ratio)`` points (0 for an empty frame). Each frame starts
    at its first point, then repeatedly takes the point with the largest squared Euclidean
    distance to the points taken so far (ties: the lowest index). Deterministic. On the CPU each
    frame runs a NumPy loop; on other devices the frames are padded to (B, n_max) and advanced
    together, one step per sample of the largest frame. Both give the same indices.

    Args:
        xyz: (N, 3) float positions of the packed batch.
        offsets: (B+1,) int64 packed offsets.
        ratio: fraction of each frame's points to keep, in (0, 1].

    Returns:
        ``(index, new_offsets)``: (M,) int64 global row indices, frame by frame, each frame's in
        selection order; (B+1,) int64 offsets of the sampled batch.
    """
    if xyz.dim() != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must be (N, 3), got shape {tuple(xyz.shape)}")
    if not 0.0 < ratio <= 1.0:
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    device = xyz.device
    offsets = offsets.to(device)
    batch = batch_index_from_offsets(offsets, xyz.shape[0])  # (N,) validates the offsets
    counts_list = (offsets[1:] - offsets[:-1]).tolist()
    keep_list = [num_samples(n, ratio) for n in counts_list]
    batch_size, n_max, m_max = len(counts_list), max(counts_list, default=0), max(keep_list, default=0)
    keep = torch.tensor(keep_list, dtype=torch.int64, device=device)  # (B,)
    new_offsets = torch.zeros(batch_size + 1, dtype=torch.int64, device=device)  # (B+1,)
    new_offsets[1:] = torch.cumsum(keep, 0)
    if m_max == 0:
        return torch.zeros(0, dtype=torch.int64, device=device), new_offsets

    if device.type == "cpu":
        # On the CPU a NumPy loop per frame: the same arithmetic with a fraction of torch's per-op overhead.
        work = np.float64 if xyz.dtype == torch.float64 else np.float32
        points = xyz.detach().to(torch.float64 if work is np.float64 else torch.float32).numpy()
        starts = offsets.tolist()
        parts = [_fps_numpy(points[starts[b] : starts[b + 1]], keep_list[b]) + starts[b] for b in range(batch_size) if keep_list[b]]
        return torch.from_numpy(np.concatenate(parts)), new_offsets
    with torch.no_grad():
        local = torch.arange(xyz.shape[0], device=device) - offsets[batch]  # (N,) row within its frame
        selected = _fps_padded(xyz, batch * n_max + local, batch_size, n_max, m_max)  # (B, m_max)
        taken = torch.arange(m_max, device=device)[None, :] < keep[:, None]  # (B, m_max)
        index = (selected + offsets[:-1, None])[taken]  # (M,) frame by frame, selection order
    return index, new_offsets


def _fps_numpy(points: np.ndarray, m: int) -> np.ndarray:
    """(m,) int64 local FPS indices of one frame's (n, 3) points; the rules of :func:`_fps_padded`."""
    x, y, z = (np.ascontiguousarray(points[:, i]) for i in range(3))
    min_dist = np.full(points.shape[0], np.inf, dtype=points.dtype)  # (n,)
    d, t = np.empty_like(min_dist), np.empty_like(min_dist)
    selected = np.empty(m, dtype=np.int64)
    current = 0
    for step in range(m):
        selected[step] = current
        min_dist[current] = -1.0  # taken: below every distance
        if step + 1 == m:
            break
        # (x - cx)^2 + (y - cy)^2 + (z - cz)^2, summed left to right as the torch path does
        np.subtract(x, x[current], out=d)
        np.multiply(d, d, out=d)
        np.subtract(y, y[current], out=t)
        np.multiply(t, t, out=t)
        np.add(d, t, out=d)
        np.subtract(z, z[current], out=t)
        np.multiply(t, t, out=t)
        np.add(d, t, out=d)
        np.minimum(min_dist, d, out=min_dist)
        current = int(np.argmax(min_dist))  # first maximum = lowest index
    return selected


def _fps_padded(xyz: Tensor, flat_row: Tensor, batch_size: int, n_max: int, m_max: int) -> Tensor:
    """(B, m_max) int64 local indices of m_max FPS steps in every frame at once.

    Args:
        xyz: (N, 3) packed positions.
        flat_row: (N,) int64 ``frame * n_max + row_in_frame`` of each point.
    Frames with fewer samples run on; their extra steps are dropped by the caller.
    """
    device = xyz.device
    work = torch.promote_types(xyz.dtype, torch.float32)
    padded = xyz.new_zeros(batch_size * n_max, 3, dtype=work).index_copy_(0, flat_row, xyz.to(work))  # (B*n_max, 3)
    by_axis = padded.view(batch_size, n_max, 3).transpose(1, 2).contiguous()  # (B, 3, n_max)
    # Padding sits at -inf so it is never farthest; a taken point goes to -1, below every
    # distance, so duplicates of taken points (distance 0) are still taken before repeats.
    min_dist = torch.full((batch_size, n_max), -math.inf, dtype=work, device=device)  # (B, n_max)
    min_dist.view(-1)[flat_row] = math.inf
    frame_base = torch.arange(batch_size, device=device) * n_max  # (B,)
    current = torch.zeros(batch_size, dtype=torch.int64, device=device)  # (B,) start: first point
    diff = torch.empty_like(by_axis)  # (B, 3, n_max)
    dist = torch.empty_like(min_dist)  # (B, n_max)
    steps = []
    # A handful of small ops per step, preallocated: the loop is bound by per-op overhead.
    for step in range(m_max):
        steps.append(current)
        min_dist.scatter_(1, current[:, None], -1.0)
        if step + 1 == m_max:
            break
        centre = padded.index_select(0, current + frame_base)  # (B, 3)
        torch.sub(by_axis, centre[:, :, None], out=diff)  # (B, 3, n_max)
        diff.square_()
        torch.add(diff[:, 0], diff[:, 1], out=dist)  # (B, n_max) squared distances, summed x + y + z
        dist.add_(diff[:, 2])
        torch.minimum(min_dist, dist, out=min_dist)  # taken points stay at -1, padding at -inf
        current = torch.argmax(min_dist, dim=1)  # (B,) first maximum = lowest index
    return torch.stack(steps, dim=1)  # (B, m_max)
