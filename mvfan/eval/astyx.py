"""The Astyx HiRes2019 protocol (docs/evaluation.md): Car, IoU 0.5, 3D and BEV, in the radar frame.

Difficulty is cumulative on occlusion (easy 0, moderate <= 1, hard <= 2); ground truth outside a
level is ignored. ``openpcdet_compat`` adds the RPFA-Net pipeline's 2D height filter.
"""

from __future__ import annotations

from typing import Dict, Mapping, Optional, Sequence

import numpy as np
import torch

from mvfan.data.astyx import AstyxCalibration
from mvfan.errors import MvfanError
from mvfan.eval.boxes import EvalBoxes, compute_overlaps
from mvfan.eval.kitti_ap import evaluate_curve
from mvfan.eval.protocol import ProtocolResult, match_input
from mvfan.structures import Boxes3D

ASTYX_EVAL_CLASSES = ("Car",)
ASTYX_LEVELS = ("easy", "moderate", "hard")
MAX_OCCLUSION = {"easy": 0, "moderate": 1, "hard": 2}
MIN_OVERLAP = 0.5
# openpcdet_compat: minimum projected 2D box height (px) per level.
COMPAT_MIN_HEIGHT_PX = {"easy": 40.0, "moderate": 25.0, "hard": 25.0}


def projected_boxes(boxes: np.ndarray, calib: AstyxCalibration) -> np.ndarray:
    """(N, 4) unclipped image boxes of the 8 projected corners of radar-frame boxes (N, 7)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    if len(b) == 0:
        return np.zeros((0, 4))
    corners = Boxes3D(torch.from_numpy(b)).corners().numpy().reshape(-1, 3)  # (N*8, 3)
    uv, _ = calib.project_radar(corners)
    uv = uv.reshape(-1, 8, 2)
    return np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)


def astyx_flags(gt: EvalBoxes, dt: EvalBoxes, class_name: str, level: str, openpcdet_compat: bool):
    """Ignore flags (0 valid, 1 ignored, -1 other) of one frame for one difficulty level."""
    cls = class_name.lower()
    same = gt.lower_names == cls
    ignore = gt.occlusion > MAX_OCCLUSION[level]
    dt_ignore = np.zeros(len(dt), dtype=bool)
    if openpcdet_compat:
        ignore = ignore | (gt.heights() <= COMPAT_MIN_HEIGHT_PX[level])
        dt_ignore = np.abs(dt.heights()) < COMPAT_MIN_HEIGHT_PX[level]
    gt_flags = np.where(same & ~ignore, 0, np.where(same & ignore, 1, -1)).astype(np.int64)
    dt_flags = np.where(dt_ignore, 1, np.where(dt.lower_names == cls, 0, -1)).astype(np.int64)
    return gt_flags, dt_flags


def evaluate_astyx(gt: Mapping[str, EvalBoxes], dt: Mapping[str, EvalBoxes], openpcdet_compat: bool = False,
                   classes: Sequence[str] = ASTYX_EVAL_CLASSES) -> ProtocolResult:
    """Evaluate radar-frame detections against Astyx ground truth.

    With ``openpcdet_compat`` the boxes' ``bbox`` must hold the unclipped projected image boxes
    (see :func:`projected_boxes`).
    """
    missing = [f for f in dt if f not in gt]
    if missing:
        raise MvfanError(f"{len(missing)} detection frames have no ground truth, e.g. {missing[:5]}")
    frame_ids = sorted(dt)
    gts, dts = [gt[f] for f in frame_ids], [dt[f] for f in frame_ids]
    overlaps = compute_overlaps(dts, gts, metrics=("bev", "3d"))
    metrics: Dict[str, dict] = {}
    counts: Dict[str, Dict[str, int]] = {}
    for level in ASTYX_LEVELS:
        metrics[level], counts[level] = {}, {}
        for cls in classes:
            flags = [astyx_flags(g, d, cls, level, openpcdet_compat) for g, d in zip(gts, dts)]
            entry = {}
            for metric in ("3d", "bev"):
                inputs = [match_input(g, d, ov[metric], gf, df) for g, d, ov, (gf, df) in zip(gts, dts, overlaps, flags)]
                curve = evaluate_curve(inputs, MIN_OVERLAP)
                entry[metric] = {"r11": curve.ap_r11, "r40": curve.ap_r40}
                counts[level][cls] = curve.num_valid_gt
            metrics[level][cls] = entry
    notes = ("openpcdet_compat: 2D height filter of the RPFA-Net pipeline applied",) if openpcdet_compat else ()
    return ProtocolResult("astyx", metrics, counts, len(frame_ids), notes)


def astyx_eval_boxes(names: Sequence[str], boxes: np.ndarray, scores: Optional[np.ndarray] = None,
                     occlusion: Optional[np.ndarray] = None, calib: Optional[AstyxCalibration] = None) -> EvalBoxes:
    """EvalBoxes of radar-frame boxes; with a calibration, ``bbox`` holds the projected image boxes."""
    bbox = projected_boxes(boxes, calib) if calib is not None else None
    return EvalBoxes.from_radar(names, boxes, scores=scores, occlusion=occlusion, bbox=bbox)

