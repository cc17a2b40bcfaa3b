"""Exact overlaps of boxes: rotated rectangles (BEV), 3D boxes and image boxes.

The rotated-rectangle intersection is the area of the convex polygon left after clipping one
rectangle by the four half-planes of the other (Sutherland-Hodgman). Clipping is continuous in
its inputs, so identical, edge-sharing and nearly touching boxes come out right; the official
KITTI kernel (vertices inside + edge intersections, sorted by angle) fails on exactly those cases
(see docs/evaluation.md). Everything is vectorised over box pairs in torch; pass float64 tensors
for evaluation-grade results (float32 inputs are computed in float32, lower precisions are
upcast to float32).

A BEV rectangle is ``(u, v, l, w, angle)``: centre, length along the heading, width, heading
angle counter-clockwise from +u. In the radar frame that is ``(x, y, l, w, yaw)``; in the KITTI
camera frame it is ``(x, z, l, w, ry)`` (the reflection changes no area, so IoU is unaffected).
"""

from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

__all__ = [
    "bev_corners",
    "bev_intersection_pairwise",
    "bev_intersection",
    "bev_iou",
    "box3d_iou",
    "box3d_iou_pairwise",
    "boxes3d_iou",
    "boxes3d_iou_pairwise",
    "box2d_iou",
]


def _compute_dtype(t: Tensor) -> torch.dtype:
    return torch.float64 if t.dtype == torch.float64 else torch.float32


def bev_corners(boxes: Tensor) -> Tensor:
    """(N, 4, 2) corners, counter-clockwise, of (N, 5) rectangles ``(u, v, l, w, angle)``."""
    half_l, half_w = boxes[:, 2] / 2, boxes[:, 3] / 2
    sign_l = boxes.new_tensor([1.0, -1.0, -1.0, 1.0])
    sign_w = boxes.new_tensor([1.0, 1.0, -1.0, -1.0])
    local_u = half_l[:, None] * sign_l  # (N, 4)
    local_v = half_w[:, None] * sign_w  # (N, 4)
    cos, sin = torch.cos(boxes[:, 4])[:, None], torch.sin(boxes[:, 4])[:, None]
    u = boxes[:, 0:1] + local_u * cos - local_v * sin
    v = boxes[:, 1:2] + local_u * sin + local_v * cos
    return torch.stack([u, v], dim=-1)  # (N, 4, 2)


def _cross(edge: Tensor, rel: Tensor) -> Tensor:
    return edge[..., 0] * rel[..., 1] - edge[..., 1] * rel[..., 0]


def _clip(poly: Tensor, count: Tensor, e0: Tensor, e1: Tensor, width: int) -> Tuple[Tensor, Tensor]:
    """Clip convex polygons by the half-plane left of the directed line e0 -> e1.

    Args:
        poly: (P, K, 2) vertices, counter-clockwise; slots ``>= count`` are padding.
        count: (P,) int64 number of vertices.
        e0, e1: (P, 2) points of the clipping line.
        width: number of vertex slots of the output (a half-plane adds at most one vertex).
    """
    k = poly.shape[1]
    slot = torch.arange(k, device=poly.device)
    valid = slot[None, :] < count[:, None]  # (P, K)
    nxt = (slot[None, :] + 1) % count.clamp(min=1)[:, None]  # (P, K)
    nxt_pt = torch.gather(poly, 1, nxt[..., None].expand(-1, -1, 2))  # (P, K, 2)
    edge = (e1 - e0)[:, None, :]  # (P, 1, 2)
    s_cur = _cross(edge, poly - e0[:, None, :])  # (P, K)
    s_nxt = _cross(edge, nxt_pt - e0[:, None, :])  # (P, K)
    in_cur, in_nxt = s_cur >= 0, s_nxt >= 0
    keep_cur = valid & in_cur
    crossing = valid & (in_cur != in_nxt)
    denom = torch.where(crossing, s_cur - s_nxt, torch.ones_like(s_cur))
    t = (s_cur / denom).clamp(0.0, 1.0)[..., None]  # (P, K, 1)
    cut = poly + t * (nxt_pt - poly)  # (P, K, 2)
    cand = torch.stack([poly, cut], dim=2).reshape(poly.shape[0], 2 * k, 2)  # (P, 2K, 2)
    mask = torch.stack([keep_cur, crossing], dim=2).reshape(poly.shape[0], 2 * k)  # (P, 2K)
    # Compact the emitted vertices to the front, in order; the rest go to a spare slot.
    target = torch.where(mask, mask.cumsum(dim=1) - 1, torch.full_like(slot.repeat(1, 2), width))  # (P, 2K)
    out = cand.new_zeros((poly.shape[0], width + 1, 2))
    out.scatter_(1, target.clamp(max=width)[..., None].expand(-1, -1, 2), cand)
    return out[:, :width], mask.sum(dim=1)


def _polygon_area(poly: Tensor, count: Tensor) -> Tensor:
    """(P,) area of counter-clockwise polygons (P, K, 2) with ``count`` vertices (0 below 3)."""
    k = poly.shape[1]
    slot = torch.arange(k, device=poly.device)
    valid = slot[None, :] < count[:, None]
    nxt = (slot[None, :] + 1) % count.clamp(min=1)[:, None]
    nxt_pt = torch.gather(poly, 1, nxt[..., None].expand(-1, -1, 2))
    term = poly[..., 0] * nxt_pt[..., 1] - nxt_pt[..., 0] * poly[..., 1]  # (P, K)
    area = 0.5 * torch.where(valid, term, torch.zeros_like(term)).sum(dim=1)
    return torch.where(count >= 3, area.clamp(min=0.0), torch.zeros_like(area))


def _clip_intersection(a: Tensor, b: Tensor) -> Tensor:
    """(P,) intersection areas of row-aligned rectangle pairs, by clipping (no prefilter)."""
    if a.shape[0] == 0:
        return a.new_zeros(0)
    poly = bev_corners(a)  # (P, 4, 2)
    count = torch.full((a.shape[0],), 4, dtype=torch.int64, device=a.device)
    clip = bev_corners(b)  # (P, 4, 2)
    for i in range(4):
        poly, count = _clip(poly, count, clip[:, i], clip[:, (i + 1) % 4], width=5 + i)
    return _polygon_area(poly, count)


def _circumradius(boxes: Tensor) -> Tensor:
    return 0.5 * torch.hypot(boxes[..., 2], boxes[..., 3])


def bev_intersection_pairwise(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """(P,) intersection areas of row-aligned rectangle pairs (P, 5) and (P, 5).

    Pairs whose circumscribed circles do not meet are 0 without clipping.
    """
    dtype = _compute_dtype(boxes_a)
    a, b = boxes_a.to(dtype).reshape(-1, 5), boxes_b.to(dtype).reshape(-1, 5)
    out = a.new_zeros(a.shape[0])
    near = torch.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1]) <= _circumradius(a) + _circumradius(b) + 1e-9  # (P,)
    if bool(near.any()):
        out[near] = _clip_intersection(a[near], b[near])
    return out


def bev_intersection(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """(N, M) intersection areas of rectangles (N, 5) and (M, 5).

    Pairs whose circumscribed circles do not meet are 0 without clipping.
    """
    dtype = _compute_dtype(boxes_a)
    a, b = boxes_a.to(dtype).reshape(-1, 5), boxes_b.to(dtype).reshape(-1, 5)
    out = a.new_zeros((a.shape[0], b.shape[0]))
    if out.numel() == 0:
        return out
    dist = torch.cdist(a[:, :2], b[:, :2])  # (N, M)
    ia, ib = torch.nonzero(dist <= _circumradius(a)[:, None] + _circumradius(b)[None, :] + 1e-9, as_tuple=True)
    if ia.numel():
        out[ia, ib] = _clip_intersection(a[ia], b[ib])
    return out


def _ratio(inter: Tensor, union: Tensor) -> Tensor:
    return torch.where(union > 0, inter / union.clamp(min=torch.finfo(union.dtype).tiny), torch.zeros_like(inter))


def _bev_iou_from_intersection(inter: Tensor, bev_a: Tensor, bev_b: Tensor) -> Tensor:
    """BEV IoU from intersections; ``bev_a`` and ``bev_b`` broadcast against ``inter``."""
    area_a = (bev_a[..., 2] * bev_a[..., 3]).to(inter.dtype)
    area_b = (bev_b[..., 2] * bev_b[..., 3]).to(inter.dtype)
    return _ratio(inter, area_a + area_b - inter)


def _iou3d_from_intersection(inter: Tensor, bev_a: Tensor, vertical_a: Tensor, bev_b: Tensor, vertical_b: Tensor) -> Tensor:
    """3D IoU from BEV intersections; the box arguments broadcast against ``inter``."""
    dtype = inter.dtype
    va, vb = vertical_a.to(dtype), vertical_b.to(dtype)
    overlap_h = (torch.minimum(va[..., 1], vb[..., 1]) - torch.maximum(va[..., 0], vb[..., 0])).clamp(min=0)
    inter3d = inter * overlap_h
    vol_a = (bev_a[..., 2] * bev_a[..., 3]).to(dtype) * (va[..., 1] - va[..., 0])
    vol_b = (bev_b[..., 2] * bev_b[..., 3]).to(dtype) * (vb[..., 1] - vb[..., 0])
    return _ratio(inter3d, vol_a + vol_b - inter3d)


def bev_iou(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """(N, M) IoU of rotated rectangles (N, 5) and (M, 5) ``(u, v, l, w, angle)``."""
    return _bev_iou_from_intersection(bev_intersection(boxes_a, boxes_b), boxes_a[:, None], boxes_b[None, :])


def box3d_iou(bev_a: Tensor, vertical_a: Tensor, bev_b: Tensor, vertical_b: Tensor, bev_inter: Tensor = None) -> Tensor:
    """(N, M) 3D IoU of boxes given as a BEV rectangle and a vertical extent.

    Args:
        bev_a: (N, 5) rectangles; vertical_a: (N, 2) ``(low, high)`` extent along the vertical axis.
        bev_b: (M, 5); vertical_b: (M, 2).
        bev_inter: optional precomputed (N, M) :func:`bev_intersection` of the rectangles.
    """
    inter = bev_intersection(bev_a, bev_b) if bev_inter is None else bev_inter
    return _iou3d_from_intersection(inter, bev_a[:, None], vertical_a[:, None], bev_b[None, :], vertical_b[None, :])


def box3d_iou_pairwise(bev_a: Tensor, vertical_a: Tensor, bev_b: Tensor, vertical_b: Tensor) -> Tuple[Tensor, Tensor]:
    """``(bev_iou, iou_3d)``, each (P,), of row-aligned box pairs given as in :func:`box3d_iou`.

    The BEV intersection is computed once and serves both.
    """
    inter = bev_intersection_pairwise(bev_a, bev_b)  # (P,)
    return _bev_iou_from_intersection(inter, bev_a, bev_b), _iou3d_from_intersection(inter, bev_a, vertical_a, bev_b, vertical_b)


def _radar_parts(boxes: Tensor) -> Tuple[Tensor, Tensor]:
    """BEV rectangles (N, 5) and vertical extents (N, 2) of radar-frame boxes (N, 7), z the centre."""
    vertical = torch.stack([boxes[:, 2] - boxes[:, 5] / 2, boxes[:, 2] + boxes[:, 5] / 2], dim=1)
    return boxes[:, [0, 1, 3, 4, 6]], vertical


def boxes3d_iou(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """(N, M) 3D IoU of radar-frame boxes (N, 7), (M, 7) ``(x, y, z, l, w, h, yaw)``, z the centre."""
    return box3d_iou(*_radar_parts(boxes_a), *_radar_parts(boxes_b))


def boxes3d_iou_pairwise(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """(P,) 3D IoU of row-aligned radar-frame box pairs (P, 7) and (P, 7)."""
    return box3d_iou_pairwise(*_radar_parts(boxes_a), *_radar_parts(boxes_b))[1]


def box2d_iou(boxes_a: Tensor, boxes_b: Tensor, criterion: int = -1) -> Tensor:
    """(N, M) overlap of axis-aligned image boxes ``(x1, y1, x2, y2)``, no +1 pixel (KITTI devkit).

    ``criterion`` -1 divides by the union, 0 by the area of ``boxes_a`` (used for DontCare
    regions), 1 by the area of ``boxes_b``.
    """
    dtype = _compute_dtype(boxes_a)
    a, b = boxes_a.to(dtype).reshape(-1, 4), boxes_b.to(dtype).reshape(-1, 4)
    iw = torch.minimum(a[:, None, 2], b[None, :, 2]) - torch.maximum(a[:, None, 0], b[None, :, 0])
    ih = torch.minimum(a[:, None, 3], b[None, :, 3]) - torch.maximum(a[:, None, 1], b[None, :, 1])
    inter = torch.where((iw > 0) & (ih > 0), iw * ih, torch.zeros_like(iw))
    area_a = ((a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]))[:, None]
    area_b = ((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]))[None, :]
    if criterion == -1:
        denom = area_a + area_b - inter
    elif criterion == 0:
        denom = area_a.expand_as(inter)
    elif criterion == 1:
        denom = area_b.expand_as(inter)
    else:
        raise ValueError(f"criterion must be -1, 0 or 1, got {criterion}")
    return torch.where(inter > 0, inter / torch.where(inter > 0, denom, torch.ones_like(denom)), torch.zeros_like(inter))
