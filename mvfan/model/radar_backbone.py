"""Radar Feature Assisted backbone: a point U-Net guided by Doppler and RCS (Sec. 3.3, DESIGN.md sec. 4).

Levels and order (``L = num_blocks``, default 3; ``d_i = 2**i * d_0``)::

    level 0: N_0 points, M_0 (N_0, d_0), positions P_0, radar features R_0
    for i in 0 .. L-1:                          # encoder: block, then downsample
        X_i     = RadarAssistedBlock_i(M_i, P_i, R_i)           (N_i, d_{i+1})
        idx     = FPS(P_i), ceil(N_i * ratio) per frame          (deterministic)
        P_{i+1}, R_{i+1}, M_{i+1} = P_i[idx], R_i[idx], X_i[idx]
    D_L = M_L                                   # deepest: ~N_0 / 8 points, 8 d_0 channels
    for i in L .. 1:                            # decoder: upsample, MLP, sum with the skip
        D_{i-1} = MLP_i(three_nn_interpolate(D_i from P_i to P_{i-1})) + M_{i-1}   (N_{i-1}, d_{i-1})
    output: D_0 (N_0, d_0)

The decoder MLP is Linear-BN-ReLU (no activation after the sum), so the output is M_0 plus a
learned correction. A Radar Assisted Block is

    X = rownorm(sigmoid(phi(M) psi(M)^T / sqrt(d))) @ theta([R, c, P - c, |P - c|]) + phi(M)
    (model.attention_logits cosine: phi(M) and psi(M) L2-normalised, times a learnable temperature)
    X <- ReLU(BN(X))

with phi, psi Linear(d_i, d_{i+1}), theta = Linear(|R| + 7, d)-BN-ReLU-Linear(d, d), d = d_{i+1}, c the
kNN centres of the level's points; the paper puts no norm after the block, we add BN + ReLU so that
the stacked residual sums keep their scale.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mvfan.model.attention import AttentionLogits
from mvfan.model.pfn import LinearBNReLU, PointBatchNorm1d
from mvfan.model.positional_map import GEOMETRY_CHANNELS, Neighbours, frame_sigmoid_attention, local_geometry
from mvfan.ops.interpolate import interpolate_features, three_nn_weights
from mvfan.ops.knn import knn
from mvfan.ops.sampling import farthest_point_sample


@dataclass(frozen=True)
class RadarLevels:
    """What the radar backbone computes from positions alone, for one batch (no learned weights).

    Attributes:
        neighbours: per encoder level i = 0 .. L-1, the kNN ``(idx, valid)`` of its points.
        samples: per level i, the (N_{i+1},) rows of level i that FPS keeps for level i + 1.
        offsets: per level i = 0 .. L, its (B+1,) frame offsets.
        interpolation: per level i, the decoder's ``(idx, weight)`` from level i + 1 to level i
            (:func:`mvfan.ops.interpolate.three_nn_weights`).
    """

    neighbours: Tuple[Neighbours, ...]
    samples: Tuple[Tensor, ...]
    offsets: Tuple[Tensor, ...]
    interpolation: Tuple[Tuple[Tensor, Tensor], ...]


class RadarAssistedBlock(nn.Module):
    """One Radar Assisted Block (Eq. encoder, before the FPS).

    Args:
        in_channels: d_i, width of M.
        radar_channels: |R|, the radar-assisted feature columns (VoD 3, Astyx 2).
        out_channels: d_{i+1} (2 d_i in the paper).
        k: kNN neighbours for the centres c.
        block_rows: rows of a frame's N x N map held at once.
        checkpoint_blocks: recompute the map's blocks in backward (bounded training memory).
        logits: ``"dot"`` (``phi(M) . psi(M) / sqrt(d)``, the paper) or ``"cosine"``
            (:mod:`mvfan.model.attention`).
    """

    def __init__(
        self,
        in_channels: int,
        radar_channels: int,
        out_channels: int,
        k: int = 16,
        block_rows: int = 1024,
        checkpoint_blocks: bool = False,
        logits: str = "dot",
    ) -> None:
        super().__init__()
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self.in_channels = in_channels
        self.radar_channels = radar_channels
        self.k = k
        self.block_rows = block_rows
        self.checkpoint_blocks = checkpoint_blocks
        self.phi = nn.Linear(in_channels, out_channels)
        self.psi = nn.Linear(in_channels, out_channels)
        self.theta = nn.Sequential(LinearBNReLU(radar_channels + GEOMETRY_CHANNELS, out_channels), nn.Linear(out_channels, out_channels))
        self.norm = PointBatchNorm1d(out_channels, eps=1e-3, momentum=0.01)
        self.logits = AttentionLogits(out_channels, logits)

    def forward(self, features: Tensor, xyz: Tensor, radar: Tensor, offsets: Optional[Tensor],
                neighbours: Optional[Neighbours] = None) -> Tensor:
        """(N, d_i) features M at (N, 3) positions with (N, |R|) radar features -> (N, d_{i+1}).

        ``neighbours``: the kNN of the points found beforehand (then ``offsets`` None means one frame).
        """
        n = xyz.shape[0]
        if features.shape != (n, self.in_channels) or radar.shape != (n, self.radar_channels):
            raise ValueError(
                f"RadarAssistedBlock expects features ({n}, {self.in_channels}) and radar ({n}, {self.radar_channels}), "
                f"got {tuple(features.shape)} and {tuple(radar.shape)}"
            )
        geometry = local_geometry(xyz, offsets, self.k, neighbours)  # (N, 7)
        value = self.theta(torch.cat([radar.to(geometry.dtype), geometry], dim=1))  # (N, |R| + 7) -> (N, d)
        query = self.phi(features)  # (N, d_i) -> (N, d)
        key = self.psi(features)  # (N, d_i) -> (N, d)
        q, k, scale = self.logits(query, key, offsets)  # (N, d), (N, d): the logits' form
        mixed = frame_sigmoid_attention(q, k, value, offsets, self.block_rows, self.checkpoint_blocks, scale)  # (N, d)
        return F.relu(self.norm(mixed + query))  # (N, d)


class RadarFeatureBackbone(nn.Module):
    """The encoder-decoder of Sec. 3.3 (levels and order in the module docstring).

    Args:
        in_channels: d_0, width of M_0 (and of the output).
        radar_channels: |R|.
        num_blocks: encoder blocks (and decoder stages); widths d_0 * 2**i.
        k: kNN neighbours in every block.
        sample_ratio: fraction of a frame's points kept by each FPS (ceil per frame).
        block_rows: rows of a frame's N x N map held at once.
        checkpoint_blocks: recompute the maps' blocks in backward (bounded training memory).
        logits: the attention logits' form in every block (:class:`RadarAssistedBlock`).
    """

    def __init__(
        self,
        in_channels: int,
        radar_channels: int,
        num_blocks: int = 3,
        k: int = 16,
        sample_ratio: float = 0.5,
        block_rows: int = 1024,
        checkpoint_blocks: bool = False,
        logits: str = "dot",
    ) -> None:
        super().__init__()
        if num_blocks < 1:
            raise ValueError(f"num_blocks must be >= 1, got {num_blocks}")
        if not 0.0 < sample_ratio <= 1.0:
            raise ValueError(f"sample_ratio must be in (0, 1], got {sample_ratio}")
        self.in_channels = in_channels
        self.radar_channels = radar_channels
        self.sample_ratio = sample_ratio
        widths = [in_channels * 2**i for i in range(num_blocks + 1)]
        self.widths = tuple(widths)
        self.blocks = nn.ModuleList(
            RadarAssistedBlock(widths[i], radar_channels, widths[i + 1], k=k, block_rows=block_rows, checkpoint_blocks=checkpoint_blocks,
                               logits=logits)
            for i in range(num_blocks)
        )
        # up[i] maps level i + 1 to level i: d_{i+1} -> d_i.
        self.up = nn.ModuleList(LinearBNReLU(widths[i + 1], widths[i]) for i in range(num_blocks))

    @torch.no_grad()
    def plan(self, xyz: Tensor, offsets: Tensor, neighbours: Optional[Neighbours] = None) -> RadarLevels:
        """The levels of the U-Net for points at (N, 3) ``xyz`` in frames ``offsets``: kNN, FPS and
        interpolation weights (``neighbours``: level 0's kNN if already found)."""
        found, samples, level_offsets, interpolation = [], [], [offsets], []
        p, off = xyz, offsets
        for i, block in enumerate(self.blocks):
            found.append(neighbours if i == 0 and neighbours is not None else knn(p, off, block.k))  # (N_i, k) x2
            idx, off_next = farthest_point_sample(p, off, ratio=self.sample_ratio)  # (N_{i+1},)
            p_next = p[idx]  # (N_{i+1}, 3)
            interpolation.append(three_nn_weights(p, off, p_next, off_next))  # (N_i, 3) x2
            samples.append(idx)
            level_offsets.append(off_next)
            p, off = p_next, off_next
        return RadarLevels(tuple(found), tuple(samples), tuple(level_offsets), tuple(interpolation))

    def forward(self, features: Tensor, xyz: Tensor, radar: Tensor, offsets: Optional[Tensor],
                levels: Optional[RadarLevels] = None) -> Tensor:
        """Run the point U-Net.

        Args:
            features: (N, d_0) float M_0.
            xyz: (N, 3) float positions P_0.
            radar: (N, |R|) float radar-assisted features R_0.
            offsets: (B+1,) int64 frame offsets (empty and one-point frames allowed); None: one
                frame, with ``levels`` given (the form of an exported graph).
            levels: :meth:`plan` of ``xyz`` computed beforehand, or None to compute it here.

        Returns:
            (N, d_0) float point features.
        """
        n = xyz.shape[0]
        if features.shape != (n, self.in_channels) or radar.shape != (n, self.radar_channels) or xyz.shape != (n, 3):
            raise ValueError(
                f"RadarFeatureBackbone expects features ({n}, {self.in_channels}), xyz ({n}, 3), radar ({n}, {self.radar_channels}); "
                f"got {tuple(features.shape)}, {tuple(xyz.shape)}, {tuple(radar.shape)}"
            )
        if levels is None:
            if offsets is None:
                raise ValueError("RadarFeatureBackbone: without offsets (one frame) the levels must be given")
            levels = self.plan(xyz, offsets)
        m, p, r = features, xyz, radar
        skips: List[Tensor] = [m]
        for i, block in enumerate(self.blocks):
            off = None if offsets is None else levels.offsets[i]
            x = block(m, p, r, off, levels.neighbours[i])  # (N_i, d_i) -> (N_i, d_{i+1})
            idx = levels.samples[i]  # (N_{i+1},) FPS
            m, p, r = x[idx], p[idx], r[idx]  # (N_{i+1}, d_{i+1}), (N_{i+1}, 3), (N_{i+1}, |R|)
            skips.append(m)
        d = skips[-1]  # (N_L, d_L)
        for i in reversed(range(len(self.blocks))):
            up = interpolate_features(d, *levels.interpolation[i])  # (N_{i+1}, d_{i+1}) -> (N_i, d_{i+1})
            d = self.up[i](up) + skips[i]  # (N_i, d_i)
        return d
