"""The simulated world: every element (road user, building, pole, hedge ...) is a yaw-oriented box.

Coordinates are the **ground frame** G of the current scan (t = 0): origin on the road surface
below the sensor, x along the ego heading, y left, z up. A box is ``(cx, cy, cz, l, w, h, yaw)``
with ``cz`` its geometric centre; elements move with a constant ground velocity ``(vx, vy)``.

The scattering physics of each element comes from its :class:`Kind` (one table, below), so the
sensor model never branches on class names.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np


@dataclass(frozen=True)
class Kind:
    """Radar-relevant properties of one kind of world element.

    Attributes:
        rcs_db: mean RCS of one scattering centre (dBsm).
        rcs_std_db: spread of that RCS between scattering centres (dB).
        density: candidate scattering centres per m^2 of projected area at 10 m range.
        specular: exponent q of the incidence loss ``10 q log10(cos i)`` (smooth walls are specular).
        opacity: probability that a ray crossing the element is blocked (foliage, bicycles and racks
            are partly transparent to a 77 GHz wave; metal and bodies are not).
        micro: micro-Doppler model: ``none``, ``walker`` (swinging limbs), ``cycle`` (wheels and
            pedalling legs), ``wheels`` (a vehicle's wheels) or ``foliage`` (leaves in the wind).
        base_m: > 0 for structures standing on the road whose strongest scatterers sit at the
            foot (the wall-ground dihedral): heights on their side faces are then drawn from an
            exponential of this scale above the bottom instead of uniformly.
    """

    rcs_db: float
    rcs_std_db: float
    density: float
    specular: float = 0.0
    opacity: float = 1.0
    micro: str = "none"
    base_m: float = 0.0


KINDS: Dict[str, Kind] = {
    # road users
    "car": Kind(-5.0, 9.0, 1.6, 0.5, 1.0, "wheels"),
    "truck": Kind(0.0, 9.0, 3.0, 0.5, 1.0, "wheels"),  # large flat metal sides, chassis, wheels
    "bus": Kind(0.0, 9.0, 3.0, 0.5, 1.0, "wheels"),
    "trailer": Kind(-2.0, 9.0, 2.5, 0.5, 1.0, "wheels"),
    "van": Kind(-5.0, 9.0, 1.4, 0.5, 1.0, "wheels"),
    "motorbike": Kind(-9.0, 8.0, 2.0, 0.0, 0.7, "wheels"),
    "moped": Kind(-10.0, 8.0, 2.0, 0.0, 0.6, "wheels"),
    "pedestrian": Kind(-14.0, 7.0, 3.5, 0.0, 0.9, "walker"),
    "cyclist": Kind(-11.0, 8.0, 3.0, 0.0, 0.6, "cycle"),  # bicycle and rider in one box (Astyx)
    "cycle": Kind(-14.0, 8.0, 2.0, 0.0, 0.3, "cycle"),  # the ridden two-wheeler of a VoD Cyclist box
    "rider": Kind(-14.0, 7.0, 3.0, 0.0, 0.9, "cycle"),  # the person on it (VoD 'rider' box, inside)
    "bicycle": Kind(-14.0, 8.0, 2.0, 0.0, 0.3, "none"),
    "rack": Kind(-12.0, 8.0, 0.8, 0.0, 0.2, "none"),
    "depiction": Kind(-17.0, 7.0, 1.5, 0.0, 0.9, "none"),
    # static world
    "facade": Kind(-10.0, 12.0, 0.6, 0.6, 1.0, "none", 3.0),  # windows, doors, balconies: partly diffuse
    "curb": Kind(-14.0, 8.0, 1.0, 0.5, 1.0, "none"),
    "furniture": Kind(-11.0, 8.0, 3.0, 0.0, 1.0, "none"),  # bollards, bins, signs, bicycle stands
    "pole": Kind(-7.0, 7.0, 3.0, 0.0, 1.0, "none", 1.5),
    "trunk": Kind(-12.0, 7.0, 1.5, 0.0, 1.0, "none", 1.5),
    "canopy": Kind(-22.0, 8.0, 0.25, 0.0, 0.5, "foliage"),
    "hedge": Kind(-20.0, 8.0, 0.4, 0.0, 0.7, "foliage"),
    "guardrail": Kind(-8.0, 8.0, 1.0, 1.0, 1.0, "none"),
    "fence": Kind(-14.0, 8.0, 0.5, 0.5, 0.3, "none"),
}
KIND_NAMES: Tuple[str, ...] = tuple(KINDS)
KIND_INDEX: Dict[str, int] = {name: i for i, name in enumerate(KIND_NAMES)}
_MICRO_CODES = {"none": 0, "walker": 1, "cycle": 2, "wheels": 3, "foliage": 4}
# Per-kind property columns, indexed by an element's kind code (vectorised look-ups).
KIND_RCS_DB = np.array([k.rcs_db for k in KINDS.values()])
KIND_RCS_STD_DB = np.array([k.rcs_std_db for k in KINDS.values()])
KIND_DENSITY = np.array([k.density for k in KINDS.values()])
KIND_SPECULAR = np.array([k.specular for k in KINDS.values()])
KIND_OPACITY = np.array([k.opacity for k in KINDS.values()])
KIND_MICRO = np.array([_MICRO_CODES[k.micro] for k in KINDS.values()])
KIND_BASE_M = np.array([k.base_m for k in KINDS.values()])
MICRO = _MICRO_CODES


@dataclass(frozen=True)
class World:
    """All elements of one scene at t = 0 (ground frame), plus the road geometry for multipath.

    Attributes:
        centre: (M, 3) box centres. size: (M, 3) ``l, w, h``. yaw: (M,) heading (rad).
        velocity: (M, 2) ground velocity (m/s). kind: (M,) int64 codes into KIND_NAMES.
        label: (M,) class name to annotate, '' for unannotated world elements.
        moving: (M,) True for elements that move (drives the label's static/moving flag).
        group: (M,) int64; elements of one group never occlude each other (a rider and its
            bicycle share a group).
        road_yaw: road direction in G (rad); ``road_offset``: lateral road coordinate of the ego.
        facade_d: lateral road coordinates (left, right) of the building lines (nan: none),
            the mirrors of multipath ghosts.
    """

    centre: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    kind: np.ndarray
    label: Tuple[str, ...]
    moving: np.ndarray
    group: np.ndarray
    road_yaw: float = 0.0
    road_offset: float = 0.0
    facade_d: Tuple[float, float] = (float("nan"), float("nan"))

    def __len__(self) -> int:
        return self.centre.shape[0]

    def at(self, t: float) -> "World":
        """The same world t seconds later (constant velocities)."""
        centre = self.centre.copy()
        centre[:, :2] += self.velocity * t
        return World(centre, self.size, self.yaw, self.velocity, self.kind, self.label, self.moving,
                     self.group, self.road_yaw, self.road_offset, self.facade_d)


@dataclass
class WorldBuilder:
    """Collects elements in road coordinates ``(s, d)`` (along / left of the road centreline).

    The road runs at ``road_yaw`` in G and the ego (G origin) sits at lateral road coordinate
    ``road_offset``, so a scene is laid out along the road and then placed around the ego.
    """

    road_yaw: float = 0.0
    road_offset: float = 0.0
    facade_d: List[float] = field(default_factory=lambda: [float("nan"), float("nan")])
    _rows: List[Tuple] = field(default_factory=list)

    def road_to_ground(self, s: np.ndarray, d: np.ndarray) -> np.ndarray:
        c, n = np.cos(self.road_yaw), np.sin(self.road_yaw)
        dd = np.asarray(d, dtype=np.float64) - self.road_offset
        return np.stack([c * s - n * dd, n * s + c * dd], axis=-1)

    def add(self, kind: str, s: float, d: float, size: Sequence[float], heading: float = 0.0,
            speed: float = 0.0, label: str = "", bottom: float = 0.0, group: Optional[int] = None) -> int:
        """One element: road position (s, d), size (l, w, h), heading relative to the road
        (rad), speed along that heading (m/s), bottom height above the road (m); returns its index
        (pass it as ``group`` of elements that must not occlude it)."""
        xy = self.road_to_ground(np.float64(s), np.float64(d))
        yaw = self.road_yaw + heading
        vel = (speed * np.cos(yaw), speed * np.sin(yaw))
        l, w, h = (float(v) for v in size)
        index = len(self._rows)
        group = index if group is None else group
        self._rows.append((xy[0], xy[1], bottom + h / 2, l, w, h, yaw, vel[0], vel[1], KIND_INDEX[kind], group, label, speed != 0.0))
        return index

    def build(self) -> World:
        rows = self._rows
        num = np.array([r[:11] for r in rows], dtype=np.float64).reshape(-1, 11)
        return World(
            centre=num[:, 0:3], size=num[:, 3:6], yaw=num[:, 6], velocity=num[:, 7:9],
            kind=num[:, 9].astype(np.int64), label=tuple(r[11] for r in rows),
            moving=np.array([r[12] for r in rows], dtype=bool).reshape(-1), group=num[:, 10].astype(np.int64),
            road_yaw=self.road_yaw,
            road_offset=self.road_offset, facade_d=(float(self.facade_d[0]), float(self.facade_d[1])),
        )


# --------------------------------------------------------------------------- box geometry


def rot_z(yaw: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations about +z."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


@dataclass(frozen=True)
class Faces:
    """The five faces (+x, -x, +y, -y, top) of M boxes; the bottom rests on the ground, unseen.

    centre, normal, t1, t2: (M, 5, 3): face centre, outward unit normal and the two half-extent
    vectors spanning the face. area: (M, 5) in m^2.
    """

    centre: np.ndarray
    normal: np.ndarray
    t1: np.ndarray
    t2: np.ndarray
    area: np.ndarray


def box_faces(centre: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> Faces:
    """Faces of boxes (M, 3) centres, (M, 3) sizes, (M,) yaws."""
    rot = rot_z(yaw)  # (M, 3, 3), columns = box axes in G
    ax, ay, az = rot[:, :, 0], rot[:, :, 1], rot[:, :, 2]  # (M, 3) each
    hl, hw, hh = (size[:, i : i + 1] / 2 for i in range(3))  # (M, 1) half sizes
    normal = np.stack([ax, -ax, ay, -ay, az], axis=1)  # (M, 5, 3)
    offset = np.stack([ax * hl, -ax * hl, ay * hw, -ay * hw, az * hh], axis=1)
    t1 = np.stack([ay * hw, ay * hw, ax * hl, ax * hl, ax * hl], axis=1)
    t2 = np.stack([az * hh, az * hh, az * hh, az * hh, ay * hw], axis=1)
    l, w, h = size[:, 0], size[:, 1], size[:, 2]
    area = np.stack([w * h, w * h, l * h, l * h, l * w], axis=1)
    return Faces(centre[:, None, :] + offset, normal, t1, t2, area)


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N, M) bool: point inside box ``(x, y, z, l, w, h, yaw)`` (yaw-only boxes, any frame)."""
    rel = points[:, None, :3] - boxes[None, :, :3]  # (N, M, 3)
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    lx = c * rel[..., 0] + s * rel[..., 1]
    ly = -s * rel[..., 0] + c * rel[..., 1]
    half = boxes[:, 3:6] / 2
    return (np.abs(lx) <= half[:, 0]) & (np.abs(ly) <= half[:, 1]) & (np.abs(rel[..., 2]) <= half[:, 2])
