"""Astyx HiRes2019 output: radar text, ground-truth JSON with quaternions, calibration JSON.

The radar frame of the Astyx 6455 is tilted against the road (measured on the release's labels:
the bottoms of annotated objects lie on the plane z = -1.593 + 0.048 x - 0.073 y). Boxes therefore
carry that tilt in their quaternion; the loader keeps only the yaw of the quaternion, so the
simulator reports that same yaw.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Dict, List

import numpy as np

from mvfan.datasets.astyx.loader import quaternion_to_yaw
from mvfan.io import write_atomic
from mvfan.sim.sensor import Detections

ASTYX_HEADER = "Astyx Version_01_00"
ASTYX_LABEL_RANGE_M = 100.0
ASTYX_CAMERA_HFOV_DEG = 30.0  # half angle of camera_front (K below, 2048 px wide)
DOPPLER_STEP = np.float32(0.0812)  # m/s, the release's V_r quantum
DOPPLER_BINS = (-63, 64)  # folded V_r spans -63 .. 64 steps (-5.1156 .. 5.1968 m/s) in the release
MAG_RANGE = (45.0, 102.0)
# Mag - 45 = a e + b e^2 for an SNR excess e (dB) over the threshold: the release's Mag is a
# compressed scale; a, b fitted so that the simulated Mag quantiles follow the release's
# (25/50/75/95/99%: 47.5, 50.5, 55.5, 65.5, 73.5).
MAG_COMPRESSION = (0.2, 0.004)
CAMERA_K = [[1818.0, 0.0, 1040.0], [0.0, 1817.0, 319.5], [0.0, 0.0, 1.0]]


def astyx_frame_id(index: int) -> str:
    return f"{index:06d}"


def fold_doppler(v_r: np.ndarray) -> np.ndarray:
    """Quantise to 0.0812 m/s and fold into the unambiguous interval, as the 6455 reports V_r."""
    k = np.round(np.asarray(v_r, dtype=np.float64) / float(DOPPLER_STEP)).astype(np.int64)
    lo, hi = DOPPLER_BINS
    k = np.mod(k - lo, hi - lo + 1) + lo
    return k.astype(np.float32) * DOPPLER_STEP


def magnitude(excess_db: np.ndarray) -> np.ndarray:
    """Mag: SNR above threshold on the release's 45 .. 102 scale, in 0.5 steps."""
    e = np.maximum(np.asarray(excess_db, dtype=np.float64), 0.0)
    mag = MAG_RANGE[0] + MAG_COMPRESSION[0] * e + MAG_COMPRESSION[1] * e * e
    return np.clip(np.round(mag * 2.0) / 2.0, *MAG_RANGE)


def astyx_columns(det: Detections, time_index: int) -> np.ndarray:
    """(N, 5) ``x y z v_r mag``: V_r is the relative radial velocity (no ego compensation)."""
    if time_index != 0:
        raise ValueError("Astyx frames hold a single scan")
    return np.column_stack([det.xyz, fold_doppler(det.v_r), magnitude(det.excess_db)])


def ground_to_sensor_rotation(ground_up) -> np.ndarray:
    """(3, 3) rotation sensor -> ground frame for a sensor that sees the road normal ``ground_up``
    (in sensor coordinates) and looks along the ground x axis."""
    z = np.asarray(ground_up, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])  # rows: ground axes in sensor coordinates


def quaternion_from_matrix(rot: np.ndarray) -> np.ndarray:
    """(M, 3, 3) rotations -> (M, 4) unit quaternions ``[w, x, y, z]`` with w >= 0 (valid for
    rotations that are not near 180 degrees about a horizontal axis: boxes on a road)."""
    w = np.sqrt(np.maximum(1.0 + rot[:, 0, 0] + rot[:, 1, 1] + rot[:, 2, 2], 1e-12)) / 2
    x = (rot[:, 2, 1] - rot[:, 1, 2]) / (4 * w)
    y = (rot[:, 0, 2] - rot[:, 2, 0]) / (4 * w)
    z = (rot[:, 1, 0] - rot[:, 0, 1]) / (4 * w)
    q = np.stack([w, x, y, z], axis=1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def quaternion_yaw(q: np.ndarray) -> np.ndarray:
    """(M,) yaw of ``[w, x, y, z]`` quaternions, computed exactly as the Astyx loader does."""
    return np.array([quaternion_to_yaw(row) for row in np.asarray(q, dtype=np.float64).reshape(-1, 4)], dtype=np.float64)


def astyx_in_view(boxes: np.ndarray) -> np.ndarray:
    """(M,) annotated area: centre ahead within 100 m, box partly inside the camera's +-30 deg."""
    if boxes.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    sx = np.array([1, 1, -1, -1])[None, :] * boxes[:, 3:4] / 2
    sy = np.array([1, -1, -1, 1])[None, :] * boxes[:, 4:5] / 2
    x = boxes[:, 0:1] + c[:, None] * sx - s[:, None] * sy
    y = boxes[:, 1:2] + s[:, None] * sx + c[:, None] * sy
    front = x > 0.1
    az = np.degrees(np.arctan2(y, np.where(front, x, 1.0)))
    lo = np.where(front, az, 1e9).min(axis=1)
    hi = np.where(front, az, -1e9).max(axis=1)
    near = (np.hypot(boxes[:, 0], boxes[:, 1]) <= ASTYX_LABEL_RANGE_M) & (boxes[:, 0] > 0)
    return near & front.any(axis=1) & (lo <= ASTYX_CAMERA_HFOV_DEG) & (hi >= -ASTYX_CAMERA_HFOV_DEG)


def radar_text(points: np.ndarray) -> str:
    """The radar file: an empty line, the header, then ``X Y Z V_r Mag`` a line (float32 values
    written in full so that parsing as float64 and casting gives them back bit for bit)."""
    values = np.asarray(points, dtype=np.float32).astype(np.float64) + 0.0  # no '-0'
    body = ("%.18g %.18g %.18g %.18g %g\n" * values.shape[0]) % tuple(values.ravel())
    return "\nX Y Z V_r Mag\n" + body


def groundtruth_json(frame, index: int) -> str:
    """The ground-truth file: all keys of the release, objects in the order of ``frame.boxes``."""
    objects: List[Dict] = []
    for i, name in enumerate(frame.class_names):
        box = frame.boxes[i]
        far = np.hypot(box[0], box[1]) > 50.0
        has_radar = int(np.any(frame.point_source == i))
        objects.append({
            "center3d": [float(v) for v in box[:3]], "classname": name, "created_by": "mvfan.sim",
            "dimension3d": [float(v) for v in box[3:6]], "label_certainty": int(min(2, frame.occlusion[i] + far)),
            "measured_by": {"Camera": 1, "Lidar": 1, "Radar": has_radar}, "object_id": -1,
            "occlusion": int(frame.occlusion[i]), "orientation_quat": [float(v) for v in frame.quaternions[i]], "score": -1.0,
        })
    data = {"frame_flag": "", "frame_index": int(index), "header": ASTYX_HEADER, "objects": objects}
    return json.dumps(data, indent=4, sort_keys=True)


def _transform(rot: np.ndarray, t) -> List[List[float]]:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, t
    return [[float(v) for v in row] for row in m]


def calibration_json(ground_up) -> str:
    """Sensors -> radar transforms (``T_to_ref_COS``): radar identity; lidar and camera mounted
    level with the road (so tilted like the road in the radar frame), small lever arms."""
    to_radar = ground_to_sensor_rotation(ground_up).T  # ground axes -> radar axes
    cam_axes = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera x right, y down, z forward
    yaw = math.radians(0.8)  # a small residual yaw between camera and radar
    small = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    sensors = [
        {"calib_data": {"T_to_ref_COS": _transform(np.eye(3), [0.0, 0.0, 0.0])}, "sensor_uid": "radar_6455"},
        {"calib_data": {"T_to_ref_COS": _transform(to_radar, [-0.12, 0.02, 0.13])}, "sensor_uid": "lidar_vlp16"},
        {"calib_data": {"K": CAMERA_K, "T_to_ref_COS": _transform(to_radar @ small @ cam_axes, [-0.06, 0.0, 0.03])}, "sensor_uid": "camera_front"},
    ]
    return json.dumps({"sensors": sensors}, indent=4, sort_keys=True)


def make_astyx_folders(root: Path) -> None:
    for sub in ("radar_6455", "groundtruth_obj3d", "calibration"):
        (root / sub).mkdir(parents=True, exist_ok=True)


def write_astyx_manifest(root: Path, frame_ids: List[str]) -> None:
    """``dataset.json``, the release's manifest: header, generator, frames and sensors."""
    dataset = {"header": ASTYX_HEADER, "generator": "mvfan.sim (simulated radar scenes)",
               "frames": list(frame_ids), "sensors": ["radar_6455", "lidar_vlp16", "camera_front"]}
    write_atomic(root / "dataset.json", json.dumps(dataset, indent=4, sort_keys=True))


def write_astyx_frame(root: Path, frame, index: int, calibration: str) -> None:
    write_atomic(root / "radar_6455" / f"{frame.frame_id}.txt", radar_text(frame.points))
    write_atomic(root / "groundtruth_obj3d" / f"{frame.frame_id}.json", groundtruth_json(frame, index))
    write_atomic(root / "calibration" / f"{frame.frame_id}.json", calibration)
