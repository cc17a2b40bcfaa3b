"""A line-by-line float32 emulation of the official KITTI rotated-IoU kernel (rotate_iou.py of
kitti-object-eval-python, which the VoD devkit copies), for tests only.

It documents where the official kernel goes wrong (identical and edge-sharing boxes) and lets the
tests tell float32 rounding of the official numbers from real differences. Slow: pure Python.
"""

import math

import numpy as np

f32 = np.float32


def _corners(box):
    angle = f32(box[4])
    a_cos, a_sin = f32(math.cos(angle)), f32(math.sin(angle))
    cx, cy, xd, yd = (f32(v) for v in box[:4])
    xs = [-xd / f32(2), -xd / f32(2), xd / f32(2), xd / f32(2)]
    ys = [-yd / f32(2), yd / f32(2), yd / f32(2), -yd / f32(2)]
    out = []
    for x, y in zip(xs, ys):
        out += [f32(a_cos * x + a_sin * y + cx), f32(-a_sin * x + a_cos * y + cy)]
    return out


def _in_quad(px, py, c):
    ab0, ab1 = c[2] - c[0], c[3] - c[1]
    ad0, ad1 = c[6] - c[0], c[7] - c[1]
    ap0, ap1 = px - c[0], py - c[1]
    abab, abap = ab0 * ab0 + ab1 * ab1, ab0 * ap0 + ab1 * ap1
    adad, adap = ad0 * ad0 + ad1 * ad1, ad0 * ap0 + ad1 * ap1
    return abab >= abap and abap >= 0 and adad >= adap and adap >= 0


def _segment(p1, p2, i, j):
    A, B = p1[2 * i: 2 * i + 2], p1[2 * ((i + 1) % 4): 2 * ((i + 1) % 4) + 2]
    C, D = p2[2 * j: 2 * j + 2], p2[2 * ((j + 1) % 4): 2 * ((j + 1) % 4) + 2]
    BA0, BA1 = B[0] - A[0], B[1] - A[1]
    DA0, CA0, DA1, CA1 = D[0] - A[0], C[0] - A[0], D[1] - A[1], C[1] - A[1]
    acd = DA1 * CA0 > CA1 * DA0
    bcd = (D[1] - B[1]) * (C[0] - B[0]) > (C[1] - B[1]) * (D[0] - B[0])
    if acd != bcd:
        abc = CA1 * BA0 > BA1 * CA0
        abd = DA1 * BA0 > BA1 * DA0
        if abc != abd:
            DC0, DC1 = D[0] - C[0], D[1] - C[1]
            ABBA = A[0] * B[1] - B[0] * A[1]
            CDDC = C[0] * D[1] - D[0] * C[1]
            DH = BA1 * DC0 - BA0 * DC1
            return [f32((ABBA * DC0 - BA0 * CDDC) / DH), f32((ABBA * DC1 - BA1 * CDDC) / DH)]
    return None


def _sort(pts):
    n = len(pts) // 2
    if n == 0:
        return pts
    cx = f32(sum(pts[0::2], f32(0))) / f32(n)
    cy = f32(sum(pts[1::2], f32(0))) / f32(n)
    vs = []
    for i in range(n):
        v0, v1 = pts[2 * i] - cx, pts[2 * i + 1] - cy
        d = f32(math.sqrt(v0 * v0 + v1 * v1))
        v0, v1 = v0 / d, v1 / d
        if v1 < 0:
            v0 = f32(-2) - v0
        vs.append(v0)
    for i in range(1, n):  # the kernel's insertion sort
        if vs[i - 1] > vs[i]:
            temp, tx, ty, j = vs[i], pts[2 * i], pts[2 * i + 1], i
            while j > 0 and vs[j - 1] > temp:
                vs[j] = vs[j - 1]
                pts[2 * j], pts[2 * j + 1] = pts[2 * j - 2], pts[2 * j - 1]
                j -= 1
            vs[j], pts[2 * j], pts[2 * j + 1] = temp, tx, ty
    return pts


def official_intersection(box1, box2):
    c1, c2 = _corners(box1), _corners(box2)
    pts = []
    for i in range(4):
        if _in_quad(c1[2 * i], c1[2 * i + 1], c2):
            pts += c1[2 * i: 2 * i + 2]
        if _in_quad(c2[2 * i], c2[2 * i + 1], c1):
            pts += c2[2 * i: 2 * i + 2]
    for i in range(4):
        for j in range(4):
            p = _segment(c1, c2, i, j)
            if p is not None:
                pts += p
    pts = _sort(pts)
    n = len(pts) // 2
    area = f32(0)
    for i in range(n - 2):
        a, b, c = pts[0:2], pts[2 * i + 2: 2 * i + 4], pts[2 * i + 4: 2 * i + 6]
        area += abs(f32(((a[0] - c[0]) * (b[1] - c[1]) - (a[1] - c[1]) * (b[0] - c[0])) / f32(2)))
    return f32(area)


def official_bev_iou(box1, box2):
    """IoU of (u, v, l, w, angle) rectangles as the official float32 kernel computes it."""
    inter = official_intersection(box1, box2)
    a1, a2 = f32(box1[2]) * f32(box1[3]), f32(box2[2]) * f32(box2[3])
    return float(f32(inter / (a1 + a2 - inter)))


def official_camera_3d_iou(cam1, cam2):
    """Official 3D IoU of camera boxes (x, y, z, l, h, w, ry): float32 BEV area, float64 rest."""
    inter = official_intersection([cam1[0], cam1[2], cam1[3], cam1[5], cam1[6]], [cam2[0], cam2[2], cam2[3], cam2[5], cam2[6]])
    iw = min(cam1[1], cam2[1]) - max(cam1[1] - cam1[4], cam2[1] - cam2[4])
    if iw <= 0:
        return 0.0
    v1, v2 = cam1[3] * cam1[4] * cam1[5], cam2[3] * cam2[4] * cam2[5]
    inc = iw * float(inter)
    return float(f32(inc / (v1 + v2 - inc)))
