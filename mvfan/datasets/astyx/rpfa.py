"""The Astyx protocol of the RPFA-Net pipeline, reproduced exactly (docs/evaluation.md).

The MVFAN paper's Astyx figures, and RPFA-Net's whose split it follows, come from an
OpenPCDet-based pipeline (the dataset code shared by kathy-lee/astyx-pcdet, adept-thu/PFA-NET and
their forks): Astyx boxes converted to KITTI camera annotations, scored by OpenPCDet's stock KITTI
``eval.py``. The conversion has three geometry errors, reproduced here (:class:`RpfaGeometry`):

1. length and width swapped: ``dimensions = [l, h, w]`` with l = the box's width and w = its
   length, while ``rotation_y`` is the direction of the length axis;
2. the camera-frame box centre written as ``location``, which the KITTI evaluator takes for the
   bottom centre (each box moves up by its own h / 2);
3. the overlaps taken in the camera frame, tilted against the road: the box is upright about the
   camera's y axis, with ``rotation_y`` the heading there of the full-quaternion box's length axis.

The rest is OpenPCDet's ``clean_data`` and ``get_official_eval_result`` for Car: easy = occlusion 0
and 2D height > 40 px, moderate <= 1 and > 25 px, hard <= 2 and > 25 px (truncation is -1 for
every object, so it never filters); the 2D box is the unclipped image box of the 8 corners of the
full-quaternion box through K; detections under the level's height are ignored; Car is reported
at two overlap sets, 0.7 / 0.5 / 0.5 and 0.7 / 0.7 / 0.7 (2D / BEV / 3D).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Mapping, Optional, Sequence

import numpy as np

from mvfan.data.kitti_format import KittiObject
from mvfan.datasets.astyx.loader import AstyxCalibration, AstyxObject, quaternion_to_matrix, quaternion_to_yaw
from mvfan.datasets.astyx.protocol import ASTYX_EVAL_CLASSES, ASTYX_LEVELS, MAX_OCCLUSION
from mvfan.errors import MvfanError
from mvfan.eval.boxes import EvalBoxes, compute_overlaps
from mvfan.eval.kitti_ap import NEIGHBOUR_CLASSES, evaluate_curve
from mvfan.eval.protocol import ProtocolResult, match_input

PROTOCOL_NAME = "astyx-rpfa"
# clean_data's MIN_HEIGHT per level (px): ground truth at or below it, detections below it are ignored.
MIN_HEIGHT_PX = {"easy": 40.0, "moderate": 25.0, "hard": 25.0}
# get_official_eval_result's two overlap sets for Car, as (key suffix, {metric: overlap}).
OVERLAP_SETS = (("", {"2d": 0.7, "bev": 0.5, "3d": 0.5}), ("_strict", {"2d": 0.7, "bev": 0.7, "3d": 0.7}))
METRICS = ("3d", "bev", "2d")
# Corner signs of a box in its own axes (length x, width y, height z).
_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], dtype=np.float64)


@dataclass(frozen=True)
class RpfaGeometry:
    """Which of the pipeline's three geometry errors are applied (all of them: the pipeline).

    Turning them off one at a time measures what each costs; with all three off the boxes are the
    correct radar-frame, yaw-only boxes of the default protocol.
    """

    swap_length_width: bool = True
    centre_as_bottom: bool = True
    camera_frame: bool = True


PIPELINE = RpfaGeometry()


def full_quaternion_corners(objects: Sequence[AstyxObject]) -> np.ndarray:
    """(N, 8, 3) radar-frame corners of the boxes turned by their full quaternions (roll and pitch kept)."""
    if not objects:
        return np.zeros((0, 8, 3))
    centre = np.array([o.center for o in objects], dtype=np.float64)  # (N, 3)
    half = np.array([o.dims for o in objects], dtype=np.float64) / 2  # (N, 3) length, width, height
    rot = np.stack([quaternion_to_matrix(o.quaternion) for o in objects])  # (N, 3, 3) object -> radar
    local = _CORNER_SIGNS[None] * half[:, None, :]  # (N, 8, 3)
    return centre[:, None, :] + np.einsum("nij,nkj->nki", rot, local)


def image_boxes(objects: Sequence[AstyxObject], calib: AstyxCalibration) -> np.ndarray:
    """(N, 4) unclipped image boxes of the 8 full-quaternion corners through the camera's K."""
    corners = full_quaternion_corners(objects)
    if len(corners) == 0:
        return np.zeros((0, 4))
    uv, _ = calib.project_radar(corners.reshape(-1, 3))
    uv = uv.reshape(-1, 8, 2)
    return np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)


def camera_rotation_y(rot_camera: np.ndarray) -> np.ndarray:
    """(N,) the pipeline's rotation_y of boxes whose axes in the camera frame are the columns of
    (N, 3, 3) ``rot_camera`` (object -> camera).

    It is the middle angle of the rotation's intrinsic Z-Y-X Euler decomposition (scipy's
    ``as_euler("ZYX")[1]``, the y angle of an extrinsic x-y-z one): ``asin(-R[2, 0])``, in
    [-pi/2, pi/2]. KITTI's rotation_y turns the box's l axis to (cos ry, 0, -sin ry), so a length
    axis pointing to the camera's left (negative x) comes out mirrored about the camera's z axis,
    and the vertical part R[1, 0] of a tilted length axis turns the box in the x-z plane; the
    correct heading would be ``atan2(-R[2, 0], R[0, 0])``. Written as an atan2 for precision near
    +-pi/2 (boxes along the optical axis).
    """
    return np.arctan2(-rot_camera[:, 2, 0], np.hypot(rot_camera[:, 0, 0], rot_camera[:, 1, 0]))


def rpfa_eval_boxes(objects: Sequence[AstyxObject], calib: AstyxCalibration, scores: Optional[Sequence[float]] = None,
                    geometry: RpfaGeometry = PIPELINE) -> EvalBoxes:
    """The boxes of one frame as the pipeline's KITTI annotations see them.

    Args:
        objects: ground truth or detections (radar frame, with their quaternions).
        calib: the frame's calibration (radar -> camera is the inverse of the camera's T_to_ref_COS).
        scores: (N,) detection scores; default each object's ``score`` attribute, else 0.
        geometry: the errors to apply (default: all, the pipeline).
    """
    n = len(objects)
    if scores is None:
        scores = [float(getattr(o, "score", None) or 0.0) for o in objects]
    bbox = image_boxes(objects, calib)
    centre = np.array([o.center for o in objects], dtype=np.float64).reshape(n, 3)
    dims = np.array([o.dims for o in objects], dtype=np.float64).reshape(n, 3)
    length, width, height = dims[:, 0], dims[:, 1], dims[:, 2]
    if geometry.swap_length_width:
        length, width = width, length  # the box's extent along its heading becomes its width
    names = [o.classname for o in objects]
    occlusion = np.array([o.occlusion for o in objects], dtype=np.int64).reshape(n)
    if not geometry.camera_frame:
        yaw = np.array([quaternion_to_yaw(o.quaternion) for o in objects], dtype=np.float64).reshape(n)
        z = centre[:, 2] + (height / 2 if geometry.centre_as_bottom else 0.0)  # bottom at the centre: the box rises by h / 2
        boxes = np.column_stack([centre[:, 0], centre[:, 1], z, length, width, height, yaw])
        return EvalBoxes.from_radar(names, boxes, scores=scores, occlusion=occlusion, bbox=bbox)
    to_camera = calib.radar_to_camera
    location = centre @ to_camera[:3, :3].T + to_camera[:3, 3]  # (N, 3) the box centre, camera frame
    if not geometry.centre_as_bottom:
        location[:, 1] += height / 2  # the bottom centre (camera y points down)
    rot = np.stack([quaternion_to_matrix(o.quaternion) for o in objects]) if n else np.zeros((0, 3, 3))
    rotation_y = camera_rotation_y(np.einsum("ij,njk->nik", to_camera[:3, :3], rot))
    kitti = [
        KittiObject(type=names[i], f2="-1", occluded=int(occlusion[i]), alpha=-10.0, bbox=tuple(bbox[i]),
                    h=float(height[i]), w=float(width[i]), l=float(length[i]), location=tuple(location[i]),
                    rotation_y=float(rotation_y[i]), score=float(scores[i]))
        for i in range(n)
    ]
    return EvalBoxes.from_kitti(kitti)


def rpfa_flags(gt: EvalBoxes, dt: EvalBoxes, class_name: str, level: str):
    """Ignore flags (0 valid, 1 ignored, -1 other) of one frame, as OpenPCDet's clean_data sets them."""
    cls = class_name.lower()
    same = gt.lower_names == cls
    neighbour = gt.lower_names == NEIGHBOUR_CLASSES.get(cls, "\0")
    ignore = (gt.occlusion > MAX_OCCLUSION[level]) | (gt.heights() <= MIN_HEIGHT_PX[level])
    gt_flags = np.where(same & ~ignore, 0, np.where(neighbour | (same & ignore), 1, -1)).astype(np.int64)
    dt_ignore = np.abs(dt.heights()) < MIN_HEIGHT_PX[level]  # whatever the detection's class
    dt_flags = np.where(dt_ignore, 1, np.where(dt.lower_names == cls, 0, -1)).astype(np.int64)
    return gt_flags, dt_flags


def evaluate_astyx_rpfa(gt: Mapping[str, EvalBoxes], dt: Mapping[str, EvalBoxes],
                        classes: Sequence[str] = ASTYX_EVAL_CLASSES) -> ProtocolResult:
    """Score detections against ground truth, both from :func:`rpfa_eval_boxes`, as the pipeline does.

    ``metrics[level][cls]`` holds 3D, BEV and 2D AP at 0.5 / 0.5 / 0.7 (comparable with the default
    protocol's IoU 0.5), ``metrics[level][cls + "_strict"]`` the same at 0.7 / 0.7 / 0.7.
    """
    missing = [f for f in dt if f not in gt]
    if missing:
        raise MvfanError(f"{len(missing)} detection frames have no ground truth, e.g. {missing[:5]}")
    frame_ids = sorted(dt)
    gts, dts = [gt[f] for f in frame_ids], [dt[f] for f in frame_ids]
    overlaps = compute_overlaps(dts, gts)
    metrics: Dict[str, dict] = {}
    counts: Dict[str, Dict[str, int]] = {}
    for level in ASTYX_LEVELS:
        metrics[level], counts[level] = {}, {}
        for cls in classes:
            flags = [rpfa_flags(g, d, cls, level) for g, d in zip(gts, dts)]
            for suffix, min_overlap in OVERLAP_SETS:
                entry = {}
                for metric in METRICS:
                    inputs = [match_input(g, d, ov[metric], gf, df) for g, d, ov, (gf, df) in zip(gts, dts, overlaps, flags)]
                    curve = evaluate_curve(inputs, min_overlap[metric])
                    entry[metric] = {"r11": curve.ap_r11, "r40": curve.ap_r40}
                    counts[level][cls + suffix] = curve.num_valid_gt
                metrics[level][cls + suffix] = entry
    return ProtocolResult(PROTOCOL_NAME, metrics, counts, len(frame_ids))
