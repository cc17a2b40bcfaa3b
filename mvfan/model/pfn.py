"""Pillar feature net (PointPillars' PFN) and the point decorations of both views (Sec. 3.2).

Points are packed (N rows for all frames, see :class:`mvfan.ops.pillarize.Pillars`); a pillar's
feature is the max over its kept points of ``ReLU(BN(Linear(decorated point)))``.

Decorated channels, in order (``C`` = the raw point features handed in, e.g. all 7 VoD columns):

* BEV view, ``C + 5`` channels (``C + 6`` with ``z_centre``)::

      [0, C)      the raw point features, unchanged
      C + 0..2    x - mean_x, y - mean_y, z - mean_z   (mean over the kept points of the pillar)
      C + 3..4    x - centre_x, y - centre_y           (centre of the pillar's BEV cell)
      C + 5       z - centre_z                         (only with ``z_centre``: OpenPCDet's PillarVFE)

* Cylinder view, ``C + 8`` channels::

      [0, C)      the raw point features, unchanged
      C + 0..2    rho, phi, z                         (cylinder coordinates of the point)
      C + 3..5    rho - mean_rho, phi - mean_phi, z - mean_z   (mean over the kept points)
      C + 6..7    phi - centre_phi, z - centre_z      (centre of the pillar's (phi, z) cell)

The PointPillars paper decorates with the x, y offsets from the pillar centre; OpenPCDet's
PillarVFE (the code base of the published Astyx baselines) adds z as well: ``model.pfn_z_centre``.

BatchNorm statistics of the PFN (``model.pfn_norm``): ``"points"`` normalises over the kept points
only; ``"slots"`` reproduces OpenPCDet, whose PFN runs on the padded (pillars x max_points) tensor:
the empty slots hold zeros (so the bias-free Linear gives zeros), they enter the BatchNorm statistics,
and their ``ReLU(BN(0))`` enters the max of every pillar with fewer than max_points points.

The pillar means are taken over the points the PFN keeps (``Pillars.point_keep``), so the
decoration of a pillar does not depend on points that its max never sees; the points beyond the cap
are still decorated (against that same mean) but take no part in the PFN.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mvfan.ops.pillarize import Pillars, pillar_centres
from mvfan.ops.scatter import scatter_max, scatter_mean, segment_counts

VIEWS = ("bev", "cylinder")
_EXTRA_CHANNELS = {"bev": 3 + 2, "cylinder": 3 + 3 + 2}
PFN_NORMS = ("points", "slots")


def decorated_channels(num_features: int, view: str, z_centre: bool = False) -> int:
    """Width of the decorated points of ``view`` ("bev" or "cylinder") for ``num_features`` raw columns.

    ``z_centre`` adds the BEV view's ``z - centre_z`` column (the cylinder view has its z offset already).
    """
    if view not in _EXTRA_CHANNELS:
        raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
    if num_features < 0:
        raise ValueError(f"num_features must be >= 0, got {num_features}")
    return num_features + _EXTRA_CHANNELS[view] + int(bool(z_centre) and view == "bev")


class PointBatchNorm1d(nn.BatchNorm1d):
    """BatchNorm1d over packed points (N, C) that tolerates N < 2 while training.

    A batch of zero or one point has no batch statistics; it is then normalised with the running
    statistics (which stay unchanged), as in evaluation.
    """

    def forward(self, x: Tensor) -> Tensor:
        if self.training and x.shape[0] < 2:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
        return super().forward(x)


class LinearBNReLU(nn.Module):
    """Point-wise ``ReLU(BN(Linear(x)))`` on (N, C_in) -> (N, C_out); the PFN layer, reused elsewhere.

    The Linear has no bias (the norm's shift replaces it); BN eps 1e-3, momentum 0.01 as in PointPillars.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels, bias=False)
        self.norm = PointBatchNorm1d(out_channels, eps=1e-3, momentum=0.01)

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(self.norm(self.linear(x)))  # (N, C_in) -> (N, C_out)


class PillarFeatureNet(nn.Module):
    """One PFN layer then a max over the kept points of each pillar.

    Args:
        in_channels: width of the decorated points, see :func:`decorated_channels`.
        out_channels: width of the pillar features (64 in the paper).
        norm: ``"points"`` (BatchNorm over the kept points) or ``"slots"`` (over the padded
            pillars x ``max_points_per_pillar`` slots, empty ones included, as OpenPCDet; module docstring).
        max_points_per_pillar: the slots per pillar of ``"slots"``.
    """

    def __init__(self, in_channels: int, out_channels: int = 64, norm: str = "points", max_points_per_pillar: int = 10) -> None:
        super().__init__()
        if norm not in PFN_NORMS:
            raise ValueError(f"norm must be one of {PFN_NORMS}, got {norm!r}")
        if max_points_per_pillar < 1:
            raise ValueError(f"max_points_per_pillar must be >= 1, got {max_points_per_pillar}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.norm = norm
        self.max_points_per_pillar = max_points_per_pillar
        self.layer = LinearBNReLU(in_channels, out_channels)

    def forward(self, decorated: Tensor, pillars: Pillars) -> Tensor:
        """Pillar features.

        Args:
            decorated: (N, in_channels) float decorated points, aligned with ``pillars.point_pillar``.
            pillars: the pillars of the N points.

        Returns:
            (P, out_channels) features, P = ``pillars.num_pillars``; BN statistics from the kept points
            (``"points"``) or from every slot of the padded pillars (``"slots"``).
        """
        if decorated.dim() != 2 or decorated.shape[1] != self.in_channels:
            raise ValueError(f"PillarFeatureNet expects (N, {self.in_channels}) decorated points, got {tuple(decorated.shape)}")
        keep = pillars.kept_rows  # (K,) rows of the kept points
        kept_pillar = pillars.point_pillar[keep]  # (K,)
        if self.norm == "points":
            x = self.layer(decorated[keep])  # (K, C_in) -> (K, C_out)
            return scatter_max(x, kept_pillar, pillars.num_pillars)  # (K, C_out) -> (P, C_out)
        x = self.layer.linear(decorated[keep])  # (K, C_in) -> (K, C_out)
        k, p = x.shape[0], pillars.num_pillars
        if not self.training:
            # Evaluation: BatchNorm is per-row, so the empty slots' row can always be appended (a pillar
            # without empty slots ignores it); no branch on the count (an exported graph has none).
            y = F.relu(self.layer.norm(torch.cat([x, x.new_zeros(1, x.shape[1])])))  # (K + 1, C_out)
            pooled = scatter_max(y[:k], kept_pillar, p)  # (K, C_out) -> (P, C_out)
            short = (segment_counts(kept_pillar, p) < self.max_points_per_pillar).unsqueeze(1)  # (P, 1)
            return torch.where(short, torch.maximum(pooled, y[k]), pooled)  # (P, C_out)
        empty = p * self.max_points_per_pillar - k  # zero slots of the padded tensor
        if empty < 0:
            raise ValueError(f"PillarFeatureNet: {k} kept points in {p} pillars exceed max_points_per_pillar "
                             f"{self.max_points_per_pillar}; build it with the pillarizer's cap")
        # One zero row stands for every empty slot in the output; all of them enter the statistics.
        slots = torch.cat([x, x.new_zeros(1, x.shape[1])]) if empty else x  # (K [+ 1], C_out)
        if self.training and empty > 1:
            # In float32 at least: a bf16 weight would round the count of empty slots (to 8 bits).
            weight = torch.ones(slots.shape[0], 1, dtype=torch.promote_types(slots.dtype, torch.float32), device=slots.device)
            weight[-1] = empty
            y = F.relu(_weighted_batch_norm(self.layer.norm, slots, weight, k + empty))
        else:
            y = F.relu(self.layer.norm(slots))  # training with one empty slot: it is a plain row
        pooled = scatter_max(y[:k], kept_pillar, p)  # (K, C_out) -> (P, C_out)
        if not empty:
            return pooled
        count = segment_counts(kept_pillar, p)  # (P,)
        short = (count < self.max_points_per_pillar).unsqueeze(1)  # (P, 1) pillars with empty slots
        return torch.where(short, torch.maximum(pooled, y[k]), pooled)  # (P, C_out)


def _weighted_batch_norm(norm: nn.BatchNorm1d, x: Tensor, weight: Tensor, n: int) -> Tensor:
    """Training-mode BatchNorm of (R, C) rows where row r stands for ``weight[r]`` equal rows (n in all).

    Normalises ``x`` with the statistics of the n expanded rows (biased variance) and updates the
    running statistics as :class:`nn.BatchNorm1d` would have on them (unbiased variance; momentum
    None is the cumulative average, as :func:`mvfan.model.norm.recompute_batchnorm_stats` sets it).
    """
    dtype = x.dtype
    work = torch.promote_types(dtype, torch.float32)  # statistics in float32 at least, also under bf16 autocast
    x, weight = x.to(work), weight.to(work)  # the caller's weight is float32 or wider: this does not round it
    mean = (x * weight).sum(0) / n  # (C,)
    var = ((x - mean).square() * weight).sum(0) / n  # (C,)
    if norm.track_running_stats:
        with torch.no_grad():
            norm.num_batches_tracked.add_(1)
            m = 1.0 / float(norm.num_batches_tracked) if norm.momentum is None else norm.momentum
            norm.running_mean.mul_(1 - m).add_(mean.detach().to(norm.running_mean.dtype), alpha=m)
            norm.running_var.mul_(1 - m).add_((var.detach() * (n / max(n - 1, 1))).to(norm.running_var.dtype), alpha=m)
    return ((x - mean) * torch.rsqrt(var + norm.eps) * norm.weight + norm.bias).to(dtype)


def _pillar_mean(values: Tensor, pillars: Pillars) -> Tensor:
    """(N, D) per-point mean of ``values`` over the kept points of the point's pillar."""
    keep = pillars.kept_rows  # (K,)
    mean = scatter_mean(values[keep], pillars.point_pillar[keep], pillars.num_pillars)  # (P, D)
    return mean[pillars.point_pillar]  # (P, D) -> (N, D)


def _check_points(name: str, t: Tensor, n: int, width: int = -1) -> None:
    if t.dim() != 2 or t.shape[0] != n or (width >= 0 and t.shape[1] != width):
        want = f"({n}, {width if width >= 0 else 'C'})"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")


def decorate_bev(xyz: Tensor, features: Tensor, pillars: Pillars, z_centre: bool = False) -> Tensor:
    """Decorate points for the BEV PFN (channel layout in the module docstring).

    Args:
        xyz: (N, 3) float point positions (x, y, z) in metres, the coordinates pillarized on the BEV grid.
        features: (N, C) float raw point features.
        pillars: BEV pillars of the N points.
        z_centre: also ``z - centre_z`` (OpenPCDet's PillarVFE).

    Returns:
        (N, C + 5) decorated points (C + 6 with ``z_centre``), dtype of ``features``.
    """
    n = pillars.point_pillar.shape[0]
    _check_points("xyz", xyz, n, 3)
    _check_points("features", features, n)
    xyz = xyz.to(features.dtype)
    centre = pillar_centres(pillars, xyz.dtype)[pillars.point_pillar]  # (P, 3) -> (N, 3)
    to_mean = xyz - _pillar_mean(xyz, pillars)  # (N, 3)
    to_centre = xyz[:, 0:3 if z_centre else 2] - centre[:, 0:3 if z_centre else 2]  # (N, 2 or 3)
    return torch.cat([features, to_mean, to_centre], dim=1)  # (N, C + 5 or 6)


def cylinder_coords(xyz: Tensor) -> Tensor:
    """(N, 3) cylinder coordinates ``(rho, phi, z)`` of (N, 3) xyz (Eq. cylinder, DESIGN.md sec. 1).

    ``rho = hypot(x, y)``, ``phi = atan2(y, x) + pi / 2`` (the forward half-plane x >= 0 maps to
    [0, pi]; +y, to the left, gives phi > pi / 2), ``z`` unchanged.
    """
    x, y, z = xyz.unbind(dim=1)  # (N,) each
    return torch.stack([torch.hypot(x, y), torch.atan2(y, x) + math.pi / 2, z], dim=1)  # (N, 3)


def decorate_cylinder(xyz: Tensor, cyl: Tensor, features: Tensor, pillars: Pillars) -> Tensor:
    """Decorate points for the cylinder PFN (channel layout in the module docstring).

    Args:
        xyz: (N, 3) float positions; only checked for shape (the decoration uses ``cyl``), kept so that
            both decorations take the same leading argument.
        cyl: (N, 3) float ``(rho, phi, z)`` from :func:`cylinder_coords`, the coordinates pillarized on
            the cylinder grid.
        features: (N, C) float raw point features.
        pillars: cylinder pillars of the N points.

    Returns:
        (N, C + 8) decorated points, dtype of ``features``.
    """
    n = pillars.point_pillar.shape[0]
    _check_points("xyz", xyz, n, 3)
    _check_points("cyl", cyl, n, 3)
    _check_points("features", features, n)
    cyl = cyl.to(features.dtype)
    centre = pillar_centres(pillars, cyl.dtype)[pillars.point_pillar]  # (P, 3) -> (N, 3)
    to_mean = cyl - _pillar_mean(cyl, pillars)  # (N, 3)
    to_centre = cyl[:, 1:3] - centre[:, 1:3]  # (N, 2): phi, z
    return torch.cat([features, cyl, to_mean, to_centre], dim=1)  # (N, C + 8)
