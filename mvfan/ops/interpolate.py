"""PointNet++ feature propagation: inverse-distance interpolation from k nearest points.

The neighbour search and its weights (:func:`three_nn_weights`) depend on positions only; the
interpolation itself (:func:`interpolate_features`) is a gather and a weighted sum, the part a
network graph holds (mvfan.deploy exports it with the weights as inputs).
"""

from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

from mvfan.ops.knn import knn_between


def three_nn_weights(
    query_xyz: Tensor,
    query_offsets: Tensor,
    ref_xyz: Tensor,
    ref_offsets: Tensor,
    k: int = 3,
    eps: float = 1e-8,
    block_size: int = 2048,
) -> Tuple[Tensor, Tensor]:
    """Each query's k nearest reference points of the same frame and their interpolation weights.

    ``w = 1 / (squared_distance + eps)`` normalised to sum 1 (as PointNet++'s official
    ``three_interpolate``, whose ``three_nn`` returns squared distances). A frame with fewer than k
    reference points uses those it has (the other columns weigh 0); a frame with none gives a row of
    zero weights.

    Args:
        query_xyz: (Nq, 3) float positions to interpolate at.
        query_offsets: (B+1,) int64 packed offsets of the queries.
        ref_xyz: (Nr, 3) float positions carrying features.
        ref_offsets: (B+1,) int64 packed offsets of the references (same B).
        k: neighbours per query.
        eps: added to the squared distance, so coincident points get a finite weight.
        block_size: queries per distance block (memory bound of the search).

    Returns:
        ``(idx, weight)``: (Nq, k) int64 rows of ``ref_xyz`` and (Nq, k) weights, float32 or wider
        (1 / eps overflows half precision), rows summing to 1 or 0; no gradient.
    """
    idx, sqdist, valid = knn_between(query_xyz, query_offsets, ref_xyz, ref_offsets, k, block_size)  # (Nq, k) x3
    work = torch.promote_types(query_xyz.dtype, torch.float32)
    weight = valid.to(work) / (sqdist.to(work) + eps)  # (Nq, k)
    total = weight.sum(dim=1, keepdim=True)  # (Nq, 1), 0 where the frame has no reference point
    return idx, weight / total.clamp_min(torch.finfo(work).tiny)  # (Nq, k), (Nq, k)


def interpolate_features(ref_features: Tensor, idx: Tensor, weight: Tensor) -> Tensor:
    """``sum_j weight[q, j] * ref_features[idx[q, j]]``: (Nr, C) features at (Nq, k) neighbours -> (Nq, C).

    Differentiable w.r.t. ``ref_features``; the weights are rounded to its dtype first. With no
    reference point at all the result is zeros (``idx`` then points nowhere).
    """
    if ref_features.shape[0] == 0:
        return ref_features.new_zeros(idx.shape[0], ref_features.shape[1])  # (Nq, C)
    w = weight.to(ref_features.dtype)  # (Nq, k)
    return (ref_features[idx] * w[..., None]).sum(dim=1)  # (Nq, k, C) -> (Nq, C)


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

    :func:`three_nn_weights` then :func:`interpolate_features`. Differentiable w.r.t.
    ``ref_features``; the weights are constants (the neighbour search carries no gradient to the
    positions).

    Args:
        query_xyz, query_offsets, ref_xyz, ref_offsets, k, eps, block_size: as for :func:`three_nn_weights`.
        ref_features: (Nr, C) features of the reference points.

    Returns:
        (Nq, C) with the dtype of ``ref_features``.
    """
    if ref_features.dim() != 2 or ref_features.shape[0] != ref_xyz.shape[0]:
        raise ValueError(f"ref_features must be ({ref_xyz.shape[0]}, C), got shape {tuple(ref_features.shape)}")
    idx, weight = three_nn_weights(query_xyz, query_offsets, ref_xyz, ref_offsets, k, eps, block_size)
    return interpolate_features(ref_features, idx, weight)
