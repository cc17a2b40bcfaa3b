"""PointNet++ feature propagation: inverse-distance interpolation from k nearest points."""

from __future__ import annotations

import torch
from torch import Tensor

from mvfan.ops.knn import knn_between


def three_nn_interpolate(
    query_xyz: Tensor,
    query_offsets: Tensor,
    ref_xyz: Tensor,
    ref_offsets: Tensor,
    ref_features: Tensor,
    k: int = 3,
    eps: float = 1e-8,
    block_size: int = 2048,
) -> Tensor:
    """Interpolate reference features at query points, frame by frame.

    Each query takes its k nearest reference points of the same frame with weights
    ``w = 1 / (squared_distance + eps)`` normalised to sum 1 (as PointNet++'s official
    ``three_interpolate``, whose ``three_nn`` returns squared distances). A frame with fewer
    than k reference points uses those it has; a frame with none gives zeros.

    Differentiable w.r.t. ``ref_features``; the weights are constants (the neighbour search
    carries no gradient to the positions).

    Args:
        query_xyz: (Nq, 3) float positions to interpolate at.
        query_offsets: (B+1,) int64 packed offsets of the queries.
        ref_xyz: (Nr, 3) float positions carrying features.
        ref_offsets: (B+1,) int64 packed offsets of the references (same B).
        ref_features: (Nr, C) features of the reference points.
        k: neighbours per query.
        eps: added to the squared distance, so coincident points get a finite weight.
        block_size: queries per distance block (memory bound of the search).

    Returns:
        (Nq, C) with the dtype of ``ref_features``.
    """
    if ref_features.dim() != 2 or ref_features.shape[0] != ref_xyz.shape[0]:
        raise ValueError(f"ref_features must be ({ref_xyz.shape[0]}, C), got shape {tuple(ref_features.shape)}")
    idx, sqdist, valid = knn_between(query_xyz, query_offsets, ref_xyz, ref_offsets, k, block_size)  # (Nq, k) x3
    if ref_features.shape[0] == 0:  # no reference point in any frame: idx would point nowhere
        return ref_features.new_zeros(query_xyz.shape[0], ref_features.shape[1])  # (Nq, C)
    work = torch.promote_types(ref_features.dtype, torch.float32)  # 1 / eps overflows half precision
    weight = valid.to(work) / (sqdist.to(work) + eps)  # (Nq, k)
    total = weight.sum(dim=1, keepdim=True)  # (Nq, 1), 0 where the frame has no reference point
    weight = (weight / total.clamp_min(torch.finfo(work).tiny)).to(ref_features.dtype)  # (Nq, k) rows sum to 1 or 0
    return (ref_features[idx] * weight[..., None]).sum(dim=1)  # (Nq, k, C) -> (Nq, C)
