"""Pillar feature net (PointPillars' PFN) and the point decorations of both views (Sec. 3.2).

Points are packed (N rows for all frames, see :class:`mvfan.ops.pillarize.Pillars`); a pillar's
feature is the max over its kept points of ``ReLU(BN(Linear(decorated point)))``.

Decorated channels, in order (``C`` = the raw point features handed in, e.g. all 7 VoD columns):

* BEV view, ``C + 5`` channels::

      [0, C)      the raw point features, unchanged
      C + 0..2    x - mean_x, y - mean_y, z - mean_z   (mean over the kept points of the pillar)
      C + 3..4    x - centre_x, y - centre_y           (centre of the pillar's BEV cell)

* Cylinder view, ``C + 8`` channels::

      [0, C)      the raw point features, unchanged
      C + 0..2    rho, phi, z                         (cylinder coordinates of the point)
      C + 3..5    rho - mean_rho, phi - mean_phi, z - mean_z   (mean over the kept points)
      C + 6..7    phi - centre_phi, z - centre_z      (centre of the pillar's (phi, z) cell)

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
from mvfan.ops.scatter import scatter_max, scatter_mean

VIEWS = ("bev", "cylinder")
_EXTRA_CHANNELS = {"bev": 3 + 2, "cylinder": 3 + 3 + 2}


def decorated_channels(num_features: int, view: str) -> int:
    """Width of the decorated points of ``view`` ("bev" or "cylinder") for ``num_features`` raw columns."""
    if view not in _EXTRA_CHANNELS:
        raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
    if num_features < 0:
        raise ValueError(f"num_features must be >= 0, got {num_features}")
    return num_features + _EXTRA_CHANNELS[view]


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
    """

    def __init__(self, in_channels: int, out_channels: int = 64) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.layer = LinearBNReLU(in_channels, out_channels)

    def forward(self, decorated: Tensor, pillars: Pillars) -> Tensor:
        """Pillar features.

        Args:
            decorated: (N, in_channels) float decorated points, aligned with ``pillars.point_pillar``.
            pillars: the pillars of the N points.

        Returns:
            (P, out_channels) features, P = ``pillars.num_pillars``; BN statistics come from the kept
            points only.
        """
        if decorated.dim() != 2 or decorated.shape[1] != self.in_channels:
            raise ValueError(f"PillarFeatureNet expects (N, {self.in_channels}) decorated points, got {tuple(decorated.shape)}")
        keep = pillars.point_keep  # (N,) bool
        x = self.layer(decorated[keep])  # (K, C_in) -> (K, C_out)
        return scatter_max(x, pillars.point_pillar[keep], pillars.num_pillars)  # (K, C_out) -> (P, C_out)


def _pillar_mean(values: Tensor, pillars: Pillars) -> Tensor:
    """(N, D) per-point mean of ``values`` over the kept points of the point's pillar."""
    keep = pillars.point_keep
    mean = scatter_mean(values[keep], pillars.point_pillar[keep], pillars.num_pillars)  # (P, D)
    return mean[pillars.point_pillar]  # (P, D) -> (N, D)


def _check_points(name: str, t: Tensor, n: int, width: int = -1) -> None:
    if t.dim() != 2 or t.shape[0] != n or (width >= 0 and t.shape[1] != width):
        want = f"({n}, {width if width >= 0 else 'C'})"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")


def decorate_bev(xyz: Tensor, features: Tensor, pillars: Pillars) -> Tensor:
    """Decorate points for the BEV PFN (channel layout in the module docstring).

    Args:
        xyz: (N, 3) float point positions (x, y, z) in metres, the coordinates pillarized on the BEV grid.
        features: (N, C) float raw point features.
        pillars: BEV pillars of the N points.

    Returns:
        (N, C + 5) decorated points, dtype of ``features``.
    """
    n = pillars.point_pillar.shape[0]
    _check_points("xyz", xyz, n, 3)
    _check_points("features", features, n)
    xyz = xyz.to(features.dtype)
    centre = pillar_centres(pillars, xyz.dtype)[pillars.point_pillar]  # (P, 3) -> (N, 3)
    to_mean = xyz - _pillar_mean(xyz, pillars)  # (N, 3)
    to_centre = xyz[:, 0:2] - centre[:, 0:2]  # (N, 2)
    return torch.cat([features, to_mean, to_centre], dim=1)  # (N, C + 5)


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
