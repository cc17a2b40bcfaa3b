"""One simulated frame: scene, ego motion, 1-5 accumulated scans, labels."""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Tuple

import numpy as np

from mvfan.errors import MvfanError
from mvfan.sim.astyx_format import ground_to_sensor_rotation, quaternion_from_matrix, quaternion_yaw
from mvfan.sim.measure import scan
from mvfan.sim.profiles import PROFILES, SCAN_PERIOD_S, EgoPrior, Profile
from mvfan.sim.rays import line_of_sight, probe_points
from mvfan.sim.sensor import GROUND, UNLABELLED_ACTOR, Pose, SensorModel
from mvfan.sim.world import World, rot_z

OCCLUSION_PROBES = 16  # probe rays per annotated object
OCCLUSION_LEVELS = (0.25, 0.8)  # occluded share above which the level is 1, 2


@dataclass(frozen=True)
class SimFrame:
    """One simulated frame, exactly as a loader reads it back.

    Attributes:
        frame_id: the file stem (VoD 5 digits, Astyx 6).
        points: (N, C) float32 in the radar frame; columns ``feature_names``.
        boxes: (M, 7) float64 radar-frame ``(x, y, z, l, w, h, yaw)``, yaw in (-pi, pi].
        class_names: (M,) dataset class names. occlusion: (M,) int64 in {0, 1, 2}.
        moving: (M,) bool. velocities: (M, 2) float64 ground velocity in radar axes (m/s).
        quaternions: (M, 4) float64 ``[w, x, y, z]`` of the full box rotation (Astyx: with tilt).
        point_source: (N,) int64 index of the box whose surface produced each point; otherwise
            -1 static world (ground, buildings, poles, vegetation), -2 multipath ghost behind a
            facade, -3 sidelobe ghost, -4 false alarm, -5 ghost below the road, -6 road user
            outside the annotation (too far, out of view, hidden) (codes of :mod:`mvfan.sim.sensor`).
        ego_velocity: (2,) sensor velocity over ground in its own axes (m/s).
    """

    frame_id: str
    fmt: str
    points: np.ndarray
    feature_names: Tuple[str, ...]
    boxes: np.ndarray
    class_names: Tuple[str, ...]
    occlusion: np.ndarray
    moving: np.ndarray
    velocities: np.ndarray
    quaternions: np.ndarray
    point_source: np.ndarray
    ego_velocity: np.ndarray


@dataclass(frozen=True)
class EgoMotion:
    """Constant speed and yaw rate; the sensor sits ``lever_arm`` ahead of the rear axle, so a
    yaw rate gives it a small lateral velocity. ``error`` is this frame's ego-speed estimate error
    (relative, absolute x, absolute y) used for Doppler compensation."""

    speed: float
    yaw_rate: float
    error: Tuple[float, float, float]

    def pose(self, t: float, sensor: SensorModel) -> Pose:
        w = self.yaw_rate
        # integral of R(w tau) over [0, t], written with sinc so that w -> 0 stays exact
        a = t * np.sinc(w * t / np.pi)
        b = w * t * t / 2 * np.sinc(w * t / (2 * np.pi)) ** 2
        v_body = np.array([self.speed, w * sensor.lever_arm_m])
        xy = np.array([[a, -b], [b, a]]) @ v_body
        heading = rot_z(w * t)
        mount = ground_to_sensor_rotation(sensor.ground_up)
        velocity = heading @ np.array([v_body[0], v_body[1], 0.0])
        moving = self.speed > 0
        rel, ex, ey = self.error
        estimate = velocity * (1 + rel) + (np.array([ex, ey, 0.0]) if moving else 0.0)
        return Pose(heading @ mount, np.array([xy[0], xy[1], sensor.height_m]), velocity, estimate)


def sample_ego(prior: EgoPrior, sensor: SensorModel, rng: np.random.Generator) -> EgoMotion:
    mode = rng.random()
    if mode < prior.stand_prob:
        return EgoMotion(0.0, 0.0, (0.0, 0.0, 0.0))
    if mode < prior.stand_prob + prior.slow_prob:
        speed = float(rng.uniform(*prior.slow_range))
    else:
        speed = float(np.clip(rng.normal(prior.speed_mean_ms, prior.speed_std_ms), *prior.speed_range))
    rel = rng.normal(0.0, sensor.ego_error[0])
    ex, ey = rng.normal(0.0, sensor.ego_error[1], 2)
    return EgoMotion(speed, float(rng.normal(0.0, prior.yaw_rate_std)), (rel, ex, ey))


def _labels(world: World, pose: Pose, profile: Profile) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Annotated elements in the current radar frame: (element indices, boxes, quaternions, velocities)."""
    idx = np.array([i for i, name in enumerate(world.label) if name], dtype=np.int64)
    centre = (world.centre[idx] - pose.origin) @ pose.rotation
    rot = np.einsum("ji,mjk->mik", pose.rotation, rot_z(world.yaw[idx]))  # R^T Rz(yaw)
    quat = quaternion_from_matrix(rot).reshape(-1, 4)
    boxes = np.concatenate([centre.reshape(-1, 3), world.size[idx].reshape(-1, 3), quaternion_yaw(quat)[:, None]], axis=1)
    keep = profile.in_view(boxes)
    vel = np.concatenate([world.velocity[idx], np.zeros((idx.size, 1))], axis=1) @ pose.rotation
    return idx[keep], boxes[keep], quat[keep], vel[keep, :2]


def _occluded_share(world: World, viewpoint: np.ndarray, elements: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(M,) expected occluded share of probe rays from the annotator's viewpoint (camera/lidar)
    to each object's visible faces."""
    if elements.size == 0:
        return np.zeros(0)
    pts, owner = probe_points(world, viewpoint, elements, OCCLUSION_PROBES, rng)
    transmission = line_of_sight(world, viewpoint, pts, owner)
    return 1.0 - transmission.reshape(-1, OCCLUSION_PROBES).mean(axis=1)


def _with_group(world: World, elements: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """A label that belongs to another (a rider on its bicycle) is kept exactly when that one is."""
    position = {int(e): k for k, e in enumerate(elements)}
    leader = world.group[elements]
    out = keep.copy()
    for k in np.nonzero(leader != elements)[0]:
        out[k] = bool(keep[position[int(leader[k])]]) if int(leader[k]) in position else False
    return out


def _streams(seed: int, index: int, profile: Profile) -> List[np.random.Generator]:
    """Independent generators for the scene and for each scan of frame ``index``, so a frame
    depends only on (seed, index) and scan 0 is the same for 1, 3 or 5 scans."""
    children = np.random.SeedSequence([seed, index]).spawn(2 + profile.max_scans)
    return [np.random.default_rng(c) for c in children]


def simulate_frame(fmt: str, index: int, seed: int, scans: int = 1) -> SimFrame:
    """Simulate frame ``index`` of the dataset format ``fmt`` ('vod' or 'astyx')."""
    profile = profile_for(fmt, scans)
    if index < 0:
        raise MvfanError(f"frame index must be >= 0, got {index}")
    rng_scene, rng_labels, *rng_scans = _streams(seed, index, profile)
    world = profile.scene(rng_scene)
    ego = sample_ego(profile.ego, profile.sensor, rng_scene)
    now = ego.pose(0.0, profile.sensor)
    columns, sources = [], []
    for k in range(scans):
        t = -k * SCAN_PERIOD_S
        pose = ego.pose(t, profile.sensor)
        det = scan(world.at(t), pose, profile.sensor, rng_scans[k])
        # older scans into the current sensor frame (the ego-motion compensation of accumulation)
        xyz_now = (det.xyz @ pose.rotation.T + pose.origin - now.origin) @ now.rotation
        det = type(det)(xyz_now, det.v_r, det.v_r_comp, det.rcs, det.excess_db, det.source)
        columns.append(profile.columns(det, -k))
        sources.append(det.source)
    elements, boxes, quat, vel = _labels(world, now, profile)
    # Annotators label what camera and lidar show: objects hidden to them get no label.
    viewpoint = now.origin + now.rotation @ np.asarray(profile.annotator_offset_m)
    occluded = _occluded_share(world, viewpoint, elements, rng_labels)
    seen = _with_group(world, elements, (occluded < profile.hidden_share))
    elements, boxes, quat, vel, occluded = elements[seen], boxes[seen], quat[seen], vel[seen], occluded[seen]
    names = tuple(world.label[i] for i in elements)
    boxes = profile.written_boxes(boxes, names)
    # static world elements count as ground; road users outside the annotation get their own code
    lookup = np.where([bool(name) for name in world.label], UNLABELLED_ACTOR, GROUND).astype(np.int64)
    lookup[elements] = np.arange(elements.size)
    source = np.concatenate(sources)
    source = np.where(source >= 0, lookup[np.maximum(source, 0)], source)
    return SimFrame(
        frame_id=profile.frame_id(index), fmt=fmt, points=np.concatenate(columns).astype(np.float32),
        feature_names=tuple(profile.feature_names), boxes=boxes, class_names=names,
        occlusion=np.digitize(occluded, OCCLUSION_LEVELS).astype(np.int64), moving=world.moving[elements].copy(),
        velocities=vel, quaternions=quat, point_source=source,
        ego_velocity=np.array([ego.speed, ego.yaw_rate * profile.sensor.lever_arm_m]),
    )


def profile_for(fmt: str, scans: int) -> Profile:
    """The constants of ``fmt``; MvfanError for an unknown format or an unsupported scan count."""
    if fmt not in PROFILES:
        raise MvfanError(f"unknown simulator format {fmt!r}; expected one of {', '.join(PROFILES)}")
    profile = PROFILES[fmt]
    allowed = (1, 3, 5) if profile.max_scans > 1 else (1,)
    if scans not in allowed:
        supported = "1, 3 or 5 accumulated scans" if len(allowed) > 1 else "a single scan only"
        raise MvfanError(f"--scans {scans}: the {fmt} format supports {supported}")
    return profile
