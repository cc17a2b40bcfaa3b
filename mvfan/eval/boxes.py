"""Ground truth and detections of one frame in the evaluator's form, and their overlaps.

Both protocols evaluate in the frame their files are written in: VoD in the KITTI camera frame
(labels and detection files), Astyx in the radar frame (its own JSON annotations).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch

from mvfan.data.kitti_format import KittiObject, is_dontcare
from mvfan.ops.iou import box2d_iou, box3d_iou_pairwise

METRICS = ("2d", "bev", "3d")


@dataclass(frozen=True)
class EvalBoxes:
    """The N boxes of one frame (float64 numpy arrays).

    Args:
        names: N class names as written in the files.
        bev: (N, 5) BEV rectangles ``(u, v, l, w, angle)`` for :mod:`mvfan.ops.iou`.
        vertical: (N, 2) ``(low, high)`` extent along the vertical axis.
        bbox: (N, 4) image boxes ``(x1, y1, x2, y2)`` in pixels (the 40 px rules, the 2D metric).
        alpha: (N,) observation angle (AOS); -10 where unknown (the KITTI convention).
        scores: (N,) detection scores (0 for ground truth).
        occlusion: (N,) int occlusion level (-1 where unknown).
        location: (N, 3) the position the region filters use (VoD: camera-frame bottom centre).
    """

    names: tuple
    bev: np.ndarray
    vertical: np.ndarray
    bbox: np.ndarray
    alpha: np.ndarray
    scores: np.ndarray
    occlusion: np.ndarray
    location: np.ndarray

    def __len__(self) -> int:
        return len(self.names)

    @property
    def lower_names(self) -> np.ndarray:
        return np.array([n.lower() for n in self.names], dtype=object)

    def heights(self) -> np.ndarray:
        return self.bbox[:, 3] - self.bbox[:, 1]

    @classmethod
    def from_kitti(cls, objects: Sequence[KittiObject]) -> "EvalBoxes":
        """KITTI label or detection lines, camera frame: BEV (x, z, l, w, -ry), vertical [y - h, y].

        The official kernel turns corners by -ry in the (x, z) plane (the camera's y axis points
        down), which is a +angle turn of :func:`mvfan.ops.iou.bev_corners` by -ry.

        ``DontCare`` rows keep their name and image box (the 2D metric's DontCare regions) and get
        an empty BEV rectangle and vertical extent instead of their placeholders (sizes -1,
        location -1000): they overlap nothing in BEV and 3D, as the placeholders do in the official code.
        """
        n = len(objects)
        care = np.array([not is_dontcare(o) for o in objects], dtype=bool)
        loc = np.array([o.location for o in objects], dtype=np.float64).reshape(n, 3)
        h = np.array([o.h for o in objects], dtype=np.float64) * care
        w = np.array([o.w for o in objects], dtype=np.float64) * care
        l = np.array([o.l for o in objects], dtype=np.float64) * care
        ry = np.array([o.rotation_y for o in objects], dtype=np.float64) * care
        return cls(
            names=tuple(o.type for o in objects),
            bev=np.stack([loc[:, 0], loc[:, 2], l, w, -ry], axis=1).reshape(n, 5),
            vertical=np.stack([loc[:, 1] - h, loc[:, 1]], axis=1).reshape(n, 2),
            bbox=np.array([o.bbox for o in objects], dtype=np.float64).reshape(n, 4),
            alpha=np.array([o.alpha for o in objects], dtype=np.float64),
            scores=np.array([0.0 if o.score is None else o.score for o in objects], dtype=np.float64),
            occlusion=np.array([o.occluded for o in objects], dtype=np.int64),
            location=loc,
        )

    @classmethod
    def from_radar(cls, names: Sequence[str], boxes: np.ndarray, scores: Optional[np.ndarray] = None,
                   occlusion: Optional[np.ndarray] = None, bbox: Optional[np.ndarray] = None) -> "EvalBoxes":
        """Radar-frame boxes (N, 7) ``(x, y, z, l, w, h, yaw)``: BEV (x, y, l, w, yaw), vertical z +- h/2."""
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
        n = len(b)
        return cls(
            names=tuple(names),
            bev=b[:, [0, 1, 3, 4, 6]],
            vertical=np.stack([b[:, 2] - b[:, 5] / 2, b[:, 2] + b[:, 5] / 2], axis=1),
            bbox=np.zeros((n, 4)) if bbox is None else np.asarray(bbox, dtype=np.float64).reshape(n, 4),
            alpha=np.full(n, -10.0),
            scores=np.zeros(n) if scores is None else np.asarray(scores, dtype=np.float64).reshape(n),
            occlusion=np.full(n, -1, dtype=np.int64) if occlusion is None else np.asarray(occlusion, dtype=np.int64).reshape(n),
            location=b[:, 0:3].copy(),
        )


def _pair_index(dt: Sequence[EvalBoxes], gt: Sequence[EvalBoxes]):
    """Global (detection, ground truth) index pairs of every frame, and each frame's slice."""
    dt_start = np.cumsum([0] + [len(x) for x in dt])
    gt_start = np.cumsum([0] + [len(x) for x in gt])
    di, gi, bounds = [], [], [0]
    for f in range(len(dt)):
        nd, ng = len(dt[f]), len(gt[f])
        d, g = np.meshgrid(np.arange(nd), np.arange(ng), indexing="ij")
        di.append(d.reshape(-1) + dt_start[f])
        gi.append(g.reshape(-1) + gt_start[f])
        bounds.append(bounds[-1] + nd * ng)
    cat = lambda parts: np.concatenate(parts).astype(np.int64) if parts else np.zeros(0, np.int64)  # noqa: E731
    return cat(di), cat(gi), bounds


def compute_overlaps(dt: Sequence[EvalBoxes], gt: Sequence[EvalBoxes], metrics: Sequence[str] = METRICS) -> List[Dict[str, np.ndarray]]:
    """Per frame, ``{metric: (D, G) float64 overlap}`` of all detections with all ground truth.

    One batched call for all frames: the BEV intersection is computed once and serves both the
    BEV and the 3D IoU; pairs whose circumscribed circles do not meet are 0 without clipping.
    """
    di, gi, bounds = _pair_index(dt, gt)
    values: Dict[str, np.ndarray] = {}
    if len(di) and ("bev" in metrics or "3d" in metrics):
        pick = lambda field, sets, idx: torch.from_numpy(np.concatenate([getattr(x, field) for x in sets])[idx])  # noqa: E731
        bev, iou3d = box3d_iou_pairwise(pick("bev", dt, di), pick("vertical", dt, di), pick("bev", gt, gi), pick("vertical", gt, gi))
        values["bev"], values["3d"] = bev.numpy(), iou3d.numpy()
    out = []
    for f in range(len(dt)):
        shape = (len(dt[f]), len(gt[f]))
        frame = {}
        for metric in metrics:
            if metric == "2d":
                frame[metric] = box2d_iou(torch.from_numpy(dt[f].bbox), torch.from_numpy(gt[f].bbox)).numpy()
            elif metric in values:
                frame[metric] = values[metric][bounds[f]:bounds[f + 1]].reshape(shape)
            else:
                frame[metric] = np.zeros(shape)
        out.append(frame)
    return out
