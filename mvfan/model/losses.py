"""Losses of the anchor head (DESIGN.md sec. 5; the paper's Eqs. loss_loc, loss_cls, loss_total).

* ``cls``: sigmoid focal loss (alpha 0.25, gamma 2) over the non-ignored anchors, one-hot over
  the classes (background = all zeros), summed and divided by the number of positive anchors
  of the whole batch (clamped >= 1).
* ``loc``: smooth L1 on the six centre/size residuals ``(dx, dy, dz, dl, dw, dh)`` of the
  positives, summed over the six and divided by the number of positives.
* ``dir``: smooth L1 on ``sin(yaw_pred - yaw_gt)`` of the positives (the paper's angle term;
  SECOND writes it as ``sin a cos b - cos a sin b``), divided by the number of positives.
* ``dir_cls``: cross-entropy of the direction bins (see :func:`mvfan.model.box_coder.direction_target`)
  on the positives, divided by the number of positives.

Smooth L1 uses beta = 1/9 (SECOND / OpenPCDet's sigma = 3, beta = 1 / sigma^2): residuals are a
few tenths at most, and a small beta keeps their gradient near L1's.

``total = 1 * cls + 2 * loc + 0.2 * dir + 0.2 * dir_cls``; the detector adds ``L_ax``.

Two choices of the config (``model.yaw_in_loc``, ``model.loss_normalize``; docs/results.md measures them):

* ``yaw_in_loc``: the sine term is the 7th residual of ``loc`` (weight 2, as in SECOND and OpenPCDet)
  instead of a separate term weighted 0.2 (the paper's Eq. loss_total read literally). ``dir`` is
  still reported, but not added to ``total`` a second time.
* ``loss_normalize``: ``"batch"`` divides every term by the positive anchors of the whole batch, so a
  frame with no objects does not weigh its background as much as a frame full of cars;
  ``"frame"`` divides each frame's terms by that frame's positives and averages the frames (OpenPCDet).

All terms are computed in float32 (also under bf16 autocast), and with no positive anchor
``loc``, ``dir`` and ``dir_cls`` are exactly 0 while ``cls`` still trains the background.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from mvfan.model.anchor_head import HeadOutput
from mvfan.model.assigner import AssignResult
from mvfan.model.box_coder import DIR_OFFSET, ResidualCoder, direction_target


@dataclass(frozen=True)
class HeadLossConfig:
    """Weights and hyper-parameters of :func:`anchor_head_loss`.

    The fields that a config sets carry the names of their ``ModelConfig`` fields (mvfan/config/schema.py),
    where they are documented: ``weight_cls``, ``weight_loc``, ``weight_dir``, ``weight_dir_cls``,
    ``yaw_in_loc``, ``loss_normalize``. The others are the anchor head's fixed choices.
    """

    weight_cls: float = 1.0
    weight_loc: float = 2.0
    weight_dir: float = 0.2
    weight_dir_cls: float = 0.2
    yaw_in_loc: bool = False
    loss_normalize: str = "batch"
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    smooth_l1_beta: float = 1.0 / 9.0
    dir_offset: float = DIR_OFFSET

    def __post_init__(self) -> None:
        if self.loss_normalize not in ("batch", "frame"):
            raise ValueError(f"loss_normalize must be 'batch' or 'frame', got {self.loss_normalize!r}")


@dataclass(frozen=True)
class HeadLosses:
    """Scalar float32 loss tensors; ``total`` is the weighted sum of the four terms."""

    total: Tensor
    cls: Tensor
    loc: Tensor
    dir: Tensor
    dir_cls: Tensor

    def as_dict(self) -> dict:
        """Plain floats for logging."""
        return {name: float(getattr(self, name).detach()) for name in ("total", "cls", "loc", "dir", "dir_cls")}


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Element-wise sigmoid focal loss (RetinaNet), unreduced.

    Args:
        logits: (...,) float logits.
        targets: (...,) float 0/1 targets, same shape.

    Returns:
        (...,) float loss, ``-alpha_t (1 - p_t)^gamma log p_t``.
    """
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return alpha_t * (1 - p_t).pow(gamma) * ce


def _smooth_l1(x: Tensor, beta: float) -> Tensor:
    """Element-wise smooth L1 of a residual (against 0)."""
    return F.smooth_l1_loss(x, torch.zeros_like(x), beta=beta, reduction="none")


def anchor_head_loss(
    *,
    head_output: HeadOutput,
    anchors: Tensor,
    targets: AssignResult,
    box_coder: ResidualCoder = ResidualCoder(),
    config: HeadLossConfig = HeadLossConfig(),
) -> HeadLosses:
    """The anchor head's losses for a batch.

    Args:
        head_output: predictions, (B, A, num_classes) / (B, A, 7) / (B, A, num_dir_bins).
        anchors: (A, 7) anchors in the head's layout.
        targets: batched :class:`AssignResult` ((B, A) fields), from
            :func:`mvfan.model.assigner.assign_batch`.

    Returns:
        :class:`HeadLosses` of float32 scalars.
    """
    # Autocast off: every term in float32 whatever the caller's autocast (bf16 sums lose positives).
    with torch.autocast(device_type=head_output.cls_logits.device.type, enabled=False):
        return _losses(head_output, anchors, targets, box_coder, config)


def _losses(head_output: HeadOutput, anchors: Tensor, targets: AssignResult, box_coder: ResidualCoder, config: HeadLossConfig) -> HeadLosses:
    cls_logits = head_output.cls_logits.float()  # (B, A, C)
    deltas = head_output.box_deltas.float()  # (B, A, 7)
    dir_logits = head_output.dir_logits.float()  # (B, A, D)
    b, a, num_classes = cls_logits.shape
    if targets.cls_target.shape != (b, a) or anchors.shape[0] != a:
        raise ValueError(
            f"anchor_head_loss: head output has {b} frames x {a} anchors, targets {tuple(targets.cls_target.shape)}, "
            f"anchors {tuple(anchors.shape)}"
        )
    cls_target = targets.cls_target.to(cls_logits.device)  # (B, A)
    positive = cls_target > 0  # (B, A)
    if config.loss_normalize == "frame":  # each frame by its positives, then the mean over frames
        frame_weight = 1.0 / (positive.sum(1).clamp(min=1).float() * b)  # (B,)
        weight_pos = frame_weight.unsqueeze(1).expand(b, a)[positive]  # (P,)

        def reduce(values: Tensor, weights: Tensor) -> Tensor:
            return (values * weights).sum()
    else:  # one count for the batch
        normaliser = positive.sum().clamp(min=1).float()  # ()
        frame_weight = weight_pos = None

        def reduce(values: Tensor, weights: Optional[Tensor]) -> Tensor:
            return values.sum() / normaliser

    one_hot = F.one_hot(cls_target.clamp(min=0), num_classes + 1)[..., 1:].float()  # (B, A, C), bg = zeros
    cared = (cls_target >= 0).float().unsqueeze(-1)  # (B, A, 1)
    focal = sigmoid_focal_loss(cls_logits, one_hot, alpha=config.focal_alpha, gamma=config.focal_gamma)  # (B, A, C)
    cls_loss = reduce(focal * cared, None if frame_weight is None else frame_weight.view(b, 1, 1))  # (B, A, C) -> ()

    anchors_pos = anchors.float().to(deltas.device).expand(b, a, -1)[positive]  # (P, 7)
    gt_pos = targets.matched_boxes.float().to(deltas.device)[positive]  # (P, 7)
    pred_pos = deltas[positive]  # (P, 7)
    target_pos = box_coder.encode(gt_pos, anchors_pos)  # (P, 7)
    loc_loss = reduce(_smooth_l1(pred_pos[:, :6] - target_pos[:, :6], config.smooth_l1_beta),
                      None if weight_pos is None else weight_pos.unsqueeze(1))  # (P, 6) -> ()
    # yaw_pred - yaw_gt = (yaw_a + dyaw_pred) - (yaw_a + dyaw_gt)
    sin_diff = torch.sin(pred_pos[:, 6] - target_pos[:, 6])  # (P,)
    dir_loss = reduce(_smooth_l1(sin_diff, config.smooth_l1_beta), weight_pos)

    num_bins = dir_logits.shape[-1]
    dir_target = direction_target(gt_pos[:, 6], num_bins=num_bins, dir_offset=config.dir_offset)  # (P,)
    dir_cls_loss = reduce(F.cross_entropy(dir_logits[positive], dir_target, reduction="none"), weight_pos)

    if config.yaw_in_loc:  # the sine residual is L_loc's 7th term
        loc_loss = loc_loss + dir_loss
        total = config.weight_cls * cls_loss + config.weight_loc * loc_loss + config.weight_dir_cls * dir_cls_loss
    else:
        total = (
            config.weight_cls * cls_loss
            + config.weight_loc * loc_loss
            + config.weight_dir * dir_loss
            + config.weight_dir_cls * dir_cls_loss
        )
    return HeadLosses(total=total, cls=cls_loss, loc=loc_loss, dir=dir_loss, dir_cls=dir_cls_loss)
