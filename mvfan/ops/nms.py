"""Rotated non-maximum suppression on bird's-eye-view rectangles (pure torch)."""

from __future__ import annotations

import torch
from torch import Tensor

from mvfan.ops.iou import bev_iou

__all__ = ["rotated_nms"]


def rotated_nms(boxes_bev: Tensor, scores: Tensor, iou_threshold: float, max_out: int) -> Tensor:
    """Greedy NMS: keep the best box, drop every box overlapping it by more than the threshold.

    Args:
        boxes_bev: (N, 5) rectangles ``(x, y, l, w, yaw)``.
        scores: (N,) scores; ties keep the lower index first.
        iou_threshold: boxes with BEV IoU strictly greater than this with a kept box are dropped.
        max_out: at most this many boxes are kept.

    Returns:
        (K,) int64 indices into the inputs, by descending score.
    """
    n = boxes_bev.shape[0]
    if n == 0 or max_out <= 0:
        return torch.zeros(0, dtype=torch.int64, device=boxes_bev.device)
    order = torch.argsort(scores.detach().float(), descending=True, stable=True)  # (N,)
    boxes = boxes_bev.detach()[order]
    overlap = bev_iou(boxes, boxes) > iou_threshold  # (N, N), computed once
    overlap_rows = overlap.cpu()  # the greedy loop is sequential; keep it off the accelerator
    suppressed = torch.zeros(n, dtype=torch.bool)
    keep = []
    for i in range(n):
        if suppressed[i]:
            continue
        keep.append(i)
        if len(keep) >= max_out:
            break
        suppressed |= overlap_rows[i]
    kept = torch.tensor(keep, dtype=torch.int64)
    return order[kept.to(order.device)]
