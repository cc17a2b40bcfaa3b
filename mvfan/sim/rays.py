"""Line of sight: scatterer candidates on visible faces and the vectorised ray-box occlusion test."""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from mvfan.sim.world import KIND_OPACITY, Faces, World, box_faces


def visible_faces(faces: Faces, origin: np.ndarray) -> np.ndarray:
    """(M, 5) projected areas ``area * cos(incidence)`` of the faces seen from ``origin``; 0 when
    a face turns away (a box shows the sensor at most three of its faces)."""
    to_sensor = origin[None, None, :] - faces.centre  # (M, 5, 3)
    dist = np.linalg.norm(to_sensor, axis=-1)
    cos_inc = np.einsum("mfk,mfk->mf", faces.normal, to_sensor) / np.maximum(dist, 1e-9)
    return faces.area * np.clip(cos_inc, 0.0, None)


def sample_on_faces(faces: Faces, weight: np.ndarray, counts: np.ndarray, rng: np.random.Generator,
                    base_m: Optional[np.ndarray] = None) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Draw ``counts[m]`` points on the faces of box m, a face chosen with probability ~ ``weight``.

    ``base_m`` (M,): where > 0, heights on the side faces follow an exponential of that scale
    above the box bottom (truncated to the face) instead of a uniform distribution.
    Returns (points (N, 3), element index (N,), outward face normal (N, 3)).
    """
    elem = np.repeat(np.arange(len(counts)), counts)
    if elem.size == 0:
        return np.zeros((0, 3)), elem, np.zeros((0, 3))
    cum = np.cumsum(weight[elem], axis=1)  # (N, 5)
    u = rng.random(elem.size) * cum[:, -1]
    face = np.minimum((u[:, None] > cum).sum(axis=1), 4)
    a, b = rng.uniform(-1.0, 1.0, (2, elem.size, 1))
    if base_m is not None:
        scale = base_m[elem]
        side = (face < 4) & (scale > 0)
        height = 2.0 * np.linalg.norm(faces.t2[elem[side], face[side]], axis=1)
        s = scale[side]
        rise = -s * np.log1p(-rng.random(s.size) * -np.expm1(-height / s))  # truncated exponential
        b[side, 0] = 2.0 * rise / height - 1.0
    pts = faces.centre[elem, face] + a * faces.t1[elem, face] + b * faces.t2[elem, face]
    return pts, elem, faces.normal[elem, face]


def _azimuth_intervals(world: World, origin: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per element, the ground-plane azimuth interval [lo, hi] its footprint covers seen from the
    sensor, and its smallest horizontal distance. A footprint that contains the sensor or wraps
    around +-pi gets the full circle, so the prefilter never drops a real intersection."""
    c, s = np.cos(world.yaw), np.sin(world.yaw)
    hl, hw = world.size[:, 0] / 2, world.size[:, 1] / 2
    sx = np.array([1, 1, -1, -1])[None, :]
    sy = np.array([1, -1, -1, 1])[None, :]
    cx = world.centre[:, 0:1] + c[:, None] * hl[:, None] * sx - s[:, None] * hw[:, None] * sy - origin[0]
    cy = world.centre[:, 1:2] + s[:, None] * hl[:, None] * sx + c[:, None] * hw[:, None] * sy - origin[1]
    ang = np.arctan2(cy, cx)  # (M, 4)
    lo, hi = ang.min(axis=1), ang.max(axis=1)
    wrap = (hi - lo) > np.pi
    rel = np.stack([world.centre[:, 0] - origin[0], world.centre[:, 1] - origin[1]], axis=1)
    local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], axis=1)
    inside = (np.abs(local[:, 0]) <= hl) & (np.abs(local[:, 1]) <= hw)
    full = wrap | inside
    lo = np.where(full, -np.inf, lo)
    hi = np.where(full, np.inf, hi)
    rmin = np.maximum(np.hypot(rel[:, 0], rel[:, 1]) - np.hypot(hl, hw), 0.0)
    return lo, hi, rmin


def segment_hits(origin: np.ndarray, points: np.ndarray, centre: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(P,) True where the segment origin -> points[p] passes through box p before reaching the
    point (slab test in the box frame; all arrays paired row by row)."""
    c, s = np.cos(yaw), np.sin(yaw)
    o = origin[None, :] - centre  # (P, 3)
    d = points - origin[None, :]
    o_l = np.stack([c * o[:, 0] + s * o[:, 1], -s * o[:, 0] + c * o[:, 1], o[:, 2]], axis=1)
    d_l = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
    half = size / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o_l) / d_l
        t2 = (half - o_l) / d_l
    # fmax/fmin skip the NaN of a ray that grazes a slab boundary (0 / 0).
    t_near = np.fmax.reduce(np.minimum(t1, t2), axis=1)
    t_far = np.fmin.reduce(np.maximum(t1, t2), axis=1)
    # The point itself lies on its own surface; only an entry well before it blocks the ray.
    return (t_near <= t_far) & (t_far > 0.0) & (t_near < 1.0 - 1e-6)


def occlusion_pairs(world: World, origin: np.ndarray, points: np.ndarray, source: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Candidate (point, element) pairs that could block the ray, after the azimuth/range prefilter."""
    occluder = KIND_OPACITY[world.kind] > 0
    lo, hi, rmin = _azimuth_intervals(world, origin)
    rel = points[:, :2] - origin[None, :2]
    az = np.arctan2(rel[:, 1], rel[:, 0])
    rng_xy = np.hypot(rel[:, 0], rel[:, 1])
    mask = (az[:, None] >= lo[None, :]) & (az[:, None] <= hi[None, :]) & (rng_xy[:, None] > rmin[None, :])
    mask &= occluder[None, :]
    # a point is never occluded by its own element or its group (rider and bicycle)
    own_group = np.where(source >= 0, world.group[np.maximum(source, 0)], -1)
    mask &= own_group[:, None] != world.group[None, :]
    return np.nonzero(mask)


def line_of_sight(world: World, origin: np.ndarray, points: np.ndarray, source: np.ndarray,
                  rng: Optional[np.random.Generator] = None) -> np.ndarray:
    """Visibility of scatterers from the sensor at ``origin`` (G frame).

    With ``rng``: (N,) bool, each crossed element blocking the ray with its kind's opacity.
    Without: (N,) float, the expected transmission (product of ``1 - opacity`` of crossed elements).
    ``source``: (N,) element of each point (-1 for ground/clutter), never its own occluder.
    """
    n = points.shape[0]
    i, j = occlusion_pairs(world, origin, points, source)
    hit = segment_hits(origin, points[i], world.centre[j], world.size[j], world.yaw[j])
    i, j = i[hit], j[hit]
    opacity = KIND_OPACITY[world.kind[j]]
    if rng is not None:
        blocked = rng.random(i.size) < opacity
        return np.bincount(i[blocked], minlength=n) == 0
    log_t = np.bincount(i, weights=np.log(np.clip(1.0 - opacity, 1e-6, None)), minlength=n)
    return np.exp(log_t)


def probe_points(world: World, origin: np.ndarray, elements: np.ndarray, per_element: int, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
    """``per_element`` points on the visible faces of each given element (for occlusion levels);
    returns (points (len * per_element, 3), element index)."""
    if elements.size == 0:
        return np.zeros((0, 3)), elements
    faces = box_faces(world.centre[elements], world.size[elements], world.yaw[elements])
    weight = visible_faces(faces, origin)
    weight[weight.sum(axis=1) <= 0] = 1.0  # degenerate view: spread the probes over all faces
    counts = np.full(elements.size, per_element)
    pts, local, _ = sample_on_faces(faces, weight, counts, rng)
    return pts, elements[local]
