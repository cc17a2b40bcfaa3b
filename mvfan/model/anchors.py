"""Anchor boxes on the detection head's feature map (DESIGN.md sec. 5).

Layout (shared with :class:`mvfan.model.anchor_head.AnchorHead`): anchors are ordered
``(row, col, class, rotation)`` in row-major order. Rows index x cells and columns index y
cells, as the BEV canvas ``(B, C, nx, ny)`` of this project. Anchor ``k`` of a location
(``k = class * num_rotations + rotation``) therefore has flat index ``(row * W + col) * K + k``
with ``K = num_classes * num_rotations``.

Anchor centres sit at the centres of the feature-map cells: a feature cell covers
``feature_stride`` grid cells along x and y. The anchor z is the configured z of the box's
geometric centre per class (not its bottom).
"""

from __future__ import annotations

import math
from typing import Sequence, Tuple, Union

import torch
from torch import Tensor

from mvfan.structures import BOX_DIM, GridSpec, wrap_angle


class AnchorGenerator:
    """Per-class anchors at every cell of the head's feature map.

    Args:
        grid: the BEV GridSpec (axes x, y, z) of the canvas the backbone sees.
        feature_stride: stride of the head's feature map w.r.t. that canvas (2 for PointPillars).
        sizes: one ``(l, w, h)`` in metres per class, in the order of the head's classes.
        z_centres: one z (metres, radar frame) of the anchor's geometric centre per class.
        rotations: anchor yaws in radians, the same for every class.
    """

    def __init__(
        self,
        *,
        grid: GridSpec,
        feature_stride: int,
        sizes: Sequence[Sequence[float]],
        z_centres: Sequence[float],
        rotations: Sequence[float] = (0.0, math.pi / 2),
    ) -> None:
        sizes_t = tuple(tuple(float(v) for v in s) for s in sizes)
        if not sizes_t or any(len(s) != 3 or min(s) <= 0 for s in sizes_t):
            raise ValueError(f"AnchorGenerator: sizes must be one positive (l, w, h) per class, got {sizes}")
        if len(z_centres) != len(sizes_t):
            raise ValueError(f"AnchorGenerator: {len(sizes_t)} anchor sizes but {len(z_centres)} z_centres {list(z_centres)}")
        if len(rotations) == 0:
            raise ValueError("AnchorGenerator: rotations must not be empty")
        if int(feature_stride) < 1:
            raise ValueError(f"AnchorGenerator: feature_stride must be a positive integer, got {feature_stride}")
        self.grid = grid
        self.feature_stride = int(feature_stride)
        self.sizes: Tuple[Tuple[float, float, float], ...] = sizes_t  # type: ignore[assignment]
        self.z_centres: Tuple[float, ...] = tuple(float(z) for z in z_centres)
        self.rotations: Tuple[float, ...] = tuple(float(r) for r in rotations)

    @property
    def num_classes(self) -> int:
        return len(self.sizes)

    @property
    def num_rotations(self) -> int:
        return len(self.rotations)

    @property
    def num_anchors_per_location(self) -> int:
        """K = num_classes * num_rotations."""
        return self.num_classes * self.num_rotations

    @property
    def feature_hw(self) -> Tuple[int, int]:
        """(H, W) = (ceil(nx / stride), ceil(ny / stride)): the feature map the head should see."""
        nx, ny = self.grid.shape[0], self.grid.shape[1]
        s = self.feature_stride
        return (-(-nx // s), -(-ny // s))

    def _check_hw(self, feature_hw: Sequence[int]) -> Tuple[int, int]:
        hw = (int(feature_hw[0]), int(feature_hw[1]))
        if hw != self.feature_hw:
            raise ValueError(
                f"AnchorGenerator: feature map {hw} does not match the grid {self.grid.shape[:2]} at stride "
                f"{self.feature_stride} (expected {self.feature_hw})"
            )
        return hw

    def classes_per_location(self, device: Union[str, torch.device] = "cpu") -> Tensor:
        """(K,) int64 class index of each anchor of one location."""
        return torch.arange(self.num_classes, device=device).repeat_interleave(self.num_rotations)

    def anchor_classes(self, feature_hw: Sequence[int], device: Union[str, torch.device] = "cpu") -> Tensor:
        """(H * W * K,) int64 class index of every anchor, in the layout of :meth:`anchors`."""
        h, w = self._check_hw(feature_hw)
        return self.classes_per_location(device).repeat(h * w)

    def anchors(
        self,
        feature_hw: Sequence[int],
        device: Union[str, torch.device] = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> Tensor:
        """All anchors of a feature map.

        Args:
            feature_hw: (H, W) of the head's feature map; must equal :attr:`feature_hw`.

        Returns:
            (H * W * K, 7) boxes ``(x, y, z, l, w, h, yaw)`` in the radar frame, layout
            ``(row, col, class, rotation)`` row-major.
        """
        h, w = self._check_hw(feature_hw)
        s = self.feature_stride
        cell_x, cell_y = self.grid.cell_size[0] * s, self.grid.cell_size[1] * s
        # Centres computed in float64, then cast: keeps far cells exact to the dtype's rounding.
        xs = self.grid.lower[0] + (torch.arange(h, dtype=torch.float64, device=device) + 0.5) * cell_x  # (H,)
        ys = self.grid.lower[1] + (torch.arange(w, dtype=torch.float64, device=device) + 0.5) * cell_y  # (W,)
        k = self.num_anchors_per_location
        per_loc = torch.zeros(k, BOX_DIM, dtype=torch.float64, device=device)  # (K, 7)
        sizes = torch.tensor(self.sizes, dtype=torch.float64, device=device)  # (C, 3)
        z = torch.tensor(self.z_centres, dtype=torch.float64, device=device)  # (C,)
        rot = wrap_angle(torch.tensor(self.rotations, dtype=torch.float64, device=device))  # (R,)
        per_loc[:, 2] = z.repeat_interleave(self.num_rotations)
        per_loc[:, 3:6] = sizes.repeat_interleave(self.num_rotations, dim=0)
        per_loc[:, 6] = rot.repeat(self.num_classes)
        out = per_loc.expand(h, w, k, BOX_DIM).clone()  # (H, W, K, 7)
        out[..., 0] = xs.view(h, 1, 1)
        out[..., 1] = ys.view(1, w, 1)
        return out.reshape(h * w * k, BOX_DIM).to(dtype)  # (H * W * K, 7)
