"""Positional encoding and the Positional Map (Sec. 3.2, Eqs. positional_encoding, map_generation, ax_loss).

``E = PE(P)`` with ``e_n = MLP([c_n, p_n - c_n, |p_n - c_n|])`` (c_n: the mean of the k nearest
same-frame points, the point itself included), then per frame

    w_ij = sigmoid(phi(e_i) . theta(e_j) / sqrt(d)),   w_ij <- w_ij / sum_j w_ij,
    M_0 = w @ F,        aux_logits = w @ psi(E),

so that ``A = sigmoid(aux_logits)`` is the paper's auxiliary output. The N x N matrix of a frame is
never held whole: :func:`frame_sigmoid_attention` builds it ``block_rows`` rows at a time; each row
is computed on its own, so the result does not depend on the block size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from mvfan.model.attention import AttentionLogits
from mvfan.model.pfn import LinearBNReLU
from mvfan.ops.knn import knn, knn_centres

GEOMETRY_CHANNELS = 7
# (idx, valid) of :func:`mvfan.ops.knn.knn`: (N, k) int64 and (N, k) bool.
Neighbours = Tuple[Tensor, Tensor]


def local_geometry(xyz: Tensor, offsets: Tensor, k: int, neighbours: Optional[Neighbours] = None) -> Tensor:
    """Local geometry of every point: ``[c, p - c, |p - c|]``.

    Args:
        xyz: (N, 3) float positions p.
        offsets: (B+1,) int64 frame offsets; neighbours come from the same frame only.
        k: neighbours, the point itself included; a frame with fewer than k points uses all of them.
        neighbours: ``knn(xyz, offsets, k)`` computed beforehand (a :class:`mvfan.model.plan.PointPlan`),
            or None to search here.

    Returns:
        (N, 7) float, dtype of ``xyz``: the kNN centre c (3), p - c (3), the Euclidean norm |p - c| (1).
    """
    if xyz.dim() != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must be (N, 3), got {tuple(xyz.shape)}")
    idx, valid = knn(xyz, offsets, k) if neighbours is None else neighbours  # (N, k), (N, k)
    centre = knn_centres(xyz, idx, valid).to(xyz.dtype)  # (N, 3)
    rel = xyz - centre  # (N, 3)
    dist = rel.square().sum(dim=1, keepdim=True).sqrt()  # (N, 1)
    return torch.cat([centre, rel, dist], dim=1)  # (N, 7)


def _logsigmoid_explicit(x: Tensor) -> Tensor:
    """``log(sigmoid(x))`` as ``min(x, 0) - log1p(exp(-|x|))``, finite for every finite x: the formula
    of torch's own kernel, written out so that an exported graph keeps it (ONNX has no LogSigmoid,
    and the exporter's ``Log(Sigmoid(x))`` gives -inf below x = -104)."""
    return torch.clamp(x, max=0.0) - torch.log1p(torch.exp(-x.abs()))


def _attention_rows(query: Tensor, key: Tensor, value: Tensor, scale: Union[float, Tensor], explicit: bool = False) -> Tensor:
    """(r, d) query rows against one frame's (n, d) keys and (n, C) values -> (r, C).

    ``sigmoid(x_j) / sum_k sigmoid(x_k)`` is computed as ``exp(s_j - m) / sum_k exp(s_k - m)`` with
    ``s = logsigmoid(x)`` and ``m`` the row maximum of ``s``: the same weights, but the divisor is at
    least 1. Taken literally, a row whose logits are all below about -104 gives 0 / 0 (NaN), and
    rows near that give infinite gradients; trained models on real Astyx frames reach such rows.
    """
    x = (query @ key.transpose(0, 1)) * scale  # (r, n)
    s = _logsigmoid_explicit(x) if explicit else F.logsigmoid(x)  # (r, n), <= 0
    w = torch.exp(s - s.amax(dim=1, keepdim=True).detach())  # (r, n) in (0, 1], 1 at each row's maximum
    acc = torch.promote_types(w.dtype, torch.float32)
    row_sum = w.sum(dim=1, keepdim=True, dtype=acc)  # (r, 1), >= 1
    # Dividing after the product equals dividing w first, with r x C instead of r x n divisions.
    out = (w @ value).to(acc) / row_sum  # (r, C)
    return out.to(torch.promote_types(w.dtype, value.dtype))


def frame_sigmoid_attention(
    query: Tensor, key: Tensor, value: Tensor, offsets: Optional[Tensor], block_rows: int = 1024, checkpoint_blocks: bool = False,
    scale: Optional[Union[float, Tensor]] = None,
) -> Tensor:
    """Per frame ``rownorm(sigmoid(scale * query @ key^T)) @ value``, built ``block_rows`` rows at a time.

    Args:
        query, key: (N, d) float.
        value: (N, C) float.
        offsets: (B+1,) int64 frame offsets; a row only sees the columns of its own frame. None:
            all rows are one frame, computed as one block (``block_rows`` is not used).
        block_rows: rows of the N x N matrix materialised at once (memory ~ block_rows x N_frame).
        checkpoint_blocks: while autograd records, recompute each block in backward instead of
            keeping its (block_rows, N_frame) matrices (training memory bounded like inference).
        scale: the logits' factor; None: ``1 / sqrt(d)`` (the paper). A 0-d tensor (a learnable
            temperature, :class:`mvfan.model.attention.AttentionLogits`) takes gradients.

    Returns:
        (N, C) float; every row's weights sum to 1 over its frame. Same values for any block size.
    """
    if block_rows < 1:
        raise ValueError(f"block_rows must be >= 1, got {block_rows}")
    if scale is None:
        scale = 1.0 / math.sqrt(query.shape[1])
    if offsets is None:
        # One frame, one block: the form of an exported graph (mvfan.deploy), whose point count is symbolic.
        return _attention_rows(query, key, value, scale, explicit=True)  # (N, C)
    recompute = checkpoint_blocks and torch.is_grad_enabled()
    bounds = offsets.tolist()
    blocks = []
    for b in range(len(bounds) - 1):
        start, end = bounds[b], bounds[b + 1]
        k_frame, v_frame = key[start:end], value[start:end]  # (n, d), (n, C)
        for r0 in range(start, end, block_rows):
            q = query[r0 : min(r0 + block_rows, end)]  # (r, d)
            if recompute:
                blocks.append(checkpoint(_attention_rows, q, k_frame, v_frame, scale, use_reentrant=False))  # (r, C)
            else:
                blocks.append(_attention_rows(q, k_frame, v_frame, scale))  # (r, C)
    if not blocks:
        return value.new_zeros((0, value.shape[1]))
    return torch.cat(blocks, dim=0)  # (N, C)


class PositionalEncoding(nn.Module):
    """``e_n = MLP([c_n, p_n - c_n, |p_n - c_n|])``: Linear(7, hidden)-BN-ReLU, then Linear(hidden, out).

    Args:
        out_channels: d, the width of E.
        hidden: width of the hidden layer.
        k: kNN neighbours for the centre c_n (fewer in frames with fewer points).
    """

    def __init__(self, out_channels: int = 64, hidden: int = 64, k: int = 16) -> None:
        super().__init__()
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self.k = k
        self.hidden = LinearBNReLU(GEOMETRY_CHANNELS, hidden)
        self.out = nn.Linear(hidden, out_channels)

    def forward(self, xyz: Tensor, offsets: Optional[Tensor], neighbours: Optional[Neighbours] = None) -> Tensor:
        """(N, 3) positions and (B+1,) offsets (or the kNN ``neighbours`` found beforehand) -> (N, out_channels) encoding E."""
        geometry = local_geometry(xyz, offsets, self.k, neighbours)  # (N, 7)
        return self.out(self.hidden(geometry))  # (N, 7) -> (N, hidden) -> (N, d)


@dataclass(frozen=True)
class PositionalMapOutput:
    """Output of :class:`PositionalMap`.

    Attributes:
        features: (N, feature_channels) float, M_0 = w @ F (or ``F + gamma * (w @ F)`` with the residual).
        aux_logits: (N, 2) float, ``w @ psi(E)``; columns (background, foreground). The paper's
            A is ``sigmoid(aux_logits)``; the focal loss applies the sigmoid itself.
    """

    features: Tensor
    aux_logits: Tensor


class PositionalMap(nn.Module):
    """The Positional Map: re-weights point features by a learned per-frame N x N map.

    Args:
        feature_channels: width of F = concat(F_cyl, F_bev) (128 by default).
        d: width of the positional encoding and of phi, theta.
        k: kNN neighbours of the positional encoding.
        block_rows: rows of a frame's N x N map held at once.
        checkpoint_blocks: recompute the map's blocks in backward (bounded training memory).
        logits: ``"dot"`` (``phi(e_i) . theta(e_j) / sqrt(d)``, the paper) or ``"cosine"`` (bounded,
            a learnable temperature; :mod:`mvfan.model.attention`).
        residual: ``M_0 = F + gamma * (w @ F)`` with a learnable scalar gamma starting at 0, instead
            of the paper's ``M_0 = w @ F`` (which, uniform at initialisation, averages every point's
            features into the frame mean).
    """

    def __init__(
        self, feature_channels: int = 128, d: int = 64, k: int = 16, block_rows: int = 1024, checkpoint_blocks: bool = False,
        logits: str = "dot", residual: bool = False,
    ) -> None:
        super().__init__()
        self.feature_channels = feature_channels
        self.block_rows = block_rows
        self.checkpoint_blocks = checkpoint_blocks
        self.encoding = PositionalEncoding(out_channels=d, hidden=d, k=k)
        self.phi = nn.Linear(d, d)
        self.theta = nn.Linear(d, d)
        self.psi = nn.Linear(d, 2)
        self.logits = AttentionLogits(d, logits)
        self.residual = residual
        if residual:
            self.gamma = nn.Parameter(torch.zeros(()))

    def forward(self, xyz: Tensor, features: Tensor, offsets: Optional[Tensor],
                neighbours: Optional[Neighbours] = None) -> PositionalMapOutput:
        """Re-weight the multi-view point features.

        Args:
            xyz: (N, 3) float positions, radar frame.
            features: (N, feature_channels) float, concat(F_cyl, F_bev) in the caller's order.
            offsets: (B+1,) int64 frame offsets; None: one frame (with ``neighbours`` given).
            neighbours: ``knn(xyz, offsets, k)`` found beforehand, or None to search here.
        """
        if features.shape != (xyz.shape[0], self.feature_channels):
            raise ValueError(f"features must be ({xyz.shape[0]}, {self.feature_channels}), got {tuple(features.shape)}")
        e = self.encoding(xyz, offsets, neighbours)  # (N, 3) -> (N, d)
        value = torch.cat([features.to(e.dtype), self.psi(e).to(e.dtype)], dim=1)  # (N, F + 2)
        query, key, scale = self.logits(self.phi(e), self.theta(e), offsets)  # (N, d), (N, d)
        mixed = frame_sigmoid_attention(query, key, value, offsets, self.block_rows, self.checkpoint_blocks, scale)  # (N, F + 2)
        out = mixed[:, : self.feature_channels]  # (N, F)
        if self.residual:
            out = features.to(out.dtype) + self.gamma.to(out.dtype) * out
        return PositionalMapOutput(features=out, aux_logits=mixed[:, self.feature_channels :])
