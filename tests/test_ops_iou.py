"""Exact rotated IoU, 3D IoU, image-box IoU and rotated NMS."""

import math
import random

import numpy as np
import pytest
import torch

from mvfan.ops.iou import bev_intersection, bev_iou, box2d_iou, box3d_iou, boxes3d_iou
from mvfan.ops.nms import rotated_nms
from support.official_rotate_iou import official_bev_iou

D = torch.float64


def t(rows):
    return torch.tensor(rows, dtype=D)


def test_identical_boxes_give_one_at_any_angle():
    angles = np.linspace(-math.pi, math.pi, 73)
    boxes = t([[3.0, -2.0, 4.2, 1.7, a] for a in angles])
    iou = torch.diagonal(bev_iou(boxes, boxes))
    assert torch.allclose(iou, torch.ones_like(iou), atol=1e-12)


def test_official_kernel_fails_on_identical_boxes_we_do_not():
    box = [0.0, 0.0, 4.0, 2.0, 0.3]
    assert official_bev_iou(box, box) < 0.5  # the float32 kernel's known failure
    assert bev_iou(t([box]), t([box])).item() == pytest.approx(1.0, abs=1e-12)


def test_edge_sharing_and_disjoint_boxes():
    boxes = t([[0, 0, 2, 2, 0], [2, 0, 2, 2, 0], [0, 2, 2, 2, 0], [10, 10, 1, 1, 0.4]])
    iou = bev_iou(boxes, boxes)
    assert torch.allclose(iou, torch.eye(4, dtype=D), atol=1e-12)
    # Exactly shared edge, rotated: still zero overlap, identity still one.
    c, s = math.cos(0.7), math.sin(0.7)
    rot = t([[0, 0, 2, 2, 0.7], [2 * c, 2 * s, 2, 2, 0.7]])
    assert torch.allclose(bev_iou(rot, rot), torch.eye(2, dtype=D), atol=1e-12)


def test_nearly_touching_boxes_are_continuous():
    for gap in (1e-3, 1e-6, 1e-9, 0.0, -1e-9, -1e-6, -1e-3):
        a, b = t([[0, 0, 2, 2, 0]]), t([[2 + gap, 0, 2, 2, 0]])
        expected = max(-gap, 0) * 2 / (8 - max(-gap, 0) * 2)
        assert bev_iou(a, b).item() == pytest.approx(expected, abs=1e-12)


def test_square_against_itself_rotated_45_degrees():
    sq, rot = t([[1, 1, 2, 2, 0]]), t([[1, 1, 2, 2, math.pi / 4]])
    inter = 8 * (math.sqrt(2) - 1)  # regular octagon inside a 2 x 2 square
    assert bev_intersection(sq, rot).item() == pytest.approx(inter, abs=1e-12)
    assert bev_iou(sq, rot).item() == pytest.approx(inter / (8 - inter), abs=1e-12)


def test_symmetry_and_matrix_shape():
    rng = np.random.default_rng(0)
    a = t(np.c_[rng.uniform(-3, 3, (40, 2)), rng.uniform(0.5, 4, (40, 2)), rng.uniform(-4, 4, 40)])
    b = t(np.c_[rng.uniform(-3, 3, (25, 2)), rng.uniform(0.5, 4, (25, 2)), rng.uniform(-4, 4, 25)])
    ab, ba = bev_iou(a, b), bev_iou(b, a)
    assert ab.shape == (40, 25)
    assert torch.allclose(ab, ba.T, atol=1e-12)
    assert bool(((ab >= 0) & (ab <= 1)).all())
    assert bev_iou(a[:0], b).shape == (0, 25)


def _grid_area(box_a, box_b, n=1000):
    """Intersection area by counting points of a fine grid (an independent reference)."""
    lim = 6.0
    u = np.linspace(-lim, lim, n)
    uu, vv = np.meshgrid(u, u)
    inside = np.ones_like(uu, dtype=bool)
    for box in (box_a, box_b):
        cx, cy, l, w, ang = box
        du, dv = uu - cx, vv - cy
        lu = du * math.cos(ang) + dv * math.sin(ang)
        lv = -du * math.sin(ang) + dv * math.cos(ang)
        inside &= (np.abs(lu) <= l / 2) & (np.abs(lv) <= w / 2)
    return inside.sum() * (2 * lim / (n - 1)) ** 2


def test_random_pairs_against_a_grid_reference_and_the_official_kernel():
    rng = random.Random(1)
    for _ in range(30):
        a = [rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(1, 4), rng.uniform(0.5, 2), rng.uniform(-3.2, 3.2)]
        b = [rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(1, 4), rng.uniform(0.5, 2), rng.uniform(-3.2, 3.2)]
        ours = bev_intersection(t([a]), t([b])).item()
        assert ours == pytest.approx(_grid_area(a, b), abs=0.03)
        # Generic pairs: the official float32 kernel agrees with the exact value to float32 precision
        # (it rotates corners by -angle, hence the sign).
        flip = lambda box: box[:4] + [-box[4]]  # noqa: E731
        assert bev_iou(t([a]), t([b])).item() == pytest.approx(official_bev_iou(flip(a), flip(b)), abs=2e-5)


def _camera_iou(cam_a, cam_b):
    """3D IoU of KITTI camera boxes (x, y, z, l, h, w, ry), the way the evaluator builds them."""
    def parts(c):
        x, y, z, l, h, w, ry = c
        return t([[x, z, l, w, -ry]]), t([[y - h, y]])
    pa, pb = parts(cam_a), parts(cam_b)
    return box3d_iou(pa[0], pa[1], pb[0], pb[1]).item(), bev_iou(pa[0], pb[0]).item()


SPOT_CHECKS = [  # EVALUATION.md: the camera box against itself moved
    ("x", lambda v: v + 0.1, 0.905814, None),
    ("z", lambda v: v + 0.5, 0.803856, None),
    ("ry", lambda v: v + 0.1, 0.875249, None),
    ("ry", lambda v: v + math.pi / 2, 0.258481, None),
    ("ry", lambda v: v + math.pi, 1.0, None),
    ("y", lambda v: v + 0.3, 0.730014, 1.0),
    ("l", lambda v: v * 1.2, 0.833334, None),
]
NAMES = ("x", "y", "z", "l", "h", "w", "ry")


def _moved(box, name, change):
    out = list(box)
    out[NAMES.index(name)] = change(out[NAMES.index(name)])
    return out


@pytest.mark.parametrize("name,change,iou3d,iou_bev", SPOT_CHECKS)
def test_evaluation_spot_checks(name, change, iou3d, iou_bev):
    # EVALUATION.md prints the box to 4 decimals; its values come from the unrounded box. This box
    # lies within that rounding (every field within 5e-5) and gives all seven values to 1e-6.
    box = (3.990925, 2.3286, 7.1586, 4.99915, 1.922335, 2.053565, -1.53063)
    got3d, got_bev = _camera_iou(box, _moved(box, name, change))
    assert got3d == pytest.approx(iou3d, abs=1e-6)
    if iou_bev is not None:
        assert got_bev == pytest.approx(iou_bev, abs=1e-6)
    # The printed (rounded) box gives them to 1.3e-5; z + 0.5 has the closed form below.
    rounded = (3.9909, 2.3286, 7.1586, 4.9991, 1.9223, 2.0536, -1.5306)
    assert _camera_iou(rounded, _moved(rounded, name, change))[0] == pytest.approx(iou3d, abs=1.3e-5)


def test_translation_closed_form():
    l, w, ry, d = 4.9991, 2.0536, -1.5306, 0.5
    inter = (l - d * abs(math.sin(ry))) * (w - d * abs(math.cos(ry)))
    expected = inter / (2 * l * w - inter)
    box = (3.9909, 2.3286, 7.1586, l, 1.9223, w, ry)
    assert _camera_iou(box, _moved(box, "z", lambda v: v + d))[0] == pytest.approx(expected, abs=1e-12)


def test_radar_3d_iou_vertical_overlap():
    a = t([[0, 0, 0, 4, 2, 2, 0]])
    b = t([[0, 0, 1, 4, 2, 2, 0]])  # half the height overlaps
    assert boxes3d_iou(a, b).item() == pytest.approx(8 / (16 + 16 - 8), abs=1e-12)
    assert boxes3d_iou(a, t([[0, 0, 3, 4, 2, 2, 0]])).item() == 0.0


def test_box2d_iou_matches_the_devkit_formula():
    a = t([[0, 0, 10, 10], [5, 5, 15, 25]])
    b = t([[5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 10, 10]])
    iou = box2d_iou(a, b)
    assert iou[0, 0].item() == pytest.approx(50 / 150)
    assert iou[0, 1].item() == 0.0 and iou[0, 2].item() == pytest.approx(1.0)
    assert iou[1, 0].item() == pytest.approx(50 / (200 + 100 - 50))
    assert box2d_iou(a, b, criterion=0)[1, 0].item() == pytest.approx(50 / 200)
    # Touching boxes: iw = 0 is no overlap.
    assert box2d_iou(t([[0, 0, 1, 1]]), t([[1, 0, 2, 1]])).item() == 0.0


def _nms_reference(boxes, scores, thr, max_out):
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    keep = []
    for i in order:
        if all(bev_iou(t([boxes[i]]), t([boxes[k]])).item() <= thr for k in keep):
            keep.append(i)
        if len(keep) == max_out:
            break
    return keep


def test_rotated_nms_against_a_reference():
    rng = np.random.default_rng(3)
    boxes = np.c_[rng.uniform(0, 8, (60, 2)), rng.uniform(0.5, 3, (60, 2)), rng.uniform(-3, 3, 60)]
    scores = rng.uniform(0, 1, 60)
    scores[5] = scores[9]  # a tie
    for thr, max_out in ((0.01, 500), (0.3, 500), (0.3, 7)):
        got = rotated_nms(torch.tensor(boxes, dtype=torch.float32), torch.tensor(scores, dtype=torch.float32), thr, max_out)
        assert got.tolist() == _nms_reference(boxes.tolist(), scores.astype(np.float32).tolist(), thr, max_out)
    assert rotated_nms(torch.zeros(0, 5), torch.zeros(0), 0.1, 10).numel() == 0
