"""View-of-Delft output: point columns, annotation area, camera-frame labels and the files.

All box conversions go through :mod:`mvfan.data.kitti_format`, the module the VoD loader uses,
so that the boxes a loader reads back are the simulator's boxes.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Sequence

import numpy as np
import torch

from mvfan.data.kitti_format import (KittiObject, camera_box_corners, camera_to_radar_boxes, format_vod_calib,
                                     objects_to_arrays, parse_kitti_labels, radar_to_camera_boxes)
from mvfan.datasets.vod.loader import VOD_FEATURES, VOD_REFERENCE_CALIB, camera_view_mask
from mvfan.io import write_atomic
from mvfan.sim.sensor import Detections
from mvfan.structures import wrap_angle

VOD_LABEL_RANGE_M = 50.0
VOD_CAMERA_FOV_DEG = (32.0, 22.0)  # horizontal, vertical half angles of the annotated view
_CALIB_TEXT = format_vod_calib(VOD_REFERENCE_CALIB)


def vod_frame_id(index: int) -> str:
    return f"{index:05d}"


def vod_columns(det: Detections, time_index: int) -> np.ndarray:
    """(N, 7) ``x y z rcs v_r v_r_comp time``; time is the scan index (0, -1, ...)."""
    time = np.full(det.v_r.size, float(time_index))
    return np.column_stack([det.xyz, det.rcs, det.v_r, det.v_r_comp, time])


def vod_in_view(boxes: np.ndarray) -> np.ndarray:
    """(M,) the VoD annotation area: centre within 50 m and the box at least partly inside the
    camera view (the angular extent of its corners in front of the camera overlaps the view)."""
    if boxes.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    cam = radar_to_camera_boxes(boxes, VOD_REFERENCE_CALIB)
    corners = camera_box_corners(cam.location, cam.hwl, cam.rotation_y)  # (M, 8, 3)
    front = corners[..., 2] > 0.1
    depth = np.where(front, corners[..., 2], 1.0)
    h = np.degrees(np.arctan2(corners[..., 0], depth))
    v = np.degrees(np.arctan2(corners[..., 1], depth))
    big = 1e9
    overlaps = []
    for ang, limit in ((h, VOD_CAMERA_FOV_DEG[0]), (v, VOD_CAMERA_FOV_DEG[1])):
        lo = np.where(front, ang, big).min(axis=1)
        hi = np.where(front, ang, -big).max(axis=1)
        overlaps.append((lo <= limit) & (hi >= -limit))
    near = np.hypot(boxes[:, 0], boxes[:, 1]) <= VOD_LABEL_RANGE_M
    return near & front.any(axis=1) & overlaps[0] & overlaps[1]


def vod_label_objects(boxes: np.ndarray, names: Sequence[str], occlusion: np.ndarray, moving: np.ndarray) -> List[KittiObject]:
    """Camera-frame label objects; field 2 is the static (0) / moving (1) flag of the first VoD
    release; the 16th field (score) is added by :func:`vod_label_text`."""
    cam = radar_to_camera_boxes(boxes, VOD_REFERENCE_CALIB)
    return [
        KittiObject(type=names[i], f2=str(int(moving[i])), occluded=int(occlusion[i]), alpha=float(cam.alpha[i]),
                    bbox=tuple(float(v) for v in cam.bbox[i]), h=float(cam.hwl[i, 0]), w=float(cam.hwl[i, 1]),
                    l=float(cam.hwl[i, 2]), location=tuple(float(v) for v in cam.location[i]), rotation_y=float(cam.rotation_y[i]))
        for i in range(len(names))
    ]


def vod_label_text(boxes: np.ndarray, names: Sequence[str], occlusion: np.ndarray, moving: np.ndarray) -> str:
    """The label file: 16 fields a line, the last one ``1`` as in VoD's ground truth."""
    return "".join(obj.format() + " 1\n" for obj in vod_label_objects(boxes, names, occlusion, moving))


def vod_camera_view(xyz: np.ndarray) -> np.ndarray:
    """(N,) radar-frame points that project into the camera image of the reference calibration (every simulated frame's)."""
    return camera_view_mask(xyz, VOD_REFERENCE_CALIB)


def vod_written_boxes(boxes: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """The radar boxes a loader reads back from the written (6-decimal) labels, yaw wrapped to
    (-pi, pi]: the simulator reports exactly these."""
    zeros = np.zeros(len(names), dtype=np.int64)
    objects = parse_kitti_labels("<simulated label>", vod_label_text(boxes, names, zeros, zeros))
    location, hwl, ry = objects_to_arrays(objects)
    out = camera_to_radar_boxes(location, hwl, ry, VOD_REFERENCE_CALIB)
    out[:, 6] = wrap_angle(torch.from_numpy(out[:, 6])).numpy()
    return out


def write_vod_frame(root: Path, frame, index: int) -> None:
    """``training/{velodyne,calib,label_2}/<id>.*`` of one :class:`~mvfan.sim.frame.SimFrame` (``index`` is in its id already)."""
    part = root / "training"
    if tuple(frame.feature_names) != VOD_FEATURES:
        raise ValueError(f"a VoD frame needs the columns {VOD_FEATURES}, got {frame.feature_names}")
    write_atomic(part / "velodyne" / f"{frame.frame_id}.bin", np.ascontiguousarray(frame.points, dtype="<f4").tobytes())
    write_atomic(part / "calib" / f"{frame.frame_id}.txt", _CALIB_TEXT)
    write_atomic(part / "label_2" / f"{frame.frame_id}.txt", vod_label_text(frame.boxes, frame.class_names, frame.occlusion, frame.moving))


def make_vod_folders(root: Path) -> None:
    for sub in ("velodyne", "calib", "label_2"):
        (root / "training" / sub).mkdir(parents=True, exist_ok=True)
