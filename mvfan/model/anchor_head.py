"""The SSD-style anchor head of SECOND / PointPillars (DESIGN.md sec. 5).

Three 1x1 convs over the backbone's map predict, for each of the K anchors of every location,
class logits, 7 box residuals (see :mod:`mvfan.model.box_coder`) and direction-bin logits.
The head is stateless: ``forward`` returns a :class:`HeadOutput`; the loss
(:mod:`mvfan.model.losses`) and decoding (:mod:`mvfan.model.postprocess`) are separate calls.

Flattening order: ``(row, col, anchor-of-location)``, the layout of
:class:`mvfan.model.anchors.AnchorGenerator`, so output ``i`` belongs to anchor ``i``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Sequence, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# Focal-loss prior (RetinaNet): every anchor starts at p(object) = 0.01, so the ~10^5
# background anchors do not swamp the first updates.
CLS_PRIOR = 0.01


@dataclass(frozen=True)
class HeadOutput:
    """Raw predictions of the anchor head for a batch.

    Attributes:
        cls_logits: (B, A_total, num_classes) classification logits (sigmoid per class).
        box_deltas: (B, A_total, box_code_size) residuals to the anchors.
        dir_logits: (B, A_total, num_dir_bins) direction-bin logits.
    """

    cls_logits: Tensor
    box_deltas: Tensor
    dir_logits: Tensor

    @property
    def batch_size(self) -> int:
        return self.cls_logits.shape[0]

    @property
    def num_anchors(self) -> int:
        return self.cls_logits.shape[1]


def _flatten(x: Tensor, per_anchor: int) -> Tensor:
    """(B, K * n, H, W) -> (B, H * W * K, n), anchors in (row, col, k) order."""
    b = x.shape[0]
    return x.permute(0, 2, 3, 1).reshape(b, -1, per_anchor)


class AnchorHead(nn.Module):
    """1x1-conv anchor head.

    Args:
        in_channels: channels of the backbone map (384 for PointPillars).
        num_classes: detection classes.
        num_anchors_per_location: K, anchors at every location (classes x rotations).
        box_code_size: residuals per anchor (7).
        num_dir_bins: direction bins (2, as SECOND).
    """

    def __init__(
        self,
        *,
        in_channels: int,
        num_classes: int,
        num_anchors_per_location: int,
        box_code_size: int = 7,
        num_dir_bins: int = 2,
    ) -> None:
        super().__init__()
        for name, value in (("in_channels", in_channels), ("num_classes", num_classes),
                            ("num_anchors_per_location", num_anchors_per_location),
                            ("box_code_size", box_code_size), ("num_dir_bins", num_dir_bins)):
            if int(value) < 1:
                raise ValueError(f"AnchorHead: {name} must be >= 1, got {value}")
        self.num_classes = int(num_classes)
        self.num_anchors_per_location = int(num_anchors_per_location)
        self.box_code_size = int(box_code_size)
        self.num_dir_bins = int(num_dir_bins)
        k = self.num_anchors_per_location
        self.conv_cls = nn.Conv2d(in_channels, k * self.num_classes, kernel_size=1)
        self.conv_box = nn.Conv2d(in_channels, k * self.box_code_size, kernel_size=1)
        self.conv_dir = nn.Conv2d(in_channels, k * self.num_dir_bins, kernel_size=1)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """OpenPCDet's init: cls bias at the focal prior, box weights N(0, 0.001) and bias 0
        (the first decoded boxes are the anchors)."""
        nn.init.constant_(self.conv_cls.bias, -math.log((1 - CLS_PRIOR) / CLS_PRIOR))
        nn.init.normal_(self.conv_box.weight, mean=0.0, std=0.001)
        nn.init.zeros_(self.conv_box.bias)

    def forward(self, feature: Union[Tensor, Sequence[Tensor]]) -> HeadOutput:
        """Predict.

        Args:
            feature: (B, C, H, W) backbone map, or the maps whose concatenation along the channels
                it is (:meth:`mvfan.model.bev_backbone.BevBackbone.forward_maps`).

        Returns:
            :class:`HeadOutput` with A_total = H * W * K, in the input's dtype.
        """
        maps = [feature] if isinstance(feature, Tensor) else list(feature)
        if all(m.dim() == 4 and m.is_contiguous(memory_format=torch.channels_last) for m in maps):
            return self._fused(maps)
        feature = maps[0] if len(maps) == 1 else torch.cat(maps, dim=1)
        cls = self.conv_cls(feature)  # (B, C, H, W) -> (B, K * num_classes, H, W)
        box = self.conv_box(feature)  # (B, C, H, W) -> (B, K * 7, H, W)
        direction = self.conv_dir(feature)  # (B, C, H, W) -> (B, K * num_dir_bins, H, W)
        return HeadOutput(
            cls_logits=_flatten(cls, self.num_classes),  # (B, H * W * K, num_classes)
            box_deltas=_flatten(box, self.box_code_size),  # (B, H * W * K, 7)
            dir_logits=_flatten(direction, self.num_dir_bins),  # (B, H * W * K, num_dir_bins)
        )

    def _fused(self, maps: List[Tensor]) -> HeadOutput:
        """The three 1x1 convs as matrix products over the pixels of channels_last maps.

        The same outputs as the convs (to float rounding), with one pass over the (wide) input
        instead of three and without oneDNN's backward of 1x1 convs with few outputs, which was
        the slowest part of a PointPillars training step (benchmarks/RESULTS.md). Over the
        backbone's maps one at a time (each with its columns of the weights) it also needs no
        concatenated map, and their gradients come back contiguous.
        """
        convs = (self.conv_cls, self.conv_box, self.conv_dir)
        weight = torch.cat([c.weight.flatten(1) for c in convs])  # (K * (classes + 7 + bins), C)
        bias = torch.cat([c.bias for c in convs])
        b, start = maps[0].shape[0], 0
        out = None
        for m in maps:  # sum_i maps_i @ W_i^T + bias, W_i the map's columns
            part = weight[:, start : start + m.shape[1]]
            start += m.shape[1]
            y = F.linear(m.permute(0, 2, 3, 1), part, bias if out is None else None)  # (B, H, W, K * (classes + 7 + bins))
            out = y if out is None else out + y
        k = self.num_anchors_per_location
        cls, box, direction = out.split([k * self.num_classes, k * self.box_code_size, k * self.num_dir_bins], dim=-1)
        return HeadOutput(
            cls_logits=cls.reshape(b, -1, self.num_classes),  # (B, H * W * K, num_classes)
            box_deltas=box.reshape(b, -1, self.box_code_size),  # (B, H * W * K, 7)
            dir_logits=direction.reshape(b, -1, self.num_dir_bins),  # (B, H * W * K, num_dir_bins)
        )
