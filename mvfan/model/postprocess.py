"""Head outputs -> per-frame :class:`mvfan.structures.Detections` (DESIGN.md sec. 5).

Per frame, as OpenPCDet's single-head multi-class anchor head:

1. sigmoid scores; each anchor keeps its best class and that class's score;
2. anchors scoring below ``score_threshold`` are dropped (before decoding: decoding is per anchor,
   so only the few kept anchors of the ~150k are decoded);
3. boxes decoded from the residuals; the direction classifier picks the half turn
   (:func:`mvfan.model.box_coder.apply_direction`); yaw wrapped to (-pi, pi]; a box that decodes
   to a non-finite value is dropped;
4. **class-aware NMS**: per class, the top ``nms_pre_max`` boxes by score go through rotated BEV
   NMS at ``nms_iou_threshold`` (a car never suppresses a pedestrian it overlaps; VoD's 0.01
   threshold would otherwise wipe out pedestrians next to cars and cyclists on parked bikes);
5. the survivors of all classes, sorted by score, capped at ``max_detections``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Sequence

import torch
from torch import Tensor

from mvfan.model.anchor_head import HeadOutput
from mvfan.model.box_coder import DIR_LIMIT_OFFSET, DIR_OFFSET, ResidualCoder, apply_direction
from mvfan.ops.nms import rotated_nms
from mvfan.structures import Boxes3D, Detections, wrap_angle

BEV_COLUMNS = [0, 1, 3, 4, 6]  # (x, y, l, w, yaw) of a (x, y, z, l, w, h, yaw) box


@dataclass(frozen=True)
class Decoding:
    """The decoding options of :func:`decode_detections`, named as their ``ModelConfig`` fields.

    A model holds the options of its config (``MVFAN.decoding``); a caller that wants others passes
    its own to ``decode``, e.g. ``dataclasses.replace(model.decoding, score_threshold=0.3)``.

    Attributes:
        score_threshold: minimum sigmoid score kept.
        nms_iou_threshold: BEV IoU above which a lower-scoring box of the same class is suppressed.
        nms_pre_max: most boxes a class takes into NMS (the top scores).
        max_detections: most boxes a frame.
    """

    score_threshold: float = 0.1
    nms_iou_threshold: float = 0.01
    nms_pre_max: int = 1000
    max_detections: int = 500

    def __post_init__(self) -> None:
        if (self.score_threshold < 0 or not 0 <= self.nms_iou_threshold <= 1 or self.max_detections < 1
                or self.nms_pre_max < 1):
            raise ValueError(
                f"decode_detections: need score_threshold >= 0, 0 <= nms_iou_threshold <= 1, max_detections >= 1, "
                f"nms_pre_max >= 1; got {self.score_threshold}, {self.nms_iou_threshold}, {self.max_detections}, "
                f"{self.nms_pre_max}"
            )


def _empty(frame_id: str, classes: Sequence[str], device: torch.device) -> Detections:
    """``Detections.empty`` on the input's device."""
    return Detections(
        frame_id,
        Boxes3D.empty(dtype=torch.float32, device=device),
        torch.zeros(0, device=device),
        torch.zeros(0, dtype=torch.int64, device=device),
        tuple(classes),
    )


def _frame_detections(
    cls_logits: Tensor,
    deltas: Tensor,
    dir_logits: Tensor,
    anchors: Tensor,
    frame_id: str,
    classes: Sequence[str],
    *,
    score_threshold: float,
    nms_iou_threshold: float,
    max_detections: int,
    nms_pre_max: int,
    dir_offset: float,
    dir_limit_offset: float,
    box_coder: ResidualCoder,
) -> Detections:
    """Threshold, decoding of the kept anchors, class-aware NMS of one frame.

    Args:
        cls_logits: (A, C), deltas: (A, 7), dir_logits: (A, D) float32 head outputs.
        anchors: (A, 7) float32 anchors.
    """
    scores, labels = torch.sigmoid(cls_logits).max(dim=1)  # (A,), (A,)
    idx = torch.nonzero((scores >= score_threshold) & torch.isfinite(scores)).reshape(-1)  # (N,)
    # Decoding is per anchor, so decoding the kept anchors only gives the same boxes.
    boxes = box_coder.decode(deltas[idx], anchors[idx])  # (N, 7)
    yaw = apply_direction(boxes[:, 6], dir_logits[idx].argmax(dim=-1), num_bins=dir_logits.shape[-1],
                          dir_offset=dir_offset, dir_limit_offset=dir_limit_offset)  # (N,)
    boxes = torch.cat([boxes[:, :6], wrap_angle(yaw).unsqueeze(-1)], dim=-1)  # (N, 7)
    finite = torch.isfinite(boxes).all(dim=1)  # (N,)
    if not bool(finite.all()):
        idx, boxes = idx[finite], boxes[finite]
    scores, labels = scores[idx], labels[idx]  # (N,)
    kept: List[Tensor] = []
    for c in torch.unique(labels).tolist():
        cand = torch.nonzero(labels == c).reshape(-1)  # (N_c,) positions among the kept anchors
        if cand.numel() > nms_pre_max:
            cand = cand[torch.topk(scores[cand], nms_pre_max).indices]
        survivors = rotated_nms(boxes[cand][:, BEV_COLUMNS], scores[cand], nms_iou_threshold, max_detections)
        kept.append(cand[survivors])
    if not kept:
        return _empty(frame_id, classes, boxes.device)
    final = torch.cat(kept)  # (K,)
    order = torch.argsort(scores[final], descending=True)[: max_detections]
    final = final[order]
    return Detections(frame_id, Boxes3D(boxes[final]), scores[final], labels[final], tuple(classes))


def decode_detections(
    head_output: HeadOutput,
    anchors: Tensor,
    frame_ids: Sequence[str],
    classes: Sequence[str],
    *,
    score_threshold: float = 0.1,
    nms_iou_threshold: float = 0.01,
    max_detections: int = 500,
    nms_pre_max: int = 1000,
    dir_offset: float = DIR_OFFSET,
    dir_limit_offset: float = DIR_LIMIT_OFFSET,
    box_coder: ResidualCoder = ResidualCoder(),
) -> List[Detections]:
    """Detections of every frame of a batch.

    Args:
        head_output: (B, A, C) / (B, A, 7) / (B, A, D) predictions (any float dtype).
        anchors: (A, 7) anchors in the head's layout.
        frame_ids: the B frame ids.
        classes: the C detection classes, in the head's order.
        score_threshold: minimum sigmoid score kept.
        nms_iou_threshold: BEV IoU above which a lower-scoring box of the same class is suppressed.
        max_detections: most boxes a frame.
        nms_pre_max: most boxes a class takes into NMS (the top scores).
        dir_offset, dir_limit_offset: direction-bin convention (see :mod:`mvfan.model.box_coder`).

    Returns:
        B :class:`Detections` (radar frame, float32 boxes, yaw in (-pi, pi], scores in [0, 1],
        sorted by descending score); a frame without detections gets an empty one.
    """
    Decoding(score_threshold, nms_iou_threshold, nms_pre_max, max_detections)  # checks the options
    cls_logits = head_output.cls_logits.detach().float()  # (B, A, C)
    deltas = head_output.box_deltas.detach().float()  # (B, A, 7)
    dir_logits = head_output.dir_logits.detach().float()  # (B, A, D)
    b, a, c = cls_logits.shape
    if len(frame_ids) != b or anchors.shape[0] != a or len(classes) != c:
        raise ValueError(
            f"decode_detections: head output {b} frames x {a} anchors x {c} classes, but {len(frame_ids)} frame ids, "
            f"{anchors.shape[0]} anchors and {len(classes)} classes {tuple(classes)}"
        )
    anchors = anchors.detach().float().to(deltas.device)  # (A, 7)
    settings = dict(
        score_threshold=score_threshold, nms_iou_threshold=nms_iou_threshold, max_detections=max_detections, nms_pre_max=nms_pre_max,
        dir_offset=dir_offset, dir_limit_offset=dir_limit_offset, box_coder=box_coder,
    )
    return [_frame_detections(cls_logits[i], deltas[i], dir_logits[i], anchors, frame_ids[i], classes, **settings) for i in range(b)]
