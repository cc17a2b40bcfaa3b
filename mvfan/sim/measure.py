"""What the radar reports: noisy range/azimuth/elevation/Doppler, ghosts, false alarms, one
detection per resolution cell. Completes the scan pipeline of :mod:`mvfan.sim.sensor`."""

from __future__ import annotations

from dataclasses import fields

import numpy as np

from mvfan.sim.sensor import (FALSE_ALARM, SIDELOBE, Detections, Pose, SensorModel, _excess, _Scatter, _spherical,
                              detect_scatterers, ground_bounce_ghosts, multipath_ghosts)
from mvfan.sim.world import World


def _cartesian(r: np.ndarray, az: np.ndarray, el: np.ndarray) -> np.ndarray:
    ce = np.cos(el)
    return np.stack([r * ce * np.cos(az), r * ce * np.sin(az), r * np.sin(el)], axis=1)


def _compensated(v_r: np.ndarray, q: np.ndarray, pose: Pose) -> np.ndarray:
    """Ego-motion compensation as the radar does it: add the *estimated* sensor velocity along the
    *measured* direction, so static points keep a small residual from both errors."""
    u = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-9)
    return v_r + (u @ pose.rotation.T) @ pose.velocity_estimate


def measure(sc: _Scatter, pose: Pose, sensor: SensorModel, rng: np.random.Generator) -> Detections:
    """True scatterers -> measured detections in the sensor frame."""
    n = sc.source.size
    r, az, el = _spherical(pose.to_sensor(sc.pos))
    u = (sc.pos - pose.origin) / np.maximum(r, 1e-9)[:, None]
    # Doppler of the true geometry: radial component of the surface velocity relative to the sensor
    v_r = np.einsum("nk,nk->n", sc.vel - pose.velocity, u) + rng.normal(0.0, sensor.sigma_doppler_ms, n)
    r_m = r + rng.normal(0.0, sensor.sigma_range_m, n)
    az_m = az + rng.normal(0.0, np.radians(sensor.sigma_azimuth_deg), n)
    el_m = el + rng.normal(0.0, np.radians(sensor.sigma_elevation_deg), n)
    q = _cartesian(r_m, az_m, el_m)
    rcs = sc.rcs + rng.normal(0.0, sensor.sigma_rcs_db, n)
    return Detections(q, v_r, _compensated(v_r, q, pose), rcs, sc.excess, sc.source)


def sidelobe_ghosts(det: Detections, pose: Pose, sensor: SensorModel, rng: np.random.Generator) -> Detections:
    """A very strong scatterer leaks into an angular sidelobe: same range and Doppler, another
    azimuth, ``sidelobe_db`` weaker. Its compensated velocity is then wrong (a static wall's ghost
    looks slightly moving), as with real radars."""
    strong = np.nonzero(det.excess_db > sensor.sidelobe_db)[0]
    r, az, el = _spherical(det.xyz[strong])
    side = rng.choice([-1.0, 1.0], strong.size)
    az2 = az + side * np.radians(rng.uniform(*sensor.sidelobe_offset_deg, strong.size))
    q = _cartesian(r, az2, el)
    excess = det.excess_db[strong] - sensor.sidelobe_db
    keep = np.abs(az2) <= np.radians(sensor.azimuth_fov_deg)
    v_r = det.v_r[strong]
    out = Detections(q, v_r, _compensated(v_r, q, pose), det.rcs[strong] - sensor.sidelobe_db, excess, np.full(strong.size, SIDELOBE))
    return _take(out, keep)


def false_alarms(pose: Pose, sensor: SensorModel, rng: np.random.Generator) -> Detections:
    """Noise crossing the CFAR threshold: uniform in range, angles and Doppler, just above the
    threshold; the radar then infers an RCS from that power and the range."""
    n = rng.poisson(sensor.noise_rate)
    r = rng.uniform(*sensor.range_m, n)
    az = rng.uniform(-1, 1, n) * np.radians(sensor.azimuth_fov_deg)
    el = rng.uniform(-1, 1, n) * np.radians(sensor.elevation_fov_deg)
    q = _cartesian(r, az, el)
    excess = rng.exponential(1.5, n)
    power_at_1m, _ = _excess(sensor, np.zeros(n), q)
    rcs = excess - power_at_1m  # the RCS a 1 m^2 reference would need to give this excess
    v_r = rng.uniform(-sensor.noise_doppler_ms, sensor.noise_doppler_ms, n)
    return Detections(q, v_r, _compensated(v_r, q, pose), rcs, excess, np.full(n, FALSE_ALARM))


def _take(det: Detections, mask) -> Detections:
    return Detections(*(getattr(det, f.name)[mask] for f in fields(Detections)))


def _cat(parts) -> Detections:
    return Detections(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(Detections)))


def merge_cells(det: Detections, sensor: SensorModel) -> Detections:
    """Keep the strongest detection of each range/azimuth/Doppler cell: a radar resolves one
    target per cell (elevation is estimated inside the cell, not resolved)."""
    if det.source.size == 0:
        return det
    r, az, _ = _spherical(det.xyz)
    dr, daz, dv = sensor.cell
    ir = np.floor(r / dr).astype(np.int64)
    ia = np.floor(np.degrees(az) / daz).astype(np.int64) + 4096
    iv = np.floor(det.v_r / dv).astype(np.int64) + (1 << 20)
    key = (ir * 8192 + ia) * (1 << 21) + iv
    order = np.argsort(-det.excess_db, kind="stable")
    _, first = np.unique(key[order], return_index=True)
    return _take(det, np.sort(order[first]))


def scan(world: World, pose: Pose, sensor: SensorModel, rng: np.random.Generator) -> Detections:
    """All detections of one scan, in that scan's sensor frame."""
    sc = detect_scatterers(world, pose, sensor, rng)
    sc = _Scatter.cat([sc, multipath_ghosts(world, sc, pose, sensor, rng), ground_bounce_ghosts(sc, pose, sensor, rng)])
    det = measure(sc, pose, sensor, rng)
    det = _cat([det, sidelobe_ghosts(det, pose, sensor, rng), false_alarms(pose, sensor, rng)])
    return merge_cells(det, sensor)
