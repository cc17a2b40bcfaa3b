"""Typed data structures that cross every stage of mvfan.

All of them validate their contents at construction and never change in place: methods
that transform return new objects. Tensors follow the device and dtype they are given.

Box convention (the one used everywhere inside mvfan): a box is
``(x, y, z, l, w, h, yaw)`` in the **radar sensor frame** (x forward, y left, z up,
metres): ``(x, y, z)`` is the geometric centre, ``l`` the length along the heading, ``w``
the width, ``h`` the height, and ``yaw`` the heading angle counter-clockwise from +x about
+z, in radians, wrapped to (-pi, pi]. Dataset loaders convert to this once, on load.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence, Tuple, Union

import torch
from torch import Tensor

BOX_DIM = 7
BOX_FIELDS = ("x", "y", "z", "l", "w", "h", "yaw")


def wrap_angle(angle: Tensor) -> Tensor:
    """Wrap angles (radians) to (-pi, pi]."""
    return math.pi - torch.remainder(math.pi - angle, 2 * math.pi)


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


# --------------------------------------------------------------------------- boxes


class Boxes3D:
    """N boxes ``(x, y, z, l, w, h, yaw)`` in the radar frame (see the module docstring).

    Args:
        tensor: (N, 7) floating tensor. Yaw is wrapped to (-pi, pi] on construction.
            Sizes must be positive and every value finite.
    """

    __slots__ = ("tensor",)

    def __init__(self, tensor: Union[Tensor, Sequence[Sequence[float]]]) -> None:
        t = torch.as_tensor(tensor)
        if t.numel() == 0 and t.dim() == 1:
            t = t.reshape(0, BOX_DIM)
        if not t.is_floating_point():
            t = t.to(torch.get_default_dtype())
        _check(t.dim() == 2 and t.shape[1] == BOX_DIM, f"Boxes3D expects an (N, 7) tensor, got shape {tuple(t.shape)}")
        _check(bool(torch.isfinite(t).all()), "Boxes3D values must be finite")
        _check(bool((t[:, 3:6] > 0).all()), "Boxes3D sizes (l, w, h) must be positive")
        t = torch.cat([t[:, :6], wrap_angle(t[:, 6:7])], dim=1)
        self.tensor = t

    # -- basic access
    def __len__(self) -> int:
        return self.tensor.shape[0]

    def __getitem__(self, index) -> "Boxes3D":
        t = self.tensor[index]
        return Boxes3D(t.reshape(-1, BOX_DIM))

    def __repr__(self) -> str:
        return f"Boxes3D(n={len(self)}, dtype={self.tensor.dtype}, device={self.tensor.device})"

    @classmethod
    def empty(cls, dtype: torch.dtype = torch.float32, device: Union[str, torch.device] = "cpu") -> "Boxes3D":
        return cls(torch.zeros(0, BOX_DIM, dtype=dtype, device=device))

    @classmethod
    def cat(cls, boxes: Sequence["Boxes3D"]) -> "Boxes3D":
        if not boxes:
            return cls.empty()
        return cls(torch.cat([b.tensor for b in boxes], dim=0))

    def to(self, *args, **kwargs) -> "Boxes3D":
        return Boxes3D(self.tensor.to(*args, **kwargs))

    @property
    def centers(self) -> Tensor:
        """(N, 3) geometric centres."""
        return self.tensor[:, 0:3]

    @property
    def dims(self) -> Tensor:
        """(N, 3) sizes ``(l, w, h)``."""
        return self.tensor[:, 3:6]

    @property
    def yaw(self) -> Tensor:
        """(N,) heading in (-pi, pi]."""
        return self.tensor[:, 6]

    def volume(self) -> Tensor:
        """(N,) volumes in cubic metres."""
        return self.dims.prod(dim=1)

    # -- geometry
    def bev_corners(self) -> Tensor:
        """(N, 4, 2) corners in the x-y plane, counter-clockwise starting front-left... front-right.

        Order: (+l/2, +w/2), (-l/2, +w/2), (-l/2, -w/2), (+l/2, -w/2) in the box frame, rotated by
        yaw and shifted to the centre; this is counter-clockwise seen from above (+z).
        """
        t = self.tensor
        half_l, half_w = t[:, 3:4] / 2, t[:, 4:5] / 2
        sx = t.new_tensor([1.0, -1.0, -1.0, 1.0])
        sy = t.new_tensor([1.0, 1.0, -1.0, -1.0])
        local_x = half_l * sx  # (N, 4)
        local_y = half_w * sy  # (N, 4)
        cos, sin = torch.cos(t[:, 6:7]), torch.sin(t[:, 6:7])
        x = t[:, 0:1] + local_x * cos - local_y * sin  # (N, 4)
        y = t[:, 1:2] + local_x * sin + local_y * cos  # (N, 4)
        return torch.stack([x, y], dim=-1)

    def corners(self) -> Tensor:
        """(N, 8, 3) corners: the 4 BEV corners (order of :meth:`bev_corners`) at the bottom, then at the top."""
        bev = self.bev_corners()  # (N, 4, 2)
        z = self.tensor[:, 2:3]
        half_h = self.tensor[:, 5:6] / 2
        bottom = torch.cat([bev, (z - half_h).unsqueeze(-1).expand(-1, 4, 1)], dim=-1)
        top = torch.cat([bev, (z + half_h).unsqueeze(-1).expand(-1, 4, 1)], dim=-1)
        return torch.cat([bottom, top], dim=1)

    def points_in_boxes(self, xyz: Tensor) -> Tensor:
        """(P, N) boolean mask: point p lies inside (or on the surface of) box n.

        Args:
            xyz: (P, 3) point coordinates in the radar frame.
        """
        t = self.tensor.to(xyz.dtype)
        rel = xyz[:, None, :] - t[None, :, 0:3]  # (P, N, 3)
        cos, sin = torch.cos(t[:, 6]), torch.sin(t[:, 6])
        local_x = rel[..., 0] * cos + rel[..., 1] * sin  # (P, N)
        local_y = -rel[..., 0] * sin + rel[..., 1] * cos
        return (
            (local_x.abs() <= t[:, 3] / 2)
            & (local_y.abs() <= t[:, 4] / 2)
            & (rel[..., 2].abs() <= t[:, 5] / 2)
        )

    # -- transforms (all return new boxes)
    def flip_y(self) -> "Boxes3D":
        """Mirror about the x-z plane (y -> -y): yaw -> -yaw."""
        t = self.tensor.clone()
        t[:, 1] = -t[:, 1]
        t[:, 6] = -t[:, 6]
        return Boxes3D(t)

    def flip_x(self) -> "Boxes3D":
        """Mirror about the y-z plane (x -> -x): yaw -> pi - yaw."""
        t = self.tensor.clone()
        t[:, 0] = -t[:, 0]
        t[:, 6] = math.pi - t[:, 6]
        return Boxes3D(t)

    def scale(self, factor: float) -> "Boxes3D":
        """Scale centres and sizes by ``factor`` about the sensor origin."""
        _check(factor > 0, f"scale factor must be positive, got {factor}")
        t = self.tensor.clone()
        t[:, 0:6] = t[:, 0:6] * factor
        return Boxes3D(t)

    def translate(self, offset: Sequence[float]) -> "Boxes3D":
        t = self.tensor.clone()
        t[:, 0:3] = t[:, 0:3] + t.new_tensor(offset)
        return Boxes3D(t)


# --------------------------------------------------------------------------- grid


@dataclass(frozen=True)
class GridSpec:
    """A regular 3-axis grid: a range and a cell size per axis give the shape.

    Used for the BEV grid (axes x, y, z) and the cylinder grid (axes rho, phi, z).

    Args:
        lower: lower bound of each axis (metres or radians).
        upper: upper bound of each axis.
        cell_size: cell size along each axis; ``(upper - lower) / cell_size`` must be an
            integer (within 1e-4 of a cell), so the grid covers the range exactly.
        axis_names: names of the three axes, for messages and documentation.
    """

    lower: Tuple[float, float, float]
    upper: Tuple[float, float, float]
    cell_size: Tuple[float, float, float]
    axis_names: Tuple[str, str, str] = ("x", "y", "z")

    def __post_init__(self) -> None:
        for name in ("lower", "upper", "cell_size", "axis_names"):
            value = tuple(getattr(self, name))
            _check(len(value) == 3, f"GridSpec.{name} needs 3 values, got {len(value)}")
            object.__setattr__(self, name, value if name == "axis_names" else tuple(float(v) for v in value))
        shape = []
        for axis, lo, hi, cell in zip(self.axis_names, self.lower, self.upper, self.cell_size):
            _check(math.isfinite(lo) and math.isfinite(hi) and hi > lo, f"grid axis {axis}: range [{lo}, {hi}] is empty")
            _check(math.isfinite(cell) and cell > 0, f"grid axis {axis}: cell size must be positive, got {cell}")
            cells = (hi - lo) / cell
            _check(
                abs(cells - round(cells)) < 1e-4 and round(cells) >= 1,
                f"grid axis {axis}: range [{lo}, {hi}] is not a whole number of {cell} cells ({cells:.6f})",
            )
            shape.append(int(round(cells)))
        object.__setattr__(self, "_shape", tuple(shape))

    @property
    def shape(self) -> Tuple[int, int, int]:
        """Number of cells along each axis, in axis order."""
        return self._shape  # type: ignore[attr-defined]

    @property
    def num_cells(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]

    def cell_index(self, coords: Tensor) -> Tuple[Tensor, Tensor]:
        """Cell indices of points.

        Args:
            coords: (N, 3) coordinates along the grid's axes.

        Returns:
            ``(index, inside)``: (N, 3) int64 cell indices (clamped into the grid) and an (N,)
            boolean mask of the points inside ``[lower, upper)`` on every axis.
        """
        lower = coords.new_tensor(self.lower)
        upper = coords.new_tensor(self.upper)
        cell = coords.new_tensor(self.cell_size)
        shape = torch.tensor(self.shape, device=coords.device)
        raw = torch.floor((coords - lower) / cell).to(torch.int64)  # (N, 3)
        # Decide "inside" on the coordinates: a point a float step below `upper` can round into
        # cell n; it is inside and takes the last cell.
        inside = ((coords >= lower) & (coords < upper)).all(dim=1)
        index = torch.minimum(torch.clamp(raw, min=0), shape - 1)
        return index, inside

    def flat_index(self, index: Tensor) -> Tensor:
        """(N,) row-major flat index ``(i0 * n1 + i1) * n2 + i2`` of (N, 3) cell indices."""
        n1, n2 = self.shape[1], self.shape[2]
        return (index[:, 0] * n1 + index[:, 1]) * n2 + index[:, 2]

    def axis_centres(self, axis: int, dtype: torch.dtype = torch.float32, device="cpu") -> Tensor:
        """(n_axis,) centres of the cells along one axis."""
        n = self.shape[axis]
        return self.lower[axis] + (torch.arange(n, dtype=torch.float64, device=device) + 0.5).to(dtype) * self.cell_size[axis]

    def cell_centres(self, index: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
        """(N, 3) centres of the cells with (N, 3) integer indices."""
        lower = torch.tensor(self.lower, dtype=dtype, device=index.device)
        cell = torch.tensor(self.cell_size, dtype=dtype, device=index.device)
        return lower + (index.to(dtype) + 0.5) * cell


# --------------------------------------------------------------------------- points


def _as_offsets(offsets: Union[Tensor, Sequence[int]], num_points: int) -> Tensor:
    off = torch.as_tensor(offsets, dtype=torch.int64)
    _check(off.dim() == 1 and off.numel() >= 1, f"offsets must be a 1-D tensor of B+1 values, got shape {tuple(off.shape)}")
    _check(int(off[0]) == 0, f"offsets must start at 0, got {int(off[0])}")
    _check(bool((off[1:] >= off[:-1]).all()), "offsets must be non-decreasing")
    _check(int(off[-1]) == num_points, f"offsets end at {int(off[-1])} but there are {num_points} rows")
    return off


class PointBatch:
    """The points of B frames packed into one tensor.

    Frame ``b`` owns rows ``offsets[b]:offsets[b+1]``. Empty frames are allowed, and the
    batch size is ``len(offsets) - 1``, never guessed from the data.

    Args:
        points: (N, C) floating tensor of all frames' points.
        offsets: (B+1,) int64, ``offsets[0] == 0``, non-decreasing, ``offsets[-1] == N``.
        feature_names: the C column names, e.g. ``("x", "y", "z", "rcs", "v_r", "v_r_comp", "time")``;
            the first three must be ``x, y, z``.
    """

    __slots__ = ("points", "offsets", "feature_names")

    def __init__(self, points: Tensor, offsets: Union[Tensor, Sequence[int]], feature_names: Sequence[str]) -> None:
        _check(isinstance(points, Tensor) and points.dim() == 2, "points must be an (N, C) tensor")
        _check(points.is_floating_point(), f"points must be floating point, got {points.dtype}")
        names = tuple(feature_names)
        _check(len(names) == points.shape[1], f"{points.shape[1]} point columns but {len(names)} feature names {names}")
        _check(len(set(names)) == len(names), f"duplicate feature names in {names}")
        _check(names[:3] == ("x", "y", "z"), f"the first three features must be x, y, z, got {names[:3]}")
        self.points = points
        self.offsets = _as_offsets(offsets, points.shape[0]).to(points.device)
        self.feature_names = names

    @classmethod
    def from_frames(cls, frames: Sequence[Tensor], feature_names: Sequence[str]) -> "PointBatch":
        """Pack a list of (N_b, C) tensors (some may be empty)."""
        names = tuple(feature_names)
        if not frames:
            return cls(torch.zeros(0, len(names)), torch.zeros(1, dtype=torch.int64), names)
        for i, f in enumerate(frames):
            empty = f.numel() == 0 and f.dim() == 2 and f.shape[1] == 0
            _check(f.dim() == 2 and (f.shape[1] == len(names) or empty), f"frame {i}: expected (N, {len(names)}) points, got shape {tuple(f.shape)}")
        counts = [f.shape[0] for f in frames]
        offsets = torch.zeros(len(frames) + 1, dtype=torch.int64)
        offsets[1:] = torch.cumsum(torch.tensor(counts, dtype=torch.int64), 0)
        return cls(torch.cat([f.reshape(-1, len(names)) for f in frames], dim=0), offsets, names)

    def __repr__(self) -> str:
        return f"PointBatch(batch_size={self.batch_size}, num_points={self.num_points}, features={self.feature_names})"

    @property
    def batch_size(self) -> int:
        return self.offsets.numel() - 1

    @property
    def num_points(self) -> int:
        return self.points.shape[0]

    @property
    def num_points_per_frame(self) -> Tensor:
        """(B,) int64 point counts."""
        return self.offsets[1:] - self.offsets[:-1]

    @property
    def batch_index(self) -> Tensor:
        """(N,) int64 frame index of every point."""
        return torch.repeat_interleave(torch.arange(self.batch_size, device=self.points.device), self.num_points_per_frame)

    @property
    def xyz(self) -> Tensor:
        """(N, 3) coordinates."""
        return self.points[:, 0:3]

    def column_index(self, name: str) -> int:
        try:
            return self.feature_names.index(name)
        except ValueError:
            raise KeyError(f"no point feature {name!r}; features are {self.feature_names}") from None

    def column(self, name: str) -> Tensor:
        """(N,) one named feature column."""
        return self.points[:, self.column_index(name)]

    def columns(self, names: Sequence[str]) -> Tensor:
        """(N, len(names)) the named columns, in the given order."""
        return self.points[:, [self.column_index(n) for n in names]]

    def frame(self, b: int) -> Tensor:
        """(N_b, C) the points of frame ``b``."""
        _check(0 <= b < self.batch_size, f"frame index {b} out of range for batch size {self.batch_size}")
        return self.points[int(self.offsets[b]) : int(self.offsets[b + 1])]

    def select(self, mask: Tensor) -> "PointBatch":
        """Keep the points where the (N,) boolean ``mask`` is true; frames stay in place (some may become empty)."""
        _check(mask.dtype == torch.bool, f"mask must be boolean, got {mask.dtype}")
        _check(mask.shape == (self.num_points,), f"mask must have shape ({self.num_points},), got {tuple(mask.shape)}")
        counts = torch.zeros(self.batch_size, dtype=torch.int64, device=self.points.device)
        counts.index_add_(0, self.batch_index, mask.to(torch.int64))
        offsets = torch.zeros(self.batch_size + 1, dtype=torch.int64, device=self.points.device)
        offsets[1:] = torch.cumsum(counts, 0)
        return PointBatch(self.points[mask], offsets, self.feature_names)

    def to(self, *args, **kwargs) -> "PointBatch":
        points = self.points.to(*args, **kwargs)
        return PointBatch(points, self.offsets.to(points.device), self.feature_names)


# --------------------------------------------------------------------------- frames and batches


def _as_long(values: Union[Tensor, Sequence[int]], n: int, what: str) -> Tensor:
    t = torch.as_tensor(values, dtype=torch.int64).reshape(-1)
    _check(t.numel() == n, f"{what}: expected {n} values (one per box), got {t.numel()}")
    return t


@dataclass(frozen=True)
class Frame:
    """One radar frame as a loader or the simulator returns it (radar frame, see module docstring).

    Args:
        frame_id: the dataset's id string (``"00549"``, ``"000000"``).
        points: (N, C) float tensor; N may be 0.
        feature_names: the C column names; the first three are ``x, y, z``.
        boxes: the M annotated boxes.
        class_names: M dataset class names, exactly as in the label files (``"Car"``, ``"bicycle"``,
            ``"Towed Object"``).
        labels: (M,) int64 index of each box's class in ``classes``, or -1 for every other class.
        classes: the detection classes of the dataset, e.g. ``("Car", "Pedestrian", "Cyclist")``.
        occlusion: (M,) int64 occlusion level 0 / 1 / 2 as annotated.
        has_labels: False for frames whose labels are withheld (VoD ``testing/``).
    """

    frame_id: str
    points: Tensor
    feature_names: Tuple[str, ...]
    boxes: Boxes3D
    class_names: Tuple[str, ...]
    labels: Tensor
    classes: Tuple[str, ...]
    occlusion: Tensor
    has_labels: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "feature_names", tuple(self.feature_names))
        object.__setattr__(self, "class_names", tuple(self.class_names))
        object.__setattr__(self, "classes", tuple(self.classes))
        _check(isinstance(self.points, Tensor) and self.points.dim() == 2, f"frame {self.frame_id}: points must be (N, C)")
        _check(self.points.shape[1] == len(self.feature_names), f"frame {self.frame_id}: {self.points.shape[1]} columns, {len(self.feature_names)} names")
        _check(self.feature_names[:3] == ("x", "y", "z"), f"frame {self.frame_id}: first features must be x, y, z")
        _check(isinstance(self.boxes, Boxes3D), f"frame {self.frame_id}: boxes must be Boxes3D")
        m = len(self.boxes)
        _check(len(self.class_names) == m, f"frame {self.frame_id}: {m} boxes but {len(self.class_names)} class names")
        object.__setattr__(self, "labels", _as_long(self.labels, m, f"frame {self.frame_id} labels"))
        object.__setattr__(self, "occlusion", _as_long(self.occlusion, m, f"frame {self.frame_id} occlusion"))
        _check(bool(((self.labels >= -1) & (self.labels < len(self.classes))).all()), f"frame {self.frame_id}: labels outside [-1, {len(self.classes)})")

    @property
    def num_points(self) -> int:
        return self.points.shape[0]

    def replace(self, **changes) -> "Frame":
        """A copy with some fields replaced (validated again)."""
        values = {f: getattr(self, f) for f in self.__dataclass_fields__}
        values.update(changes)
        return Frame(**values)

    def select_boxes(self, mask: Tensor) -> "Frame":
        """A copy that keeps the boxes where the (M,) boolean ``mask`` is true."""
        keep = torch.nonzero(mask.reshape(-1)).reshape(-1).tolist()
        return self.replace(
            boxes=self.boxes[mask.reshape(-1)],
            class_names=tuple(self.class_names[i] for i in keep),
            labels=self.labels[mask.reshape(-1)],
            occlusion=self.occlusion[mask.reshape(-1)],
        )


@dataclass(frozen=True)
class Batch:
    """B frames collated for the model; built by :func:`mvfan.data.collate.collate`.

    Args:
        frame_ids: the B frame ids.
        points: the packed points.
        boxes: all frames' boxes, frame by frame; frame b owns ``box_offsets[b]:box_offsets[b+1]``.
        box_offsets: (B+1,) int64.
        labels: (M,) int64 detection-class index or -1 (other classes).
        classes: the detection classes.
    """

    frame_ids: Tuple[str, ...]
    points: PointBatch
    boxes: Boxes3D
    box_offsets: Tensor
    labels: Tensor
    classes: Tuple[str, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame_ids", tuple(self.frame_ids))
        object.__setattr__(self, "classes", tuple(self.classes))
        b = len(self.frame_ids)
        _check(self.points.batch_size == b, f"{b} frame ids but the point batch holds {self.points.batch_size} frames")
        off = _as_offsets(self.box_offsets, len(self.boxes))
        _check(off.numel() == b + 1, f"box_offsets must hold {b + 1} values, got {off.numel()}")
        object.__setattr__(self, "box_offsets", off.to(self.boxes.tensor.device))
        object.__setattr__(self, "labels", _as_long(self.labels, len(self.boxes), "batch labels").to(self.boxes.tensor.device))

    @property
    def batch_size(self) -> int:
        return len(self.frame_ids)

    def boxes_of(self, b: int) -> Boxes3D:
        _check(0 <= b < self.batch_size, f"frame index {b} out of range for batch size {self.batch_size}")
        return self.boxes[int(self.box_offsets[b]) : int(self.box_offsets[b + 1])]

    def labels_of(self, b: int) -> Tensor:
        _check(0 <= b < self.batch_size, f"frame index {b} out of range for batch size {self.batch_size}")
        return self.labels[int(self.box_offsets[b]) : int(self.box_offsets[b + 1])]

    def to(self, *args, **kwargs) -> "Batch":
        points = self.points.to(*args, **kwargs)
        boxes = self.boxes.to(*args, **kwargs)
        return Batch(self.frame_ids, points, boxes, self.box_offsets.to(boxes.tensor.device), self.labels.to(boxes.tensor.device), self.classes)


@dataclass(frozen=True)
class Detections:
    """The detections of one frame, in the radar frame.

    Args:
        frame_id: the frame's id.
        boxes: the N detected boxes.
        scores: (N,) finite confidence scores (sigmoid outputs in [0, 1] for mvfan's heads).
        labels: (N,) int64 index into ``classes``.
        classes: the detection classes.
    """

    frame_id: str
    boxes: Boxes3D
    scores: Tensor
    labels: Tensor
    classes: Tuple[str, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "classes", tuple(self.classes))
        n = len(self.boxes)
        scores = torch.as_tensor(self.scores).reshape(-1)
        _check(scores.numel() == n, f"detections {self.frame_id}: {n} boxes but {scores.numel()} scores")
        _check(bool(torch.isfinite(scores).all()), f"detections {self.frame_id}: scores must be finite")
        object.__setattr__(self, "scores", scores)
        labels = _as_long(self.labels, n, f"detections {self.frame_id} labels")
        _check(bool(((labels >= 0) & (labels < len(self.classes))).all()), f"detections {self.frame_id}: labels outside [0, {len(self.classes)})")
        object.__setattr__(self, "labels", labels)

    def __len__(self) -> int:
        return len(self.boxes)

    @property
    def class_names(self) -> Tuple[str, ...]:
        return tuple(self.classes[i] for i in self.labels.tolist())

    def to(self, *args, **kwargs) -> "Detections":
        boxes = self.boxes.to(*args, **kwargs)
        device = boxes.tensor.device
        return Detections(self.frame_id, boxes, self.scores.to(device), self.labels.to(device), self.classes)

    @classmethod
    def empty(cls, frame_id: str, classes: Iterable[str]) -> "Detections":
        return cls(frame_id, Boxes3D.empty(), torch.zeros(0), torch.zeros(0, dtype=torch.int64), tuple(classes))
