"""Residual box coding against anchors (DESIGN.md sec. 5, the paper's Eq. loss_loc, as SECOND).

``dx = (x_gt - x_a) / d_a``, ``dy = (y_gt - y_a) / d_a``, ``dz = (z_gt - z_a) / h_a``,
``dl = log(l_gt / l_a)``, ``dw = log(w_gt / w_a)``, ``dh = log(h_gt / h_a)``,
``dyaw = yaw_gt - yaw_a`` with ``d_a = sqrt(l_a^2 + w_a^2)`` (the anchor's BEV diagonal).
The yaw residual is a plain difference: the losses compare angles through sin(), so it is
never wrapped here; decoded yaws are wrapped by the caller (post-processing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from mvfan.structures import BOX_DIM

# Decoded log-size residuals are clamped to +-log(1000 / 16) (torchvision's bbox_xform_clip):
# an untrained head cannot decode an infinite or zero size, and real boxes stay far inside it.
LOG_SIZE_CLIP = math.log(1000.0 / 16)


@dataclass(frozen=True)
class ResidualCoder:
    """Encode boxes as residuals to anchors and back. Stateless; works on any leading shape.

    Args:
        min_size: sizes are clamped to at least this (metres) before the log in :meth:`encode`.
    """

    min_size: float = 1e-5
    code_size: int = BOX_DIM

    def encode(self, boxes: Tensor, anchors: Tensor) -> Tensor:
        """Residuals of boxes to anchors.

        Args:
            boxes: (..., 7) boxes ``(x, y, z, l, w, h, yaw)``.
            anchors: (..., 7) anchors, broadcastable to ``boxes``.

        Returns:
            (..., 7) residuals ``(dx, dy, dz, dl, dw, dh, dyaw)`` in the broadcast dtype.
        """
        xg, yg, zg, lg, wg, hg, rg = torch.unbind(boxes, dim=-1)
        xa, ya, za, la, wa, ha, ra = torch.unbind(anchors, dim=-1)
        diagonal = torch.sqrt(la * la + wa * wa)  # (...,)
        deltas = [
            (xg - xa) / diagonal,
            (yg - ya) / diagonal,
            (zg - za) / ha,
            torch.log(lg.clamp(min=self.min_size) / la),
            torch.log(wg.clamp(min=self.min_size) / wa),
            torch.log(hg.clamp(min=self.min_size) / ha),
            rg - ra,
        ]
        return torch.stack(deltas, dim=-1)  # (..., 7)

    def decode(self, deltas: Tensor, anchors: Tensor) -> Tensor:
        """Boxes from residuals (the inverse of :meth:`encode`; yaw is ``yaw_a + dyaw``, unwrapped).

        Args:
            deltas: (..., 7) residuals.
            anchors: (..., 7) anchors, broadcastable to ``deltas``.

        Returns:
            (..., 7) boxes; log-size residuals are clamped to +-``LOG_SIZE_CLIP`` first.
        """
        dx, dy, dz, dl, dw, dh, dr = torch.unbind(deltas, dim=-1)
        xa, ya, za, la, wa, ha, ra = torch.unbind(anchors, dim=-1)
        diagonal = torch.sqrt(la * la + wa * wa)  # (...,)
        boxes = [
            dx * diagonal + xa,
            dy * diagonal + ya,
            dz * ha + za,
            torch.exp(dl.clamp(-LOG_SIZE_CLIP, LOG_SIZE_CLIP)) * la,
            torch.exp(dw.clamp(-LOG_SIZE_CLIP, LOG_SIZE_CLIP)) * wa,
            torch.exp(dh.clamp(-LOG_SIZE_CLIP, LOG_SIZE_CLIP)) * ha,
            dr + ra,
        ]
        return torch.stack(boxes, dim=-1)  # (..., 7)


# --------------------------------------------------------------------------- direction bins
#
# The sine in L_dir cannot tell yaw from yaw + pi; SECOND's direction classifier picks the half
# turn. OpenPCDet's convention: dir_offset = pi/4, dir_limit_offset = 0, num_bins = 2. The bin
# boundaries sit at pi/4 and 5pi/4, away from the anchor yaws 0 and pi/2 where most gts lie.

DIR_OFFSET = math.pi / 4
DIR_LIMIT_OFFSET = 0.0


def limit_period(value: Tensor, offset: float, period: float) -> Tensor:
    """``value`` moved by whole periods into ``[-offset * period, (1 - offset) * period)``."""
    return value - torch.floor(value / period + offset) * period


def direction_target(yaw: Tensor, num_bins: int = 2, dir_offset: float = DIR_OFFSET) -> Tensor:
    """Direction bin of yaws: bin of ``(yaw - dir_offset) mod 2pi`` among ``num_bins`` equal bins.

    Args:
        yaw: (...,) yaws in radians (any period).

    Returns:
        (...,) int64 in [0, num_bins); with 2 bins, 1 iff ``(yaw - dir_offset) mod 2pi >= pi``.
    """
    offset_rot = limit_period(yaw - dir_offset, 0.0, 2 * math.pi)  # (...,) in [0, 2pi)
    bins = torch.floor(offset_rot / (2 * math.pi / num_bins)).to(torch.int64)
    return bins.clamp(0, num_bins - 1)


def apply_direction(
    yaw: Tensor, dir_bin: Tensor, num_bins: int = 2, dir_offset: float = DIR_OFFSET, dir_limit_offset: float = DIR_LIMIT_OFFSET
) -> Tensor:
    """Resolve the yaw's ambiguity with a direction bin (OpenPCDet's decode).

    ``yaw' = limit_period(yaw - dir_offset, dir_limit_offset, period) + dir_offset + period * bin``
    with ``period = 2pi / num_bins``.

    Args:
        yaw: (...,) decoded yaws.
        dir_bin: (...,) int64 predicted bins.

    Returns:
        (...,) yaws (not wrapped to (-pi, pi]; wrap with :func:`mvfan.structures.wrap_angle`).
    """
    period = 2 * math.pi / num_bins
    dir_rot = limit_period(yaw - dir_offset, dir_limit_offset, period)  # (...,)
    return dir_rot + dir_offset + period * dir_bin.to(yaw.dtype)
