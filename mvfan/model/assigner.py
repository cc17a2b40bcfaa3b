"""Anchor-to-ground-truth assignment by BEV IoU (DESIGN.md sec. 5; SECOND / OpenPCDet's rule).

Per class c, anchors of class c are compared with the ground-truth boxes of class c only:

* positive if its best IoU >= ``matched_thresholds[c]`` (matched to its best gt);
* additionally, each gt's best anchor(s) (all anchors tying for that gt's highest IoU, if that IoU
  is > 0) are positive and matched to that gt, even below the threshold and overriding any
  other match, so every gt that touches an anchor gets one;
* background if its best IoU < ``unmatched_thresholds[c]`` (and not forced positive);
* ignored otherwise (the band between the thresholds).

Ground-truth boxes labelled -1 (classes that are not detected) are never targets: they are
dropped before matching, so they neither make positives nor stop an anchor being background.

IoU: the "nearest BEV" approximation used for anchor matching in SECOND / OpenPCDet
(``boxes3d_nearest_bev_iou``): each box is rotated to its nearest axis (yaw folded to
[-pi/2, pi/2); if |yaw| >= pi/4, l and w swap) and the IoU of the axis-aligned rectangles is
taken. Anchors are axis aligned (0 and pi/2), so this is exact for them and close for gts;
it is vectorised and cheap for the ~600k anchor x gt pairs of a frame.

Target encoding (``cls_target``, int64): -1 = ignore, 0 = background, ``c + 1`` = positive for
class c.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import torch
from torch import Tensor

from mvfan.structures import BOX_DIM, Batch

IGNORE = -1
BACKGROUND = 0


@dataclass(frozen=True)
class AssignResult:
    """Anchor targets of one frame (shapes (A, ...)) or of a batch (shapes (B, A, ...)).

    Attributes:
        cls_target: (..., A) int64: -1 ignore, 0 background, c + 1 positive for class c.
        positive: (..., A) bool, ``cls_target > 0``.
        matched_gt: (..., A) int64 index of the matched gt within its frame's boxes as given
            (``gt_boxes`` / ``batch.boxes_of(b)``), -1 where not positive.
        matched_boxes: (..., A, 7) the matched gt box of each positive anchor, zeros elsewhere.
    """

    cls_target: Tensor
    positive: Tensor
    matched_gt: Tensor
    matched_boxes: Tensor

    @property
    def num_positive(self) -> int:
        return int(self.positive.sum())


def _nearest_rect(boxes: Tensor) -> Tensor:
    """(n, 7) boxes -> (n, 4) ``x0 y0 x1 y1`` of each box rotated to its nearest axis."""
    rot = boxes[:, 6] - torch.floor(boxes[:, 6] / math.pi + 0.5) * math.pi  # (n,) in [-pi/2, pi/2)
    swap = rot.abs() >= math.pi / 4  # (n,)
    ext_x = torch.where(swap, boxes[:, 4], boxes[:, 3])  # (n,)
    ext_y = torch.where(swap, boxes[:, 3], boxes[:, 4])  # (n,)
    half = torch.stack([ext_x, ext_y], dim=1) / 2  # (n, 2)
    return torch.cat([boxes[:, 0:2] - half, boxes[:, 0:2] + half], dim=1)  # (n, 4) x0 y0 x1 y1


def nearest_bev_iou(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """IoU of boxes rotated to their nearest axis (SECOND / OpenPCDet's matching IoU).

    Args:
        boxes_a: (N, 7) boxes ``(x, y, z, l, w, h, yaw)``.
        boxes_b: (M, 7) boxes.

    Returns:
        (N, M) IoU in [0, 1], in the dtype of ``boxes_a``.
    """

    ra = _nearest_rect(boxes_a)  # (N, 4)
    rb = _nearest_rect(boxes_b.to(boxes_a.dtype))  # (M, 4)
    lo = torch.maximum(ra[:, None, 0:2], rb[None, :, 0:2])  # (N, M, 2)
    hi = torch.minimum(ra[:, None, 2:4], rb[None, :, 2:4])  # (N, M, 2)
    inter = (hi - lo).clamp(min=0).prod(dim=2)  # (N, M)
    area_a = (ra[:, 2:4] - ra[:, 0:2]).prod(dim=1)  # (N,)
    area_b = (rb[:, 2:4] - rb[:, 0:2]).prod(dim=1)  # (M,)
    union = area_a[:, None] + area_b[None, :] - inter  # (N, M)
    return inter / union.clamp(min=torch.finfo(union.dtype).tiny)


def candidate_anchors(anchors: Tensor, gt_boxes: Tensor, layout: Tuple[int, int, int]) -> Optional[Tensor]:
    """(A,) bool: the anchors whose nearest-axis rectangle can overlap a gt's; None: no shortcut.

    Every other anchor has IoU 0 with every gt, so only these need an IoU (about 10% of a radar
    frame's anchors). ``layout`` is the anchors' ``(rows, columns, per cell)`` grid in the order of
    :mod:`mvfan.model.anchors` (rows are x cells, columns y cells), so each gt's candidates are the
    cells of one row range and one column range, found by binary search on the cell centres. The
    ranges are widened by the largest anchor half-extent and a margin, so that float rounding cannot
    drop an anchor that touches a gt.
    """
    rows, cols, per_cell = layout
    if anchors.shape[0] != rows * cols * per_cell or anchors.shape[0] == 0:
        return None
    xs = anchors[:: cols * per_cell, 0].contiguous()  # (rows,) x of each row of cells
    ys = anchors[: cols * per_cell : per_cell, 1].contiguous()  # (cols,) y of each column
    if not (bool((xs[1:] >= xs[:-1]).all()) and bool((ys[1:] >= ys[:-1]).all())):
        return None
    reach = float(anchors[:, 3:5].max()) / 2 + 1e-3  # at least every anchor's half-extent, and a margin
    rect = _nearest_rect(gt_boxes.float())  # (M, 4) x0 y0 x1 y1
    r0 = torch.searchsorted(xs, (rect[:, 0] - reach).contiguous().to(xs.dtype), side="left").tolist()
    r1 = torch.searchsorted(xs, (rect[:, 2] + reach).contiguous().to(xs.dtype), side="right").tolist()
    c0 = torch.searchsorted(ys, (rect[:, 1] - reach).contiguous().to(ys.dtype), side="left").tolist()
    c1 = torch.searchsorted(ys, (rect[:, 3] + reach).contiguous().to(ys.dtype), side="right").tolist()
    cells = torch.zeros(rows, cols, dtype=torch.bool, device=anchors.device)
    for a, b, c, d in zip(r0, r1, c0, c1):
        cells[a:b, c:d] = True
    return cells.view(-1, 1).expand(-1, per_cell).reshape(-1)  # (A,)


def _assign_class(iou: Tensor, matched: float, unmatched: float):
    """Targets of the anchors of one class against its gts.

    Args:
        iou: (A_c, M_c) IoU, M_c >= 1.

    Returns:
        ``(state, gt)``: (A_c,) int64 state (-1 ignore, 0 background, 1 positive) and (A_c,)
        int64 matched gt column (-1 unless positive).
    """
    best_iou, best_gt = iou.max(dim=1)  # (A_c,), (A_c,)
    state = torch.full_like(best_gt, IGNORE)
    state[best_iou < unmatched] = BACKGROUND
    pos = best_iou >= matched  # (A_c,)
    gt = torch.where(pos, best_gt, torch.full_like(best_gt, -1))
    # Each gt's best anchor(s): ties all count; an anchor best for several gts takes the one it
    # overlaps most (first column on exact ties).
    gt_best = iou.max(dim=0).values  # (M_c,)
    is_best = (iou == gt_best[None, :]) & (gt_best[None, :] > 0)  # (A_c, M_c)
    forced_iou, forced_gt = torch.where(is_best, iou, torch.full_like(iou, -1.0)).max(dim=1)  # (A_c,)
    forced = forced_iou > 0  # (A_c,)
    gt = torch.where(forced, forced_gt, gt)
    state[pos | forced] = 1
    return state, gt


def assign_targets(
    *,
    anchors: Tensor,
    anchor_classes: Tensor,
    gt_boxes: Tensor,
    gt_labels: Tensor,
    matched_thresholds: Sequence[float],
    unmatched_thresholds: Sequence[float],
    layout: Optional[Tuple[int, int, int]] = None,
) -> AssignResult:
    """Assign the anchors of one frame (see the module docstring for the rule).

    Args:
        anchors: (A, 7) anchors.
        anchor_classes: (A,) int64 class of each anchor, in [0, num_classes).
        gt_boxes: (M, 7) ground-truth boxes (M may be 0).
        gt_labels: (M,) int64 class index or -1 (not a target).
        matched_thresholds: positive IoU per class (len = num_classes), e.g. (0.60, 0.50, 0.50).
        unmatched_thresholds: background IoU per class, e.g. (0.45, 0.35, 0.35).
        layout: ``(rows, columns, anchors per cell)`` of the anchor grid when the anchors come in
            :class:`mvfan.model.anchors.AnchorGenerator`'s order: only anchors near a gt are then
            scored (:func:`candidate_anchors`); the targets are the same.

    Returns:
        :class:`AssignResult` with (A,)-shaped fields.
    """
    if len(matched_thresholds) != len(unmatched_thresholds):
        raise ValueError(f"assign_targets: {len(matched_thresholds)} matched but {len(unmatched_thresholds)} unmatched thresholds")
    for c, (hi, lo) in enumerate(zip(matched_thresholds, unmatched_thresholds)):
        if not 0 <= lo <= hi <= 1:
            raise ValueError(f"assign_targets: class {c} needs 0 <= unmatched <= matched <= 1, got {lo}, {hi}")
    if anchors.dim() != 2 or anchors.shape[1] != BOX_DIM or anchor_classes.shape != anchors.shape[:1]:
        raise ValueError(f"assign_targets: anchors (A, 7) and anchor_classes (A,), got {tuple(anchors.shape)}, {tuple(anchor_classes.shape)}")
    if gt_boxes.dim() != 2 or gt_boxes.shape[1] != BOX_DIM or gt_labels.shape != gt_boxes.shape[:1]:
        raise ValueError(f"assign_targets: gt_boxes (M, 7) and gt_labels (M,), got {tuple(gt_boxes.shape)}, {tuple(gt_labels.shape)}")
    num_anchors, device = anchors.shape[0], anchors.device
    gt_boxes = gt_boxes.to(device=device, dtype=anchors.dtype)
    gt_labels = gt_labels.to(device)
    cls_target = torch.zeros(num_anchors, dtype=torch.int64, device=device)
    matched_gt = torch.full((num_anchors,), -1, dtype=torch.int64, device=device)
    # Anchors that overlap no gt have IoU 0 with all: background, unless a threshold of 0 makes IoU 0
    # something else (then every anchor is scored).
    targets = gt_labels >= 0
    near = None
    if layout is not None and bool(targets.any()) and min(unmatched_thresholds) > 0:
        near = candidate_anchors(anchors, gt_boxes[targets], layout)
    for c in range(len(matched_thresholds)):
        gt_idx = torch.nonzero(gt_labels == c).reshape(-1)  # (M_c,)
        anchor_idx = torch.nonzero(anchor_classes == c if near is None else (anchor_classes == c) & near).reshape(-1)  # (A_c,)
        if gt_idx.numel() == 0 or anchor_idx.numel() == 0:
            continue  # no gt of this class (or no anchor near one): its anchors stay background
        iou = nearest_bev_iou(anchors[anchor_idx].float(), gt_boxes[gt_idx].float())  # (A_c, M_c)
        state, col = _assign_class(iou, float(matched_thresholds[c]), float(unmatched_thresholds[c]))
        cls_target[anchor_idx] = torch.where(state > 0, torch.full_like(state, c + 1), state)
        matched_gt[anchor_idx] = torch.where(col >= 0, gt_idx[col.clamp(min=0)], col)
    positive = cls_target > 0
    matched_boxes = torch.zeros(num_anchors, BOX_DIM, dtype=anchors.dtype, device=device)
    if bool(positive.any()):
        matched_boxes[positive] = gt_boxes[matched_gt[positive]]
    return AssignResult(cls_target=cls_target, positive=positive, matched_gt=matched_gt, matched_boxes=matched_boxes)


def assign_batch(
    *,
    anchors: Tensor,
    anchor_classes: Tensor,
    batch: Batch,
    matched_thresholds: Sequence[float],
    unmatched_thresholds: Sequence[float],
    layout: Optional[Tuple[int, int, int]] = None,
) -> AssignResult:
    """:func:`assign_targets` for every frame of a batch (the same anchors for all frames).

    Args:
        anchors: (A, 7) anchors.
        anchor_classes: (A,) int64.
        batch: the frames; frame b's gt are ``batch.boxes_of(b)`` / ``batch.labels_of(b)``.

    Returns:
        :class:`AssignResult` with (B, A)-shaped fields (``matched_gt`` indexes frame b's boxes).
    """
    results = [
        assign_targets(
            anchors=anchors,
            anchor_classes=anchor_classes,
            gt_boxes=batch.boxes_of(b).tensor,
            gt_labels=batch.labels_of(b),
            matched_thresholds=matched_thresholds,
            unmatched_thresholds=unmatched_thresholds,
            layout=layout,
        )
        for b in range(batch.batch_size)
    ]
    if not results:
        a = anchors.shape[0]
        empty_long = torch.zeros(0, a, dtype=torch.int64, device=anchors.device)
        return AssignResult(
            cls_target=empty_long,
            positive=empty_long.bool(),
            matched_gt=empty_long,
            matched_boxes=anchors.new_zeros(0, a, BOX_DIM),
        )
    return AssignResult(
        cls_target=torch.stack([r.cls_target for r in results]),  # (B, A)
        positive=torch.stack([r.positive for r in results]),  # (B, A)
        matched_gt=torch.stack([r.matched_gt for r in results]),  # (B, A)
        matched_boxes=torch.stack([r.matched_boxes for r in results]),  # (B, A, 7)
    )
