"""Frame transforms: range crop and the training augmentations of Sec. 4.3.

Every transform is a small frozen dataclass called as ``transform(frame, rng) -> Frame``
(the :data:`mvfan.data.dataset.Transform` protocol). It returns a new :class:`Frame` and
never writes into the input's tensors, so a frame cached by a loader can be augmented
again and again. Random choices come only from the ``rng`` argument, so a seeded generator
gives the same result every time.

The augmentations are the paper's (DESIGN.md section 7): a mirror about the x axis and a
global scaling. There is no rotation or translation: the Doppler columns are radial
velocities relative to the ego car, which those would corrupt. Ground-truth sampling
(:mod:`mvfan.data.gt_sampling`, OpenPCDet's ``gt_sampling``) is an option, off in every
built-in config; it pastes objects where they were recorded, so their points keep the line
of sight and radial velocity they were measured with, and it runs first in the pipeline.

Point columns are looked up by name in ``frame.feature_names``; ``x, y, z`` are always
the first three. Every other column (``rcs``, ``v_r``, ``v_r_comp``, ``time``, ``mag``) is
a scalar that neither a mirror through the sensor origin's x-z plane nor a scaling about
the sensor origin changes: both keep the direction of the line of sight, so radial
velocities stay what they are. A dataset with Cartesian velocity columns (``v_x``, ``v_y``)
would need those handled here; none of ours has them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional, Sequence, Tuple

import numpy as np
import torch

from mvfan.structures import Frame

_XYZ = ("x", "y", "z")

TransformFn = Callable[[Frame, np.random.Generator], Frame]


def _column(frame: Frame, name: str) -> int:
    try:
        return frame.feature_names.index(name)
    except ValueError:
        raise ValueError(f"frame {frame.frame_id}: no point column {name!r}; columns are {frame.feature_names}") from None


# --------------------------------------------------------------------------- deterministic operations


def flip_y(frame: Frame) -> Frame:
    """Mirror a frame about the x axis (the x-z plane): ``y -> -y`` and ``yaw -> -yaw``.

    Only the point column ``y`` changes; the mirror keeps every range, radial velocity
    and reflectivity.
    """
    sign = frame.points.new_ones(frame.points.shape[1])  # (C,)
    sign[_column(frame, "y")] = -1.0
    points = frame.points * sign  # (N, C), a new tensor
    return frame.replace(points=points, boxes=frame.boxes.flip_y())


def scale(frame: Frame, factor: float) -> Frame:
    """Scale point coordinates, box centres and box sizes by ``factor`` about the sensor origin.

    Only the point columns ``x, y, z`` change; velocities and the other features are kept.
    """
    if not (math.isfinite(factor) and factor > 0):
        raise ValueError(f"scale factor must be positive and finite, got {factor}")
    gain = frame.points.new_ones(frame.points.shape[1])  # (C,)
    gain[[_column(frame, name) for name in _XYZ]] = factor
    points = frame.points * gain  # (N, C), a new tensor
    return frame.replace(points=points, boxes=frame.boxes.scale(factor))


def points_in_range(xyz: torch.Tensor, point_range_m: Sequence[float]) -> torch.Tensor:
    """(N,) bool: ``lower <= p < upper`` on all three axes for (N, 3) coordinates."""
    lower, upper = _split_range(point_range_m)
    return ((xyz >= xyz.new_tensor(lower)) & (xyz < xyz.new_tensor(upper))).all(dim=1)


def range_crop(frame: Frame, point_range_m: Sequence[float]) -> Frame:
    """Keep the points and boxes inside ``point_range_m = (x_min, y_min, z_min, x_max, y_max, z_max)``.

    Points: ``lower <= p < upper`` on all three axes, the same half-open rule as
    :meth:`GridSpec.cell_index`, so every kept point falls in a grid cell.

    Boxes: kept when the centre lies in ``[x_min, x_max) x [y_min, y_max)``; z is not
    looked at. This is OpenPCDet's ``mask_boxes_outside_range`` with its centre rule
    (which is inclusive at the upper edge; we use the half-open rule of the points so that
    a kept centre always falls in a BEV cell). A box that sticks out of the range is kept
    whole, and a kept box may hold no points.
    """
    lower, upper = _split_range(point_range_m)
    point_mask = points_in_range(frame.points[:, 0:3], point_range_m)  # (N,)
    centres = frame.boxes.centers[:, 0:2]  # (M, 2)
    c_low = centres.new_tensor(lower[0:2])
    c_high = centres.new_tensor(upper[0:2])
    box_mask = ((centres >= c_low) & (centres < c_high)).all(dim=1)  # (M,)
    return frame.select_boxes(box_mask).replace(points=frame.points[point_mask])


def _split_range(point_range_m: Sequence[float]) -> Tuple[Tuple[float, ...], Tuple[float, ...]]:
    values = tuple(float(v) for v in point_range_m)
    if len(values) != 6:
        raise ValueError(f"point_range_m needs 6 values (x_min, y_min, z_min, x_max, y_max, z_max), got {len(values)}")
    lower, upper = values[0:3], values[3:6]
    for axis, lo, hi in zip(_XYZ, lower, upper):
        if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
            raise ValueError(f"point_range_m: axis {axis} range [{lo}, {hi}] is empty or not finite")
    return lower, upper


# --------------------------------------------------------------------------- transforms


@dataclass(frozen=True)
class RangeCrop:
    """Drop points outside ``point_range_m`` and boxes whose centre is outside it in x-y (see :func:`range_crop`).

    Deterministic: ``rng`` is not used.
    """

    point_range_m: Tuple[float, float, float, float, float, float]

    def __post_init__(self) -> None:
        lower, upper = _split_range(self.point_range_m)
        object.__setattr__(self, "point_range_m", lower + upper)

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        return range_crop(frame, self.point_range_m)


@dataclass(frozen=True)
class RandomFlipY:
    """With probability ``prob``, mirror the frame about the x axis (see :func:`flip_y`).

    Draws one uniform number from ``rng`` per call, whatever ``prob`` is.
    """

    prob: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 <= self.prob <= 1.0:
            raise ValueError(f"RandomFlipY: prob must be in [0, 1], got {self.prob}")

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        if rng.random() < self.prob:
            return flip_y(frame)
        return frame  # frames are immutable: handing back the same one is safe


@dataclass(frozen=True)
class GlobalScale:
    """Scale the whole frame by one factor ``s ~ U[low, high]`` (see :func:`scale`)."""

    low: float = 0.95
    high: float = 1.05

    def __post_init__(self) -> None:
        if not (math.isfinite(self.low) and math.isfinite(self.high) and 0 < self.low <= self.high):
            raise ValueError(f"GlobalScale: need 0 < low <= high, got low={self.low}, high={self.high}")

    def sample_factor(self, rng: np.random.Generator) -> float:
        """One factor in [low, high] (one draw from ``rng``)."""
        return float(rng.uniform(self.low, self.high))

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        return scale(frame, self.sample_factor(rng))


@dataclass(frozen=True)
class ShufflePoints:
    """Permute the point rows at random (boxes are untouched).

    Pillar encoders that keep the first K points of a pillar would otherwise always keep
    the same ones.
    """

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        perm = torch.from_numpy(rng.permutation(frame.num_points)).to(frame.points.device)  # (N,) int64
        return frame.replace(points=frame.points[perm])


@dataclass(frozen=True)
class Compose:
    """Apply ``transforms`` in order, all with the same generator."""

    transforms: Tuple[TransformFn, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "transforms", tuple(self.transforms))
        for t in self.transforms:
            if not callable(t):
                raise ValueError(f"Compose: {t!r} is not callable as transform(frame, rng)")

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        for transform in self.transforms:
            frame = transform(frame, rng)
        return frame


# --------------------------------------------------------------------------- builders


def build_train_transforms(
    *,
    point_range_m: Sequence[float],
    flip_y_prob: float = 0.5,
    scale_range: Sequence[float] = (0.95, 1.05),
    shuffle_points: bool = True,
    gt_sampling: Optional[TransformFn] = None,
) -> Compose:
    """The training pipeline: ground-truth sampling (when given), flip, scale, crop, then shuffle.

    Ground-truth sampling (a :class:`mvfan.data.gt_sampling.GtSampling`) comes first, as in
    OpenPCDet: it pastes objects where they were recorded, before any flip or scaling. The crop
    comes after the augmentations (as in OpenPCDet) because scaling moves points and boxes across
    the range's edges; cropping last guarantees that what the model sees lies inside the grid.
    The shuffle comes last so that it permutes only kept points.
    """
    if len(scale_range) != 2:
        raise ValueError(f"scale_range needs 2 values (low, high), got {tuple(scale_range)}")
    transforms = [] if gt_sampling is None else [gt_sampling]
    transforms += [
        RandomFlipY(prob=float(flip_y_prob)),
        GlobalScale(low=float(scale_range[0]), high=float(scale_range[1])),
        RangeCrop(point_range_m=tuple(point_range_m)),
    ]
    if shuffle_points:
        transforms.append(ShufflePoints())
    return Compose(tuple(transforms))


def build_eval_transforms(*, point_range_m: Sequence[float]) -> Compose:
    """The evaluation pipeline: the range crop only (deterministic)."""
    return Compose((RangeCrop(point_range_m=tuple(point_range_m)),))
