"""The View-of-Delft protocol (the official devkit's `vod/evaluation`), docs/evaluation.md.

Camera-frame labels and detection files; Car / Pedestrian / Cyclist; 2D 0.7 / 0.5 / 0.5 (AOS),
BEV and 3D 0.5 / 0.25 / 0.25; one difficulty level with the 40 px height rules; two regions,
the entire annotated area and the driving corridor.

Two definitions: ``vod`` (the default), the devkit as maintained on its main branch, which is
OpenPCDet's KITTI evaluator with VoD's filters; and ``vod-devkit-1.0.3``, the ``vod-tudelft``
1.0.3 package, whose overlap code adds a debugging offset to every detection (see
DEVKIT_RY_OFFSET_RAD), for comparison with numbers produced with that package.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Dict, Mapping, Sequence, Tuple

import numpy as np
import torch

from mvfan.errors import MvfanError
from mvfan.eval.boxes import EvalBoxes, compute_overlaps
from mvfan.eval.kitti_ap import NEIGHBOUR_CLASSES, evaluate_curve
from mvfan.eval.protocol import ProtocolResult, match_input
from mvfan.ops.iou import box2d_iou

VOD_EVAL_CLASSES = ("Car", "Pedestrian", "Cyclist")
VOD_MIN_OVERLAP = {"2d": (0.7, 0.5, 0.5), "bev": (0.5, 0.25, 0.25), "3d": (0.5, 0.25, 0.25)}
VOD_REGIONS = ("entire_area", "driving_corridor")
# Per class and region: 3D and BEV AP, 2D (image box) AP and AOS, the last two from the 2D matching.
VOD_METRICS = ("3d", "bev", "2d", "aos")
MIN_HEIGHT_PX = 40.0
# Driving corridor, camera frame, bottom-centre location: -4 <= x <= 4 and z <= 25 (metres).
CORRIDOR_X_M = 4.0
CORRIDOR_Z_M = 25.0
# vod-tudelft 1.0.3 only: its calculate_iou_partly adds these to every detection before computing
# overlaps (its first argument, named gt_annotations, receives the detections): rotation_y + 0.01
# rad for BEV and 3D, and + 0.01 px to all four image-box coordinates for 2D; the filters use the
# unshifted values. They entered with devkit 1.0.2 (July 2022) and left its main branch in December
# 2022 ("remove debugging changes to the eval script", devkit issue #26); OpenPCDet never had them.
DEVKIT_RY_OFFSET_RAD = 0.01
DEVKIT_BBOX_OFFSET_PX = 0.01
PROTOCOL_DEVKIT_1_0_3 = "vod-devkit-1.0.3"


def outside_corridor(location: np.ndarray) -> np.ndarray:
    """(N,) True for camera-frame locations (N, 3) outside the driving corridor."""
    return (location[:, 0] < -CORRIDOR_X_M) | (location[:, 0] > CORRIDOR_X_M) | (location[:, 2] > CORRIDOR_Z_M)


def vod_flags(gt: EvalBoxes, dt: EvalBoxes, class_name: str, region: str) -> Tuple[np.ndarray, np.ndarray]:
    """Ignore flags (0 valid, 1 ignored, -1 other) of one frame's ground truth and detections."""
    cls = class_name.lower()
    gt_names, dt_names = gt.lower_names, dt.lower_names
    same = gt_names == cls
    neighbour = gt_names == NEIGHBOUR_CLASSES.get(cls, "\0")
    ignore = gt.heights() <= MIN_HEIGHT_PX
    dt_ignore = np.abs(dt.heights()) < MIN_HEIGHT_PX
    if region == "driving_corridor":
        ignore = ignore | outside_corridor(gt.location)
        dt_ignore = dt_ignore | outside_corridor(dt.location)
    gt_flags = np.where(same & ~ignore, 0, np.where(neighbour | (same & ignore), 1, -1)).astype(np.int64)
    # As in the devkit, a detection below the height limit is ignored whatever its class.
    dt_flags = np.where(dt_ignore, 1, np.where(dt_names == cls, 0, -1)).astype(np.int64)
    return gt_flags, dt_flags


def _dontcare(gt: EvalBoxes, dt: EvalBoxes) -> np.ndarray:
    """(D, C) overlap of detections with the frame's DontCare boxes, over the detection's area."""
    dc = np.array([n == "DontCare" for n in gt.names], dtype=bool)
    return box2d_iou(torch.from_numpy(dt.bbox), torch.from_numpy(gt.bbox[dc]), criterion=0).numpy()


def devkit_shifted(dt: EvalBoxes) -> EvalBoxes:
    """The detections as vod-tudelft 1.0.3's overlap code sees them (see DEVKIT_RY_OFFSET_RAD)."""
    bev = dt.bev.copy()
    bev[:, 4] -= DEVKIT_RY_OFFSET_RAD  # the BEV angle is -ry
    return replace(dt, bev=bev, bbox=dt.bbox + DEVKIT_BBOX_OFFSET_PX)


def evaluate_vod(gt: Mapping[str, EvalBoxes], dt: Mapping[str, EvalBoxes], classes: Sequence[str] = VOD_EVAL_CLASSES,
                 devkit_1_0_3: bool = False) -> ProtocolResult:
    """Evaluate detections (camera frame) against ground truth with the VoD protocol.

    The frame set is the detection frames, as in the devkit; each must have ground truth.
    ``devkit_1_0_3`` adds vod-tudelft 1.0.3's +0.01 rad / +0.01 px detection offsets (protocol
    ``vod-devkit-1.0.3``); by default there are none (protocol ``vod``, the devkit's main branch).
    """
    missing = [f for f in dt if f not in gt]
    if missing:
        raise MvfanError(f"{len(missing)} detection frames have no ground truth, e.g. {missing[:5]}")
    frame_ids = sorted(dt)
    gts, dts = [gt[f] for f in frame_ids], [dt[f] for f in frame_ids]
    overlaps = compute_overlaps([devkit_shifted(d) for d in dts] if devkit_1_0_3 else dts, gts)
    dontcare = [_dontcare(g, d) for g, d in zip(gts, dts)]
    metrics: Dict[str, dict] = {}
    counts: Dict[str, Dict[str, int]] = {}
    for region in VOD_REGIONS:
        metrics[region], counts[region] = {}, {}
        for ci, cls in enumerate(classes):
            flags = [vod_flags(g, d, cls, region) for g, d in zip(gts, dts)]
            entry = {}
            for metric in ("3d", "bev", "2d"):
                inputs = [
                    match_input(g, d, ov[metric], gf, df, dc if metric == "2d" else None)
                    for g, d, ov, (gf, df), dc in zip(gts, dts, overlaps, flags, dontcare)
                ]
                # The devkit always computes AOS (its "alpha == -10" check sets True either way).
                curve = evaluate_curve(inputs, _min_overlap(metric, cls, ci), compute_aos=metric == "2d")
                entry[metric] = {"r11": curve.ap_r11, "r40": curve.ap_r40}
                if metric == "2d":
                    entry["aos"] = {"r11": curve.aos_r11, "r40": curve.aos_r40}
                counts[region][cls] = curve.num_valid_gt
            metrics[region][cls] = entry
        metrics[region]["mAP"] = {
            m: {r: float(np.mean([metrics[region][c][m][r] for c in classes])) for r in ("r11", "r40")}
            for m in VOD_METRICS
        }
    return ProtocolResult(PROTOCOL_DEVKIT_1_0_3 if devkit_1_0_3 else "vod", metrics, counts, len(frame_ids))


def _min_overlap(metric: str, cls: str, index: int) -> float:
    table = VOD_MIN_OVERLAP[metric]
    names = [c.lower() for c in VOD_EVAL_CLASSES]
    return table[names.index(cls.lower())] if cls.lower() in names else table[min(index, len(table) - 1)]
