"""Random scene layouts: a straight road with its sides (buildings, parking, sidewalks, trees,
poles, parked bicycles) and the road users on it, laid out in road coordinates (s along the road,
d to its left) by :class:`~mvfan.sim.world.WorldBuilder`.

``vod_scene`` follows an old-town street of Delft (narrow, many cyclists, pedestrians and parked
bicycles); ``astyx_scene`` a wider suburban road (mostly cars, parked rows, some trucks and buses).
Class sizes are means and spreads of annotated objects (Astyx: measured on the release's labels).
"""

from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from mvfan.sim.world import World, WorldBuilder

Size = Tuple[Tuple[float, float, float], Tuple[float, float, float]]  # (mean l, w, h), (std l, w, h)

# label -> (world kind, size): VoD class names
VOD_ACTORS: Dict[str, Tuple[str, Size]] = {
    "Car": ("car", ((4.2, 1.8, 1.5), (0.35, 0.08, 0.10))),
    "Pedestrian": ("pedestrian", ((0.6, 0.6, 1.75), (0.12, 0.10, 0.10))),
    "Cyclist": ("cycle", ((1.85, 0.7, 1.75), (0.12, 0.08, 0.08))),
    "rider": ("rider", ((0.75, 0.55, 1.6), (0.08, 0.06, 0.08))),
    "bicycle": ("bicycle", ((1.85, 0.65, 1.15), (0.12, 0.08, 0.08))),
    "bicycle_rack": ("rack", ((3.0, 2.0, 1.3), (0.0, 0.3, 0.1))),
    "human_depiction": ("depiction", ((0.5, 0.5, 1.7), (0.1, 0.1, 0.2))),
    "moped_scooter": ("moped", ((1.8, 0.7, 1.2), (0.15, 0.08, 0.08))),
    "motor": ("motorbike", ((2.1, 0.8, 1.3), (0.15, 0.08, 0.08))),
    "ride_other": ("moped", ((1.3, 0.7, 1.3), (0.2, 0.1, 0.1))),
    "ride_uncertain": ("moped", ((1.5, 0.7, 1.3), (0.2, 0.1, 0.1))),
    "truck": ("truck", ((8.0, 2.5, 3.3), (2.0, 0.15, 0.3))),
    "vehicle_other": ("van", ((3.0, 1.5, 1.8), (0.5, 0.15, 0.2))),
}
# Astyx class names; sizes measured on the 410 released training frames (DATASETS.md)
ASTYX_ACTORS: Dict[str, Tuple[str, Size]] = {
    "Car": ("car", ((4.14, 1.79, 1.61), (0.48, 0.11, 0.23))),
    "Truck": ("truck", ((9.42, 2.58, 3.46), (2.49, 0.32, 0.49))),
    "Bus": ("bus", ((13.15, 2.65, 2.88), (2.62, 0.18, 0.12))),
    "Person": ("pedestrian", ((0.49, 0.57, 1.75), (0.12, 0.08, 0.10))),
    "Trailer": ("trailer", ((3.8, 1.71, 2.13), (1.11, 0.25, 0.37))),
    "Cyclist": ("cyclist", ((1.46, 0.63, 1.77), (0.17, 0.09, 0.05))),
    "Towed Object": ("trailer", ((2.7, 1.72, 1.5), (0.24, 0.08, 0.3))),
    "Other Vehicle": ("van", ((3.23, 1.06, 1.48), (0.3, 0.1, 0.1))),
    "Motorcyclist": ("motorbike", ((2.0, 1.03, 1.5), (0.15, 0.08, 0.08))),
}


def _size(rng: np.random.Generator, size: Size) -> np.ndarray:
    mean, std = np.asarray(size[0]), np.asarray(size[1])
    return np.maximum(mean + std * rng.standard_normal(3), 0.4 * mean)


def add_actor(b: WorldBuilder, rng: np.random.Generator, table: Dict[str, Tuple[str, Size]], label: str,
              s: float, d: float, heading: float = 0.0, speed: float = 0.0, bottom: float = 0.0,
              size: Optional[Sequence[float]] = None, group: Optional[int] = None) -> Tuple[np.ndarray, int]:
    """An annotated road user; returns its size (l, w, h) and element index."""
    kind, mean = table[label]
    size = _size(rng, mean) if size is None else np.asarray(size, dtype=np.float64)
    return size, b.add(kind, s, d, size, heading, speed, label, bottom, group)


def _facades(b: WorldBuilder, rng: np.random.Generator, side: int, d_face: float, s_range: Tuple[float, float], height: Tuple[float, float]) -> None:
    """Building blocks whose road-facing side is the line d = d_face; gaps are side streets."""
    s = s_range[0]
    while s < s_range[1]:
        length = rng.uniform(6.0, 30.0)
        if rng.random() < 0.85:
            b.add("facade", s + length / 2, d_face + side * 4.0, (length, 8.0, rng.uniform(*height)))
        s += length + (rng.uniform(3.0, 12.0) if rng.random() < 0.3 else 0.0)


def _row(rng: np.random.Generator, s_range: Tuple[float, float], spacing: Tuple[float, float]) -> np.ndarray:
    """Positions along the road at random spacings (poles, trees, parking slots)."""
    s = s_range[0] + rng.uniform(0, spacing[1])
    out = []
    while s < s_range[1]:
        out.append(s)
        s += rng.uniform(*spacing)
    return np.array(out)


def _trees(b: WorldBuilder, rng: np.random.Generator, d: float, s_range: Tuple[float, float], spacing: Tuple[float, float]) -> None:
    for s in _row(rng, s_range, spacing):
        trunk = rng.uniform(2.5, 4.0)
        b.add("trunk", s, d, (0.3, 0.3, trunk))
        crown = rng.uniform(3.0, 5.5)
        b.add("canopy", s, d, (crown, crown, rng.uniform(2.5, 4.5)), bottom=trunk - 0.3)


def _parked_row(b: WorldBuilder, rng: np.random.Generator, table, d: float, s_range, occupancy: float, labels=("Car",), weights=(1.0,)) -> None:
    for s in _row(rng, s_range, (5.2, 7.0)):
        if rng.random() < occupancy:
            label = rng.choice(labels, p=weights)
            add_actor(b, rng, table, str(label), s, d + rng.normal(0, 0.15), heading=rng.choice([0.0, np.pi]) + rng.normal(0, 0.03))


def _bicycle_cluster(b: WorldBuilder, rng: np.random.Generator, s: float, d: float) -> None:
    """Parked bicycles side by side, perpendicular to the road, sometimes in a rack (VoD
    annotates the rack box around them as well)."""
    n = 1 + rng.poisson(2.5)
    heading = np.pi / 2 + rng.choice([0.0, np.pi]) + rng.normal(0, 0.1)
    for k in range(n):
        add_actor(b, rng, VOD_ACTORS, "bicycle", s + 0.65 * k, d, heading=heading)
    if rng.random() < 0.4:
        size = (0.65 * n + 0.5, rng.uniform(1.7, 2.4), rng.uniform(1.1, 1.4))
        add_actor(b, rng, VOD_ACTORS, "bicycle_rack", s + 0.65 * (n - 1) / 2, d, size=size)


def _vod_side(b: WorldBuilder, rng: np.random.Generator, side: int, half: float) -> None:
    """One side of a Delft street: parking strip, sidewalk, buildings or greenery, people, bicycles."""
    park = 2.0 if rng.random() < 0.45 else 0.0
    walk = rng.uniform(1.5, 4.0)
    d_walk = side * (half + park)  # inner edge of the sidewalk
    d_face = side * (half + park + walk)
    if rng.random() < 0.75:
        _facades(b, rng, side, d_face, (-15.0, 90.0), (4.0, 14.0))
        b.facade_d[0 if side > 0 else 1] = d_face
    else:  # canal or park side: trees and hedges
        _trees(b, rng, d_face + side * rng.uniform(1, 4), (-10.0, 80.0), (7.0, 15.0))
    if park:
        _parked_row(b, rng, VOD_ACTORS, side * (half + 1.0), (-10.0, 75.0), 0.65, ("Car", "vehicle_other", "truck"), (0.93, 0.05, 0.02))
    b.add("curb", 35.0, side * (half + park) + side * 0.1, (90.0, 0.2, 0.12))
    for s in _row(rng, (-10.0, 80.0), (10.0, 30.0)):
        b.add("pole", s, d_walk + side * 0.3, (0.15, 0.15, rng.uniform(3.0, 7.0)))
    for _ in range(rng.poisson(5.0)):
        size = (0.25, 0.25, 0.9) if rng.random() < 0.6 else (rng.uniform(0.4, 1.5), 0.5, rng.uniform(0.8, 1.4))
        b.add("furniture", rng.uniform(-5, 70), d_walk + side * rng.uniform(0.3, walk), size)
    if rng.random() < 0.4:
        _trees(b, rng, d_walk + side * 0.8, (-10.0, 80.0), (8.0, 15.0))
    for _ in range(rng.poisson(0.6)):
        b.add("hedge", rng.uniform(0, 60), d_face - side * 0.5, (rng.uniform(2, 10), 0.8, rng.uniform(0.8, 1.5)))
    for _ in range(rng.poisson(1.8)):
        _bicycle_cluster(b, rng, rng.uniform(-5, 55), d_face - side * 1.0)
    for _ in range(rng.poisson(0.3)):
        add_actor(b, rng, VOD_ACTORS, "moped_scooter", rng.uniform(0, 50), d_walk + side * 0.8, heading=np.pi / 2 * side)
    for _ in range(rng.poisson(0.06)):
        add_actor(b, rng, VOD_ACTORS, "human_depiction", rng.uniform(0, 50), d_face - side * 0.4)
    for _ in range(rng.poisson(2.0)):
        _pedestrian(b, rng, rng.uniform(-5, 60), d_walk + side * rng.uniform(0.4, walk - 0.4))


def _pedestrian(b: WorldBuilder, rng: np.random.Generator, s: float, d: float, table=VOD_ACTORS, label="Pedestrian") -> None:
    if rng.random() < 0.7:
        add_actor(b, rng, table, label, s, d, heading=rng.choice([0.0, np.pi]) + rng.normal(0, 0.15), speed=rng.uniform(1.0, 1.6))
    else:
        add_actor(b, rng, table, label, s, d, heading=rng.uniform(-np.pi, np.pi))


def _with_rider(b: WorldBuilder, rng: np.random.Generator, label: str, s: float, d: float, heading: float, speed: float) -> None:
    """A two-wheeler and the 'rider' box VoD annotates on top of it (same position and heading)."""
    _, index = add_actor(b, rng, VOD_ACTORS, label, s, d, heading, speed)
    add_actor(b, rng, VOD_ACTORS, "rider", s, d, heading, speed, bottom=0.15, group=index)


def _vod_traffic(b: WorldBuilder, rng: np.random.Generator, half: float, lane: float) -> None:
    """Road users on the carriageway; right-hand traffic (d < 0 drives along +s)."""
    for _ in range(rng.poisson(1.3)):
        side = rng.choice([-1, 1])
        s = rng.uniform(7.0, 70.0) if side < 0 else rng.uniform(-5.0, 70.0)
        add_actor(b, rng, VOD_ACTORS, "Car", s, side * lane, heading=0.0 if side < 0 else np.pi, speed=rng.uniform(3.0, 12.0))
    for _ in range(rng.poisson(1.5)):
        side = rng.choice([-1, 1])
        speed = rng.uniform(3.0, 7.0) if rng.random() < 0.85 else 0.0
        _with_rider(b, rng, "Cyclist", rng.uniform(-5.0, 60.0), side * (half - 0.7), 0.0 if side < 0 else np.pi, speed)
    two_wheelers = (("moped_scooter", 0.25, (4, 9)), ("motor", 0.06, (5, 12)), ("ride_other", 0.05, (1, 4)), ("ride_uncertain", 0.05, (1, 4)))
    for label, rate, speeds in two_wheelers:
        for _ in range(rng.poisson(rate)):
            side = rng.choice([-1, 1])
            _with_rider(b, rng, label, rng.uniform(-5.0, 60.0), side * (half - 0.8), 0.0 if side < 0 else np.pi, rng.uniform(*speeds))
    for label, rate in (("truck", 0.08), ("vehicle_other", 0.1)):
        for _ in range(rng.poisson(rate)):
            add_actor(b, rng, VOD_ACTORS, label, rng.uniform(8.0, 70.0), lane, heading=np.pi, speed=rng.uniform(2.0, 10.0))
    for _ in range(rng.poisson(0.4)):  # crossing the street
        heading = rng.choice([-1, 1]) * np.pi / 2
        add_actor(b, rng, VOD_ACTORS, "Pedestrian", rng.uniform(5.0, 45.0), rng.uniform(-half, half), heading, rng.uniform(1.0, 1.6))


def vod_scene(rng: np.random.Generator) -> World:
    """A random Delft street around the ego vehicle (which drives in the right lane)."""
    half = rng.uniform(2.8, 6.0)  # carriageway half width, bicycle lanes included
    lane = max(half - 2.4, 1.0)  # centre of the car lanes
    b = WorldBuilder(road_yaw=rng.normal(0.0, 0.06), road_offset=-lane + rng.normal(0.0, 0.2))
    for side in (1, -1):
        _vod_side(b, rng, side, half)
    _vod_traffic(b, rng, half, lane)
    return b.build()


# Surroundings of an Astyx road: (probability, share of sides built up, max building setback m)
ASTYX_SURROUNDINGS = {"urban": (0.3, 0.95, 8.0), "suburban": (0.5, 0.6, 30.0), "open": (0.2, 0.1, 40.0)}


def _astyx_side(b: WorldBuilder, rng: np.random.Generator, side: int, half: float, built: float, setback: float) -> None:
    """One side of the road: parked rows, sidewalk, buildings set back or greenery."""
    park = 2.2 if rng.random() < 0.4 else 0.0
    walk = rng.uniform(2.0, 5.0)
    d_walk = side * (half + park)
    d_face = side * (half + park + walk + rng.uniform(0.0, setback))
    if rng.random() < built:
        _facades(b, rng, side, d_face, (-10.0, 130.0), (4.0, 12.0))
        b.facade_d[0 if side > 0 else 1] = d_face
    else:
        _trees(b, rng, d_face, (-10.0, 120.0), (6.0, 14.0))
        if rng.random() < 0.5:
            b.add("fence", 55.0, d_face - side * 1.0, (130.0, 0.1, 1.5))
    if rng.random() < 0.25:  # guardrail at the curb
        b.add("guardrail", 55.0, side * (half + 0.3), (130.0, 0.2, 0.8), bottom=0.2)
    if park:
        labels = ("Car", "Truck", "Trailer", "Other Vehicle", "Towed Object")
        _parked_row(b, rng, ASTYX_ACTORS, side * (half + 1.1), (-5.0, 85.0), 0.45, labels, (0.97, 0.015, 0.01, 0.003, 0.002))
    b.add("curb", 55.0, side * (half + park) + side * 0.1, (130.0, 0.2, 0.12))
    for s in _row(rng, (-10.0, 120.0), (15.0, 40.0)):
        b.add("pole", s, d_walk + side * 0.3, (0.2, 0.2, rng.uniform(4.0, 9.0)))
    for _ in range(rng.poisson(3.0)):
        b.add("furniture", rng.uniform(-5, 110), d_walk + side * rng.uniform(0.3, walk), (rng.uniform(0.3, 1.5), 0.4, rng.uniform(0.8, 2.0)))
    if rng.random() < 0.5:
        _trees(b, rng, d_walk + side * 1.0, (-10.0, 120.0), (8.0, 18.0))
    for _ in range(rng.poisson(0.6)):
        b.add("hedge", rng.uniform(0, 100), d_walk + side * (walk - 0.5), (rng.uniform(3, 15), 1.0, rng.uniform(0.8, 1.8)))
    for _ in range(rng.poisson(0.06)):
        _pedestrian(b, rng, rng.uniform(5, 80), d_walk + side * rng.uniform(0.4, walk - 0.4), ASTYX_ACTORS, "Person")


def _astyx_traffic(b: WorldBuilder, rng: np.random.Generator, lanes: int, lane_w: float, ego_lane: int) -> None:
    """Moving traffic in all lanes (right-hand), a few heavy vehicles and two-wheelers."""
    labels = ("Car", "Truck", "Bus", "Other Vehicle", "Motorcyclist", "Cyclist")
    rates = (2.2, 0.17, 0.08, 0.003, 0.004, 0.02)
    for label, rate in zip(labels, rates):
        for _ in range(rng.poisson(rate)):
            k = int(rng.integers(0, lanes))
            side = rng.choice([-1, 1])
            d = side * lane_w * (k + 0.5)
            near_ego = side < 0 and k == ego_lane
            # annotated traffic thins out with range (density falling linearly to 0 at 110 m)
            s = rng.triangular(-5.0, 9.0, 110.0) if not near_ego else rng.triangular(9.0, 9.0, 110.0)
            heading = 0.0 if side < 0 else np.pi
            if label == "Cyclist":
                d, speed = side * (lanes * lane_w - 0.6), rng.uniform(3.0, 7.0)
            else:
                speed = 0.0 if rng.random() < 0.1 else rng.uniform(5.0, 16.0)  # some wait in a queue
            size, _ = add_actor(b, rng, ASTYX_ACTORS, label, s, d, heading, speed)
            if label == "Truck" and rng.random() < 0.15:  # a trailer behind the truck
                trailer = _size(rng, ASTYX_ACTORS["Trailer"][1])
                back = -np.cos(heading) * (size[0] + trailer[0]) / 2 - np.cos(heading) * 0.5
                add_actor(b, rng, ASTYX_ACTORS, "Trailer", s + back, d, heading, speed, size=trailer)


def astyx_scene(rng: np.random.Generator) -> World:
    """A random road (urban, suburban or open surroundings), 1-2 lanes a direction, the ego in
    one of the right-hand lanes."""
    lanes, lane_w = int(rng.integers(1, 3)), 3.3
    half = lanes * lane_w + rng.uniform(0.0, 1.0)
    ego_lane = int(rng.integers(0, lanes))
    b = WorldBuilder(road_yaw=rng.normal(0.0, 0.05), road_offset=-lane_w * (ego_lane + 0.5) + rng.normal(0, 0.3))
    names = list(ASTYX_SURROUNDINGS)
    kind = names[rng.choice(len(names), p=[v[0] for v in ASTYX_SURROUNDINGS.values()])]
    _, built, setback = ASTYX_SURROUNDINGS[kind]
    for side in (1, -1):
        _astyx_side(b, rng, side, half, built, setback)
    _astyx_traffic(b, rng, lanes, lane_w, ego_lane)
    return b.build()
