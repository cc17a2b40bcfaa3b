"""k nearest neighbours within each frame of a packed batch, in bounded memory.

Squared Euclidean distances are computed in float64 (see :func:`_block_sqdist`) over row
blocks of at most ``block_size`` queries against one frame's reference points: memory is
O(block_size * n_frame), never O(N^2) over the batch. Neighbours come in ascending distance, ties broken by the lower
index. The search itself is not differentiable (it returns indices and detached distances).
"""

from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

from mvfan.ops.scatter import batch_index_from_offsets


def _check_packed(xyz: Tensor, offsets: Tensor, what: str) -> None:
    if xyz.dim() != 2 or xyz.shape[1] != 3:
        raise ValueError(f"{what} must be (N, 3), got shape {tuple(xyz.shape)}")
    batch_index_from_offsets(offsets, xyz.shape[0])  # validates the offsets


def _block_sqdist(query: Tensor, ref: Tensor) -> Tensor:
    """(Q, R) float64 squared distances between (Q, 3) and (R, 3) points.

    ``|q|^2 + |r|^2 - 2 q.r`` in float64: one matrix product instead of three (Q, R) difference
    passes; float64 keeps the cancellation error (~1e-12 m^2 at 100 m) far below float32's
    resolution, and is exact for small integer coordinates, so exact ties stay ties.
    """
    query, ref = query.to(torch.float64), ref.to(torch.float64)
    ones_q, ones_r = query.new_ones(query.shape[0], 1), ref.new_ones(ref.shape[0], 1)
    # One product does it all: [q, |q|^2, 1] . [-2 r, 1, |r|^2] = |q|^2 + |r|^2 - 2 q.r
    query_aug = torch.cat([query, (query * query).sum(dim=1, keepdim=True), ones_q], dim=1)  # (Q, 5)
    ref_aug = torch.cat([-2.0 * ref, ones_r, (ref * ref).sum(dim=1, keepdim=True)], dim=1)  # (R, 5)
    return query_aug @ ref_aug.T  # (Q, R)


def _lowest_tied(dist: Tensor, k: int) -> Tensor:
    """(Q, k) ascending columns of the k smallest entries per row, taking the lowest columns of
    a tie group that straddles the k-th place (a full pass over the rows; used only then)."""
    dist = dist.nan_to_num(nan=float("inf"))  # (Q, R) NaN never equals the k-th value
    kth = torch.topk(dist, k, dim=1, largest=False, sorted=True).values[:, -1:]  # (Q, 1)
    below = dist < kth  # (Q, R)
    at = dist == kth  # (Q, R)
    need = k - below.sum(dim=1, keepdim=True)  # (Q, 1)
    chosen = below | (at & (torch.cumsum(at, dim=1) <= need))  # (Q, R) exactly k per row
    return torch.nonzero(chosen)[:, 1].view(-1, k)  # (Q, k)


def _smallest_k(dist: Tensor, k: int) -> Tensor:
    """(Q, k) columns of the k smallest entries per row of (Q, R) ``dist``, k <= R: ascending
    value, ties broken by the lower column (exactly, also when a tie straddles the k-th place)."""
    take = min(k + 1, dist.shape[1])
    values, cols = torch.topk(dist, take, dim=1, largest=False, sorted=True)  # (Q, take)
    cols = cols[:, :k].clone()  # (Q, k)
    if take > k:
        # topk's set is the unique answer unless the k-th and (k+1)-th values tie.
        straddle = torch.nonzero(values[:, k - 1] == values[:, k])[:, 0]  # (T,)
        if straddle.numel():
            cols[straddle] = _lowest_tied(dist[straddle], k)
    cols = torch.sort(cols, dim=1).values  # (Q, k) ascending column
    order = torch.sort(torch.gather(dist, 1, cols), dim=1, stable=True).indices  # (Q, k)
    return torch.gather(cols, 1, order)  # (Q, k) ascending distance, then column


def knn_between(
    query_xyz: Tensor,
    query_offsets: Tensor,
    ref_xyz: Tensor,
    ref_offsets: Tensor,
    k: int,
    block_size: int = 2048,
) -> Tuple[Tensor, Tensor, Tensor]:
    """For every query point, its k nearest reference points of the same frame.

    Args:
        query_xyz: (Nq, 3) float query positions.
        query_offsets: (B+1,) int64 packed offsets of the queries.
        ref_xyz: (Nr, 3) float reference positions.
        ref_offsets: (B+1,) int64 packed offsets of the references (same B).
        k: neighbours per query (>= 1).
        block_size: queries per distance block.

    Returns:
        ``(idx, sqdist, valid)``: (Nq, k) int64 global row indices into ``ref_xyz``, (Nq, k)
        squared distances (dtype of ``query_xyz``, detached) and (Nq, k) bool. When the query's
        frame holds n_ref < k references, the first n_ref columns are valid and the rest repeat
        column 0 with ``valid == False``. When it holds none, ``idx`` is 0, ``sqdist`` 0 and
        ``valid`` False for the whole row.
    """
    return _knn_blocks(query_xyz, query_offsets, ref_xyz, ref_offsets, k, block_size, self_first=False)


def _knn_blocks(
    query_xyz: Tensor,
    query_offsets: Tensor,
    ref_xyz: Tensor,
    ref_offsets: Tensor,
    k: int,
    block_size: int,
    self_first: bool,
) -> Tuple[Tensor, Tensor, Tensor]:
    """:func:`knn_between`; with ``self_first`` the queries are the references and each query
    is its own first neighbour (also when another point shares its position)."""
    _check_packed(query_xyz, query_offsets, "query_xyz")
    _check_packed(ref_xyz, ref_offsets, "ref_xyz")
    if query_offsets.numel() != ref_offsets.numel():
        raise ValueError(f"query and ref batches differ: {query_offsets.numel() - 1} vs {ref_offsets.numel() - 1} frames")
    if k < 1 or block_size < 1:
        raise ValueError(f"k and block_size must be >= 1, got k={k}, block_size={block_size}")
    device = query_xyz.device
    num_query = query_xyz.shape[0]
    idx = torch.zeros(num_query, k, dtype=torch.int64, device=device)  # (Nq, k)
    sqdist = torch.zeros(num_query, k, dtype=torch.float64, device=device)  # (Nq, k)
    valid = torch.zeros(num_query, k, dtype=torch.bool, device=device)  # (Nq, k)
    q_off, r_off = query_offsets.tolist(), ref_offsets.tolist()
    with torch.no_grad():
        for b in range(len(q_off) - 1):
            q0, q1, r0, r1 = q_off[b], q_off[b + 1], r_off[b], r_off[b + 1]
            if q1 == q0 or r1 == r0:
                continue
            ref = ref_xyz[r0:r1]  # (R, 3)
            kk = min(k, r1 - r0)
            for s in range(q0, q1, block_size):
                e = min(s + block_size, q1)
                dist = _block_sqdist(query_xyz[s:e], ref)  # (Q, R)
                if self_first:  # a query is its own first neighbour, even with duplicates
                    rows = torch.arange(e - s, device=device)
                    dist[rows, rows + (s - q0)] = -1.0
                cols = _smallest_k(dist, kk)  # (Q, kk)
                near = torch.gather(dist, 1, cols).clamp_min_(0.0)  # (Q, kk)
                idx[s:e, :kk] = cols + r0
                idx[s:e, kk:] = cols[:, :1] + r0
                sqdist[s:e, :kk] = near
                sqdist[s:e, kk:] = near[:, :1]
                valid[s:e, :kk] = True
    return idx, sqdist.to(query_xyz.dtype), valid


def knn(xyz: Tensor, offsets: Tensor, k: int, block_size: int = 2048) -> Tuple[Tensor, Tensor]:
    """The k nearest points of the same frame, the point itself first.

    Args:
        xyz: (N, 3) float positions of the packed batch.
        offsets: (B+1,) int64 packed offsets.
        k: neighbours per point, the point itself included.
        block_size: queries per distance block.

    Returns:
        ``(idx, valid)``: (N, k) int64 global indices in ascending distance (ties: lower index;
        column 0 is the point itself) and (N, k) bool. In a frame of n < k points the first n
        columns are valid and the rest hold the point's own index with ``valid == False``.
    """
    idx, _, valid = _knn_blocks(xyz, offsets, xyz, offsets, k, block_size, self_first=True)
    return idx, valid


def knn_centres(xyz: Tensor, idx: Tensor, valid: Tensor) -> Tensor:
    """Mean position of each point's valid neighbours (differentiable w.r.t. ``xyz``).

    Args:
        xyz: (N, 3) positions.
        idx: (N, k) int64 neighbour indices from :func:`knn`.
        valid: (N, k) bool neighbour mask.

    Returns:
        (N, 3); 0 for a row without valid neighbours.
    """
    weight = valid.to(xyz.dtype)  # (N, k)
    total = (xyz[idx] * weight[..., None]).sum(dim=1)  # (N, k, 3) -> (N, 3)
    return total / weight.sum(dim=1, keepdim=True).clamp_min(1.0)  # (N, 3)
