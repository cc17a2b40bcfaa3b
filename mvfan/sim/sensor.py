"""The radar: which scatterers it detects, what it measures, and the clutter it adds.

One scan, in five steps (every step vectorised over all candidates of the scan):

1. candidates on the faces each element turns to the sensor, their number ~ density x projected
   area x (10 m / r)^beta, plus ground patches;
2. radar equation with Swerling-1 fading: ``excess = K + rcs + F + pattern - 40 log10 r`` and a
   detection where ``excess > 0``; then line of sight (:mod:`mvfan.sim.rays`);
3. Doppler of the true geometry (object velocity with micro-Doppler minus sensor velocity);
4. clutter derived from detections: multipath ghosts behind building lines and below the road,
   sidelobe ghosts of strong scatterers; then measurement noise in range, azimuth, elevation and
   Doppler;
5. false alarms, and one detection per range/azimuth/Doppler resolution cell (the strongest).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Tuple

import numpy as np

from mvfan.sim.rays import line_of_sight, sample_on_faces, visible_faces
from mvfan.sim.world import (KIND_BASE_M, KIND_DENSITY, KIND_MICRO, KIND_RCS_DB, KIND_RCS_STD_DB,
                             KIND_SPECULAR, MICRO, World, box_faces)

# Source codes of detections that no world element produced (element indices are >= 0).
GROUND, MULTIPATH, SIDELOBE, FALSE_ALARM, GROUND_BOUNCE = -1, -2, -3, -4, -5
UNLABELLED_ACTOR = -6  # a road user outside the annotated set (frame level only)
# Ground patches (road texture, curbs, manholes): weak, and weaker at grazing incidence.
GROUND_RCS_DB, GROUND_RCS_STD_DB = -24.0, 6.0


@dataclass(frozen=True)
class SensorModel:
    """Constants of one radar (see docs/simulator.md for where each value comes from)."""

    height_m: float  # sensor above the road surface
    ground_up: Tuple[float, float, float]  # road normal in the sensor frame (mount tilt)
    lever_arm_m: float  # sensor ahead of the rear axle: a yaw rate gives it a lateral velocity
    range_m: Tuple[float, float]  # min / max detection range
    azimuth_fov_deg: float  # half width
    elevation_fov_deg: float  # half width
    budget_db: float  # K: excess over threshold of a 1 m^2 scatterer at 1 m
    pattern_loss_db: Tuple[float, float]  # antenna loss at the azimuth / elevation FOV edge
    density_scale: float  # multiplies every kind's candidate density
    range_exponent: float  # candidates ~ (10 m / r) ** range_exponent
    max_candidates: int  # per element and scan
    sigma_range_m: float
    sigma_azimuth_deg: float
    sigma_elevation_deg: float
    sigma_doppler_ms: float
    sigma_rcs_db: float
    cell: Tuple[float, float, float]  # resolution: range (m), azimuth (deg), Doppler (m/s)
    ego_error: Tuple[float, float]  # ego-speed estimate: relative and absolute (m/s) error
    ground_rate: float  # ground candidates per scan
    ground_range_m: float
    noise_rate: float  # false alarms per scan
    noise_doppler_ms: float  # false alarms' Doppler spans +- this
    multipath_prob: float  # chance that a moving object's detection has a mirror ghost
    multipath_loss_db: Tuple[float, float]  # uniform range of the ghost's extra loss
    ground_bounce_prob: float  # chance that a detection also appears mirrored below the road
    ground_bounce_loss_db: Tuple[float, float]
    sidelobe_db: float  # a detection this far above threshold also shows a sidelobe ghost
    sidelobe_offset_deg: Tuple[float, float]

    def replace(self, **changes) -> "SensorModel":
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values.update(changes)
        return SensorModel(**values)


@dataclass(frozen=True)
class Detections:
    """Measured points of one scan in that scan's sensor frame (float64 arrays, N rows).

    xyz (N, 3); v_r: relative radial velocity (m/s, negative approaching); v_r_comp: ego-motion
    compensated; rcs: estimated RCS (dBsm); excess_db: SNR above the detection threshold;
    source: (N,) int64 element index, or GROUND, MULTIPATH, SIDELOBE, FALSE_ALARM (< 0).
    """

    xyz: np.ndarray
    v_r: np.ndarray
    v_r_comp: np.ndarray
    rcs: np.ndarray
    excess_db: np.ndarray
    source: np.ndarray


@dataclass(frozen=True)
class _Scatter:
    """True scatterers in G before measurement."""

    pos: np.ndarray  # (N, 3)
    vel: np.ndarray  # (N, 3) velocity of the scattering surface (with micro-Doppler)
    rcs: np.ndarray  # (N,) RCS including the fading of this scan (dBsm)
    excess: np.ndarray  # (N,)
    source: np.ndarray  # (N,)

    @staticmethod
    def cat(parts) -> "_Scatter":
        return _Scatter(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(_Scatter)))

    def take(self, mask) -> "_Scatter":
        return _Scatter(self.pos[mask], self.vel[mask], self.rcs[mask], self.excess[mask], self.source[mask])


@dataclass(frozen=True)
class Pose:
    """Sensor pose and motion in G: rotation (3, 3) sensor -> G, origin (3,), velocity (3,) and
    the ego-motion estimate used for compensation (3,)."""

    rotation: np.ndarray
    origin: np.ndarray
    velocity: np.ndarray
    velocity_estimate: np.ndarray

    def to_sensor(self, pos: np.ndarray) -> np.ndarray:
        return (pos - self.origin) @ self.rotation  # R^T (p - o), row-wise


def _spherical(q: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    r = np.linalg.norm(q, axis=1)
    return r, np.arctan2(q[:, 1], q[:, 0]), np.arcsin(np.clip(q[:, 2] / np.maximum(r, 1e-9), -1, 1))


def _excess(sensor: SensorModel, rcs: np.ndarray, q: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(excess over threshold (N,), in-FOV mask (N,)) of scatterers at sensor-frame q with RCS rcs."""
    r, az, el = _spherical(q)
    az_fov, el_fov = np.radians(sensor.azimuth_fov_deg), np.radians(sensor.elevation_fov_deg)
    in_fov = (r >= sensor.range_m[0]) & (r <= sensor.range_m[1]) & (np.abs(az) <= az_fov) & (np.abs(el) <= el_fov)
    pattern = -sensor.pattern_loss_db[0] * (az / az_fov) ** 2 - sensor.pattern_loss_db[1] * (el / el_fov) ** 2
    return sensor.budget_db + rcs + pattern - 40.0 * np.log10(np.maximum(r, 1e-3)), in_fov


def _fading_db(rng: np.random.Generator, n: int) -> np.ndarray:
    """Swerling-1 fluctuation: exponentially distributed power, in dB."""
    return 10.0 * np.log10(np.maximum(rng.exponential(1.0, n), 1e-12))


def _object_candidates(world: World, pose: Pose, sensor: SensorModel, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    faces = box_faces(world.centre, world.size, world.yaw)
    proj = visible_faces(faces, pose.origin)  # (M, 5)
    dist = np.linalg.norm(world.centre - pose.origin, axis=1)
    lam = KIND_DENSITY[world.kind] * sensor.density_scale * proj.sum(axis=1)
    lam *= (10.0 / np.maximum(dist, 3.0)) ** sensor.range_exponent
    lam = np.minimum(lam, sensor.max_candidates)
    return sample_on_faces(faces, proj, rng.poisson(lam), rng, KIND_BASE_M[world.kind])


def _ground_candidates(pose: Pose, sensor: SensorModel, rng: np.random.Generator) -> np.ndarray:
    n = rng.poisson(sensor.ground_rate)
    heading = np.arctan2(pose.rotation[1, 0], pose.rotation[0, 0])
    r = rng.uniform(sensor.range_m[0] + 1.0, sensor.ground_range_m, n)
    a = heading + rng.uniform(-1, 1, n) * np.radians(sensor.azimuth_fov_deg)
    return np.stack([pose.origin[0] + r * np.cos(a), pose.origin[1] + r * np.sin(a), np.zeros(n)], axis=1)


def _micro_velocity(world: World, src: np.ndarray, u: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) velocity of each scattering surface: the body's velocity plus limbs, wheels, leaves."""
    n = src.size
    vel = np.zeros((n, 3))
    obj = src >= 0
    s = src[obj]
    vel[obj, :2] = world.velocity[s]
    speed = np.hypot(world.velocity[s, 0], world.velocity[s, 1])
    heading = np.stack([np.cos(world.yaw[s]), np.sin(world.yaw[s])], axis=1)
    micro = KIND_MICRO[world.kind[s]]
    along = np.zeros(s.size)
    walker = micro == MICRO["walker"]
    along[walker] = speed[walker] * rng.normal(0.0, 0.5, walker.sum())  # arms and legs swing
    wheel_share = np.select([micro == MICRO["cycle"], micro == MICRO["wheels"]], [0.4, 0.12], 0.0)
    on_wheel = rng.random(s.size) < wheel_share  # a wheel's rim moves between 0 and 2 v
    along[on_wheel] = speed[on_wheel] * rng.uniform(-1.0, 1.0, on_wheel.sum())
    vel[obj, :2] += along[:, None] * heading
    # standing people sway, leaves move in the wind: a small radial jitter
    radial = np.where((walker & (speed == 0)) | (micro == MICRO["foliage"]), rng.normal(0.0, 0.06, s.size), 0.0)
    vel[obj] += radial[:, None] * u[obj]
    return vel


def detect_scatterers(world: World, pose: Pose, sensor: SensorModel, rng: np.random.Generator) -> _Scatter:
    """Steps 1-3: detected, visible scatterers of one scan (true positions, G frame)."""
    pts, src, normal = _object_candidates(world, pose, sensor, rng)
    ground = _ground_candidates(pose, sensor, rng)
    pts = np.concatenate([pts, ground])
    src = np.concatenate([src, np.full(len(ground), GROUND)])
    normal = np.concatenate([normal, np.tile([0.0, 0.0, 1.0], (len(ground), 1))])
    to_sensor = pose.origin - pts
    dist = np.maximum(np.linalg.norm(to_sensor, axis=1), 1e-6)
    cos_inc = np.clip(np.einsum("nk,nk->n", normal, to_sensor) / dist, 0.02, 1.0)
    obj = src >= 0
    k = world.kind[src[obj]]
    rcs = np.empty(src.size)
    rcs[obj] = KIND_RCS_DB[k] + KIND_RCS_STD_DB[k] * rng.standard_normal(k.size) + 10 * KIND_SPECULAR[k] * np.log10(cos_inc[obj])
    # ground: cos_inc is the sine of the grazing angle; 0.1 ~ 6 deg
    rcs[~obj] = GROUND_RCS_DB + GROUND_RCS_STD_DB * rng.standard_normal((~obj).sum()) + 10 * np.log10(cos_inc[~obj] / 0.1)
    rcs += _fading_db(rng, src.size)
    excess, in_fov = _excess(sensor, rcs, pose.to_sensor(pts))
    keep = in_fov & (excess > 0)
    pts, src, rcs, excess, dist = pts[keep], src[keep], rcs[keep], excess[keep], dist[keep]
    seen = line_of_sight(world, pose.origin, pts, src, rng)
    pts, src, rcs, excess, dist = pts[seen], src[seen], rcs[seen], excess[seen], dist[seen]
    u = (pts - pose.origin) / dist[:, None]
    return _Scatter(pts, _micro_velocity(world, src, u, rng), rcs, excess, src)


def multipath_ghosts(world: World, det: _Scatter, pose: Pose, sensor: SensorModel, rng: np.random.Generator) -> _Scatter:
    """Mirror images of moving objects' detections across the building line on their side: the
    wave bounces off the facade, so the radar sees the object (and its mirrored velocity) behind it."""
    mov = (det.source >= 0) & world.moving[np.maximum(det.source, 0)]
    mov &= rng.random(det.source.size) < sensor.multipath_prob
    part = det.take(mov)
    c, s = np.cos(world.road_yaw), np.sin(world.road_yaw)
    along = c * part.pos[:, 0] + s * part.pos[:, 1]
    lat = -s * part.pos[:, 0] + c * part.pos[:, 1] + world.road_offset
    wall = np.where(lat >= 0, world.facade_d[0], world.facade_d[1])
    ok = np.isfinite(wall) & (np.abs(wall) > np.abs(lat))
    lat2 = 2 * wall[ok] - lat[ok]
    d = lat2 - world.road_offset
    pos = np.stack([c * along[ok] - s * d, s * along[ok] + c * d, part.pos[ok, 2]], axis=1)
    vel = part.vel[ok].copy()
    v_lat = -s * vel[:, 0] + c * vel[:, 1]
    vel[:, 0] += 2 * s * v_lat  # reflect the lateral (road-normal) velocity component
    vel[:, 1] -= 2 * c * v_lat
    # the facade's reflection loss; the longer path is in the radar equation of the ghost range
    rcs = part.rcs[ok] - rng.uniform(*sensor.multipath_loss_db, pos.shape[0])
    excess, in_fov = _excess(sensor, rcs, pose.to_sensor(pos))
    keep = in_fov & (excess > 0)
    return _Scatter(pos[keep], vel[keep], rcs[keep], excess[keep], np.full(int(keep.sum()), MULTIPATH))


def ground_bounce_ghosts(det: _Scatter, pose: Pose, sensor: SensorModel, rng: np.random.Generator) -> _Scatter:
    """Image of a scatterer in the road surface: the path sensor -> road -> object appears as a
    point mirrored below the road (z -> -z in G), weaker by the road's reflection loss."""
    pick = (det.source >= 0) & (rng.random(det.source.size) < sensor.ground_bounce_prob)
    part = det.take(pick)
    pos = part.pos * np.array([1.0, 1.0, -1.0])
    vel = part.vel * np.array([1.0, 1.0, -1.0])
    rcs = part.rcs - rng.uniform(*sensor.ground_bounce_loss_db, pos.shape[0])
    excess, in_fov = _excess(sensor, rcs, pose.to_sensor(pos))
    keep = in_fov & (excess > 0)
    return _Scatter(pos[keep], vel[keep], rcs[keep], excess[keep], np.full(int(keep.sum()), GROUND_BOUNCE))
