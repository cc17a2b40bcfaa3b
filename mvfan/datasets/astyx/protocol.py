"""The default Astyx HiRes2019 protocol (docs/evaluation.md): Car, IoU 0.5, 3D and BEV, in the radar frame.

Difficulty is cumulative on occlusion (easy 0, moderate <= 1, hard <= 2); ground truth outside a
level is ignored. The boxes are the correct ones: radar frame, yaw-only, length along the
heading. :mod:`mvfan.datasets.astyx.rpfa` is the RPFA-Net pipeline behind the published numbers.
"""

from __future__ import annotations

from typing import Dict, Mapping, Optional, Sequence

import numpy as np

from mvfan.errors import MvfanError
from mvfan.eval.boxes import EvalBoxes, compute_overlaps
from mvfan.eval.kitti_ap import evaluate_curve
from mvfan.eval.protocol import ProtocolResult, match_input

ASTYX_EVAL_CLASSES = ("Car",)
ASTYX_LEVELS = ("easy", "moderate", "hard")
MAX_OCCLUSION = {"easy": 0, "moderate": 1, "hard": 2}
MIN_OVERLAP = 0.5


def astyx_flags(gt: EvalBoxes, dt: EvalBoxes, class_name: str, level: str):
    """Ignore flags (0 valid, 1 ignored, -1 other) of one frame for one difficulty level."""
    cls = class_name.lower()
    same = gt.lower_names == cls
    ignore = gt.occlusion > MAX_OCCLUSION[level]
    gt_flags = np.where(same & ~ignore, 0, np.where(same & ignore, 1, -1)).astype(np.int64)
    dt_flags = np.where(dt.lower_names == cls, 0, -1).astype(np.int64)
    return gt_flags, dt_flags


def evaluate_astyx(gt: Mapping[str, EvalBoxes], dt: Mapping[str, EvalBoxes],
                   classes: Sequence[str] = ASTYX_EVAL_CLASSES) -> ProtocolResult:
    """Evaluate radar-frame detections against Astyx ground truth (protocol ``astyx``)."""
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
            flags = [astyx_flags(g, d, cls, level) for g, d in zip(gts, dts)]
            entry = {}
            for metric in ("3d", "bev"):
                inputs = [match_input(g, d, ov[metric], gf, df) for g, d, ov, (gf, df) in zip(gts, dts, overlaps, flags)]
                curve = evaluate_curve(inputs, MIN_OVERLAP)
                entry[metric] = {"r11": curve.ap_r11, "r40": curve.ap_r40}
                counts[level][cls] = curve.num_valid_gt
            metrics[level][cls] = entry
    return ProtocolResult("astyx", metrics, counts, len(frame_ids))


def astyx_eval_boxes(names: Sequence[str], boxes: np.ndarray, scores: Optional[np.ndarray] = None,
                     occlusion: Optional[np.ndarray] = None) -> EvalBoxes:
    """EvalBoxes of radar-frame boxes (N, 7) ``(x, y, z, l, w, h, yaw)``."""
    return EvalBoxes.from_radar(names, boxes, scores=scores, occlusion=occlusion)
