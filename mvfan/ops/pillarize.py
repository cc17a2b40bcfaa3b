"""Pillars of packed points on a GridSpec, and the dense canvas (pseudo-image) they scatter to.

A pillar is one occupied grid cell of one frame. The grid has a singleton axis (z for the BEV
grid, rho for the cylinder grid); the canvas is the plane of the other two axes:

* the collapsed axis is the **last** axis with a single cell;
* canvas rows follow the first remaining axis, canvas columns the second, in axis order.

So the BEV grid (x, y, z) of shape (nx, ny, 1) gives a canvas (H, W) = (nx, ny), row = x cell,
column = y cell; the cylinder grid (rho, phi, z) of shape (1, nphi, nz) gives (nphi, nz).
Because the collapsed axis has one cell, a pillar owns exactly one canvas pixel of its frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import torch
from torch import Tensor

from mvfan.ops.scatter import batch_index_from_offsets, segment_counts
from mvfan.structures import GridSpec


def canvas_axes(grid: GridSpec) -> Tuple[int, int]:
    """The grid axes ``(row_axis, col_axis)`` of the canvas (see the module docstring).

    Raises:
        ValueError: when no axis of the grid has a single cell.
    """
    singleton = [axis for axis, n in enumerate(grid.shape) if n == 1]
    if not singleton:
        raise ValueError(
            f"grid {grid.axis_names} of shape {grid.shape} has no single-cell axis to collapse into a canvas"
        )
    rows, cols = [axis for axis in range(3) if axis != singleton[-1]]
    return rows, cols


@dataclass(frozen=True)
class Pillars:
    """The occupied cells of a packed batch and the pillar of every point.

    Pillar ids are ordered by (frame, flat cell index), so the pillars of frame b are a
    contiguous, cell-sorted block.

    Attributes:
        point_pillar: (N,) int64 pillar id of each point, in ``[0, P)``.
        pillar_batch: (P,) int64 frame of each pillar.
        pillar_cell: (P, 3) int64 cell index of each pillar along the grid's three axes.
        point_keep: (N,) bool, False for the points beyond ``max_points_per_pillar`` in their
            pillar (the first points in packed order are kept).
        kept_rows: (K,) int64, the rows where ``point_keep`` is True, ascending (indexing by it
            rather than by the mask keeps the kept count a plain size in an exported graph).
        batch_size: B.
        grid: the grid the pillars live on.
    """

    point_pillar: Tensor
    pillar_batch: Tensor
    pillar_cell: Tensor
    point_keep: Tensor
    kept_rows: Tensor
    batch_size: int
    grid: GridSpec

    @property
    def num_pillars(self) -> int:
        return self.pillar_batch.shape[0]

    @property
    def num_points(self) -> int:
        return self.point_pillar.shape[0]

    @property
    def canvas_hw(self) -> Tuple[int, int]:
        """(H, W) of the canvas: the cell counts of the row and column axes."""
        rows, cols = canvas_axes(self.grid)
        return self.grid.shape[rows], self.grid.shape[cols]

    @property
    def pillar_rc(self) -> Tensor:
        """(P, 2) int64 canvas (row, column) of each pillar."""
        rows, cols = canvas_axes(self.grid)
        return self.pillar_cell[:, [rows, cols]]  # (P, 2)

    def pillar_pixel(self) -> Tensor:
        """(P,) int64 flat pixel ``row * W + column`` of each pillar within its frame's canvas."""
        _, width = self.canvas_hw
        rc = self.pillar_rc  # (P, 2)
        return rc[:, 0] * width + rc[:, 1]  # (P,)


def pillarize(coords: Tensor, offsets: Tensor, grid: GridSpec, max_points_per_pillar: int = 10) -> Pillars:
    """Group packed points into pillars (occupied cells of each frame).

    Every point is assigned: callers crop to the range first. Cells come from the clamped
    ``grid.cell_index``, so a point on the upper bound (phi = pi exactly) or a float step
    beyond it takes the last cell. Deterministic.

    Args:
        coords: (N, 3) float coordinates along the grid's axes (x, y, z or rho, phi, z).
        offsets: (B+1,) int64 packed-batch offsets; frame b owns rows ``offsets[b]:offsets[b+1]``.
        grid: the grid.
        max_points_per_pillar: points kept per pillar, in packed order (the rest get
            ``point_keep == False`` but still have a pillar id).

    Returns:
        The :class:`Pillars`.
    """
    if coords.dim() != 2 or coords.shape[1] != 3:
        raise ValueError(f"coords must be (N, 3), got shape {tuple(coords.shape)}")
    if max_points_per_pillar < 1:
        raise ValueError(f"max_points_per_pillar must be >= 1, got {max_points_per_pillar}")
    num_points = coords.shape[0]
    offsets = offsets.to(coords.device)
    batch = batch_index_from_offsets(offsets, num_points)  # (N,)
    cell, _ = grid.cell_index(coords)  # (N, 3) clamped into the grid
    key = batch * grid.num_cells + grid.flat_index(cell)  # (N,) unique per (frame, cell)
    keys, point_pillar = torch.unique(key, sorted=True, return_inverse=True)  # (P,), (N,) in [0, P)
    num_pillars = keys.numel()
    counts = segment_counts(point_pillar, num_pillars)  # (P,)
    starts = torch.cumsum(counts, 0) - counts  # (P,) first position of each pillar in sorted order
    order = torch.sort(point_pillar, stable=True).indices  # (N,) points grouped by pillar, packed order kept
    rank = torch.empty_like(point_pillar)  # (N,)
    rank[order] = torch.arange(num_points, device=coords.device) - starts[point_pillar[order]]
    first = order[starts]  # (P,) the first point of each pillar
    keep = rank < max_points_per_pillar  # (N,)
    return Pillars(
        point_pillar=point_pillar,
        pillar_batch=batch[first],  # (P,)
        pillar_cell=cell[first],  # (P, 3)
        point_keep=keep,  # (N,)
        kept_rows=torch.nonzero(keep).view(-1),  # (K,)
        batch_size=offsets.numel() - 1,
        grid=grid,
    )


def scatter_to_canvas(pillar_features: Tensor, pillars: Pillars, channels_last: bool = False) -> Tensor:
    """Dense canvas of pillar features, zeros at empty pixels (differentiable).

    Args:
        pillar_features: (P, C) features of each pillar.
        pillars: the pillars.
        channels_last: lay the canvas out channels_last in memory (each pillar's C values are then
            one contiguous write, and channels_last convolutions need no conversion).

    Returns:
        (B, C, H, W) canvas with the dtype and device of ``pillar_features``.
    """
    if pillar_features.dim() != 2 or pillar_features.shape[0] != pillars.num_pillars:
        raise ValueError(f"pillar_features must be ({pillars.num_pillars}, C), got shape {tuple(pillar_features.shape)}")
    height, width = pillars.canvas_hw
    channels = pillar_features.shape[1]
    if channels_last:
        canvas = pillar_features.new_zeros(pillars.batch_size, height * width, channels)  # (B, H*W, C)
        canvas[pillars.pillar_batch, pillars.pillar_pixel()] = pillar_features
        return canvas.view(pillars.batch_size, height, width, channels).permute(0, 3, 1, 2)  # (B, C, H, W) channels_last
    canvas = pillar_features.new_zeros(pillars.batch_size, channels, height * width)  # (B, C, H*W)
    # Advanced indices on dims 0 and 2 put the pillar dim first: the target slice is (P, C).
    # Pixels never collide within a frame (the collapsed axis has one cell).
    canvas[pillars.pillar_batch, :, pillars.pillar_pixel()] = pillar_features
    return canvas.view(pillars.batch_size, channels, height, width)  # (B, C, H, W)


def pillar_to_points(pillar_features: Tensor, pillars: Pillars) -> Tensor:
    """Each point takes its pillar's feature (also the points beyond the cap).

    Args:
        pillar_features: (P, C).
        pillars: the pillars.

    Returns:
        (N, C).
    """
    if pillar_features.shape[0] != pillars.num_pillars:
        raise ValueError(f"pillar_features must have {pillars.num_pillars} rows, got shape {tuple(pillar_features.shape)}")
    return pillar_features[pillars.point_pillar]  # (N, C)


def pillar_centres(pillars: Pillars, dtype: torch.dtype = torch.float32) -> Tensor:
    """(P, 3) coordinates of the pillars' cell centres along the grid's axes."""
    return pillars.grid.cell_centres(pillars.pillar_cell, dtype)  # (P, 3)
