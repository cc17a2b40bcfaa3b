"""The RPFA-Net pipeline's Astyx protocol from first principles: each geometry error on hand-made boxes
whose IoU is worked out on paper, its Euler angle, its difficulty rules, and a seeded random case
scored by both protocols."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mvfan.datasets.astyx.detection_files import ScoredAstyxObject, yaw_to_quaternion
from mvfan.datasets.astyx.loader import AstyxCalibration, AstyxObject, quaternion_to_matrix, quaternion_to_yaw
from mvfan.datasets.astyx.protocol import astyx_eval_boxes, evaluate_astyx
from mvfan.datasets.astyx.rpfa import (
    PIPELINE, RpfaGeometry, camera_rotation_y, evaluate_astyx_rpfa, image_boxes, rpfa_eval_boxes, rpfa_flags,
)
from mvfan.eval.boxes import compute_overlaps

K = np.array([[1000.0, 0.0, 960.0], [0.0, 1000.0, 600.0], [0.0, 0.0, 1.0]])
L, W, H = 4.0, 2.0, 1.5  # length, width, height of the hand-made boxes


def camera(pitch_rad: float = 0.0) -> AstyxCalibration:
    """A camera at the radar's origin looking along radar x, its optical axis pitched up by ``pitch_rad``.

    Columns of the camera -> radar rotation: camera x = radar -y, camera y (down) and z (optical axis)
    in the radar's x-z plane.
    """
    s, c = math.sin(pitch_rad), math.cos(pitch_rad)
    t = np.eye(4)
    t[:3, :3] = np.array([[0.0, s, c], [-1.0, 0.0, 0.0], [0.0, -c, s]])
    return AstyxCalibration(camera_to_radar=t, camera_K=K)


def car(x=20.0, y=0.0, z=0.0, yaw=0.0, dims=(L, W, H), occlusion=0, quaternion=None, score=None):
    q = tuple(yaw_to_quaternion(yaw)) if quaternion is None else tuple(quaternion)
    fields = dict(classname="Car", center=(x, y, z), dims=tuple(dims), quaternion=q, yaw=quaternion_to_yaw(q),
                  occlusion=occlusion, label_certainty=None, measured_by={}, object_id=None)
    return AstyxObject(**fields) if score is None else ScoredAstyxObject(**fields, score=score)


def iou(gt, det, geometry=PIPELINE, calib=None):
    calib = calib or camera()
    ov = compute_overlaps([rpfa_eval_boxes([det], calib, geometry=geometry)], [rpfa_eval_boxes([gt], calib, geometry=geometry)])[0]
    return ov["bev"][0, 0], ov["3d"][0, 0]


CORRECT = RpfaGeometry(swap_length_width=False, centre_as_bottom=False, camera_frame=False)
ONLY_SWAP = RpfaGeometry(swap_length_width=True, centre_as_bottom=False, camera_frame=False)
ONLY_CENTRE = RpfaGeometry(swap_length_width=False, centre_as_bottom=True, camera_frame=False)
ONLY_CAMERA = RpfaGeometry(swap_length_width=False, centre_as_bottom=False, camera_frame=True)


def test_swapped_length_and_width():
    """A detection 1 m ahead along the heading: correct IoU (3 x 2) / (8 + 8 - 6) = 0.6; with the swap the
    box is 2 m long along the heading and 4 m across, so the overlap is (1 x 4) / (8 + 8 - 4) = 1/3."""
    gt, det = car(), car(x=21.0)
    assert iou(gt, det, CORRECT) == pytest.approx((0.6, 0.6), abs=1e-12)
    assert iou(gt, det, ONLY_SWAP) == pytest.approx((1 / 3, 1 / 3), abs=1e-12)
    # Sideways by 0.5 m it is the other way round: correct (4 x 1.5) / (16 - 6) = 0.6, swapped (2 x 3.5) / (16 - 7) = 7/9.
    side = car(y=0.5)
    assert iou(gt, side, CORRECT)[0] == pytest.approx(0.6, abs=1e-12)
    assert iou(gt, side, ONLY_SWAP)[0] == pytest.approx(7 / 9, abs=1e-12)
    # The whole pipeline with an untilted camera: the same as the swap alone (equal heights, the heading along x).
    assert iou(gt, det, PIPELINE) == pytest.approx((1 / 3, 1 / 3), abs=1e-12)


def test_centre_taken_for_the_bottom():
    """GT h 1.5 centred at z 0 spans [-0.75, 0.75]; a detection h 1.0 centred at -0.25 spans [-0.75, 0.25]:
    overlap 1.0, IoU (8 x 1) / (12 + 8 - 8) = 2/3. Read as bottoms, the boxes rise by their own h / 2:
    GT [0, 1.5], detection [-0.25, 0.75], overlap 0.75, IoU 6 / (12 + 8 - 6) = 3/7. BEV is unchanged."""
    gt, det = car(), car(z=-0.25, dims=(L, W, 1.0))
    assert iou(gt, det, CORRECT) == pytest.approx((1.0, 2 / 3), abs=1e-12)
    assert iou(gt, det, ONLY_CENTRE) == pytest.approx((1.0, 3 / 7), abs=1e-12)
    # The same in the (untilted) camera frame, where the evaluator reads y as the bottom of [y - h, y].
    assert iou(gt, det, RpfaGeometry(swap_length_width=False, centre_as_bottom=True, camera_frame=True)) == pytest.approx(
        (1.0, 3 / 7), abs=1e-12)


def test_camera_frame_angle_mirrors_headings_to_the_left():
    """rotation_y is the middle Z-Y-X Euler angle, in [-pi/2, pi/2]: a length axis pointing to the
    camera's left (yaw > 0, camera x = -radar y < 0) is mirrored about the optical axis. GT at yaw
    +pi/4 and a detection at -pi/4 on the same centre are then the same box (IoU 1), where correctly
    they cross at 90 degrees: intersection w x w, IoU 4 / (8 + 8 - 4) = 1/3."""
    gt, det = car(yaw=math.pi / 4), car(yaw=-math.pi / 4)
    assert iou(gt, det, CORRECT) == pytest.approx((1 / 3, 1 / 3), abs=1e-12)
    assert iou(gt, det, ONLY_CAMERA) == pytest.approx((1.0, 1.0), abs=1e-12)
    # Headings to the right are kept: yaw -pi/4 against -pi/4 + 0.3 is the same in both.
    right = car(yaw=-math.pi / 4 + 0.3)
    assert iou(det, right, ONLY_CAMERA) == pytest.approx(iou(det, right, CORRECT), abs=1e-12)


def test_camera_frame_tilt():
    """A camera pitched up by 30 degrees; the detection 0.4 m above the GT (radar z), both yaw 0.
    Correctly only the height differs: 3D IoU (1.5 - 0.4) / (1.5 + 0.4). In the camera frame the offset
    is 0.4 cos 30 down camera y and 0.4 sin 30 along the optical axis, and both boxes' length axes
    (radar x) turn into the camera's x-z plane at 30 degrees from the optical axis, so the offset lies
    0.4 sin 30 cos 30 along them and 0.4 sin^2 30 across."""
    theta, dz = math.radians(30.0), 0.4
    calib = camera(theta)
    gt, det = car(), car(z=dz)
    assert iou(gt, det, CORRECT, calib) == pytest.approx((1.0, (H - dz) / (H + dz)), abs=1e-12)
    bev_inter = (L - dz * math.sin(theta) * math.cos(theta)) * (W - dz * math.sin(theta) ** 2)
    inter = bev_inter * (H - dz * math.cos(theta))
    expected = (bev_inter / (2 * L * W - bev_inter), inter / (2 * L * W * H - inter))
    assert iou(gt, det, ONLY_CAMERA, calib) == pytest.approx(expected, abs=1e-12)
    # rotation_y = -(pi/2 - theta), where the length axis's true heading in the camera's x-z plane is -pi/2.
    assert rpfa_eval_boxes([gt], calib).bev[0, 4] == pytest.approx(math.pi / 2 - theta, abs=1e-12)  # -rotation_y


def test_rotation_y_is_the_middle_zyx_euler_angle():
    rng = np.random.default_rng(0)
    for a, b, c in rng.uniform([-math.pi, -1.5, -math.pi], [math.pi, 1.5, math.pi], size=(50, 3)):
        rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
        rx = np.array([[1, 0, 0], [0, math.cos(c), -math.sin(c)], [0, math.sin(c), math.cos(c)]])
        assert camera_rotation_y((rz @ ry @ rx)[None])[0] == pytest.approx(b, abs=1e-12)


def test_quaternion_matrix():
    yaw = 0.7
    m = quaternion_to_matrix(yaw_to_quaternion(yaw))
    np.testing.assert_allclose(m, [[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]], atol=1e-15)
    q = np.array([0.9993202058900889, -0.03211799557862211, -0.017780461400836414, -0.003378705695278961]) * 2.0
    m = quaternion_to_matrix(q)  # not normalised: the matrix is
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-14)
    assert math.atan2(m[1, 0], m[0, 0]) == pytest.approx(quaternion_to_yaw(q), abs=1e-14)


def test_2d_box_comes_from_the_full_quaternion_corners_unclipped():
    half = math.radians(10.0) / 2  # rolled by 10 degrees about the length axis
    rolled = car(x=5.0, y=6.0, quaternion=(math.cos(half), math.sin(half), 0.0, 0.0))
    level = car(x=5.0, y=6.0)
    box_rolled, box_level = image_boxes([rolled], camera())[0], image_boxes([level], camera())[0]
    # Radar y = 6 at x = 5 (camera x = -6 at depth 5) lies far left of the image: x1 is not clipped to 0.
    assert box_level[0] < -100.0
    # The level box's corners: depth x +- 2, height z +- 0.75, lateral -y +- 1 through K, by hand.
    us = [960.0 + 1000.0 * (-(6.0 + sy)) / (5.0 + sx) for sx in (-2, 2) for sy in (-1, 1)]
    vs = [600.0 + 1000.0 * (-sz) / (5.0 + sx) for sx in (-2, 2) for sz in (-0.75, 0.75)]
    np.testing.assert_allclose(box_level, [min(us), min(vs), max(us), max(vs)], atol=1e-9)
    assert box_rolled[3] - box_rolled[1] > box_level[3] - box_level[1]


def test_difficulty_as_openpcdet_clean_data():
    calib = camera()
    # Heights through K: f h / depth. A 1.5 m box at depth 37.5 m is 40 px high (corners at x +- 2 m: a bit more).
    gt_objs = [car(x=20.0, occlusion=0), car(x=80.0, occlusion=0), car(x=20.0, y=5.0, occlusion=1), car(x=20.0, y=-5.0, occlusion=2)]
    gt = rpfa_eval_boxes(gt_objs, calib)
    heights = gt.heights()
    assert heights[1] < 25.0 < 40.0 < heights[0]
    dt = rpfa_eval_boxes([car(x=80.0, score=0.9), car(x=20.0, score=0.8)], calib)
    assert rpfa_flags(gt, dt, "Car", "easy")[0].tolist() == [0, 1, 1, 1]
    assert rpfa_flags(gt, dt, "Car", "moderate")[0].tolist() == [0, 1, 0, 1]
    assert rpfa_flags(gt, dt, "Car", "hard")[0].tolist() == [0, 1, 0, 0]
    assert rpfa_flags(gt, dt, "Car", "hard")[1].tolist() == [1, 0]  # under 25 px: ignored
    # The height limits themselves: ground truth at the limit is ignored, a detection at it is kept.
    from dataclasses import replace
    at = replace(gt, bbox=np.array([[0, 0, 10, 40.0]] * 4), occlusion=np.zeros(4, dtype=np.int64))
    det_at = replace(dt, bbox=np.array([[0, 0, 10, 40.0], [0, 0, 10, 39.99]]))
    assert rpfa_flags(at, det_at, "Car", "easy")[0].tolist() == [1, 1, 1, 1]
    assert rpfa_flags(at, det_at, "Car", "easy")[1].tolist() == [0, 1]


def random_frames(seed: int, n_frames: int = 12, yaw_range=(-math.pi, 0.0)):
    """Seeded Astyx-like frames: level Cars (and a Truck) ahead of the camera, jittered, missed and false detections."""
    rng = np.random.default_rng(seed)
    gt, dt = {}, {}
    for f in range(n_frames):
        objs, dets = [], []
        for i in range(int(rng.integers(3, 8))):
            x, y = rng.uniform(8, 24), rng.uniform(-8, 8)
            yaw = rng.uniform(*yaw_range)
            dims = (rng.uniform(3.8, 4.8), rng.uniform(1.6, 2.0), rng.uniform(1.3, 1.7))
            objs.append(car(x, y, rng.uniform(-0.3, 0.3), yaw, dims, occlusion=int(rng.integers(0, 3))))
            if rng.random() < 0.85:
                jitter = rng.normal(0, [0.25, 0.25, 0.1])
                dets.append(car(x + jitter[0], y + jitter[1], objs[-1].center[2] + jitter[2], yaw + rng.normal(0, 0.05),
                                tuple(d * math.exp(rng.normal(0, 0.05)) for d in dims), score=float(rng.uniform(0.3, 1))))
        objs.append(AstyxObject("Truck", (20.0, 9.0, 0.5), (8.0, 2.5, 3.0), tuple(yaw_to_quaternion(-1.0)), -1.0, 0, None, {}, None))
        for _ in range(int(rng.integers(0, 3))):
            dets.append(car(rng.uniform(8, 24), rng.uniform(-8, 8), 0.0, rng.uniform(-math.pi, 0.0), score=float(rng.uniform(0, 0.6))))
        gt[f"{f:06d}"], dt[f"{f:06d}"] = objs, dets
    return gt, dt


def default_protocol(gt_objs, dt_objs, swap=False, raise_by_half_height=False):
    """The default protocol on radar boxes edited by hand the way the pipeline's errors edit them."""
    def boxes(objs):
        b = np.array([(*o.center, *o.dims, o.yaw) for o in objs], dtype=np.float64).reshape(-1, 7)
        if swap:
            b[:, [3, 4]] = b[:, [4, 3]]
        if raise_by_half_height:
            b[:, 2] += b[:, 5] / 2
        return b
    gt = {f: astyx_eval_boxes([o.classname for o in objs], boxes(objs), occlusion=[o.occlusion for o in objs]) for f, objs in gt_objs.items()}
    dt = {f: astyx_eval_boxes([o.classname for o in objs], boxes(objs), scores=[o.score for o in objs]) for f, objs in dt_objs.items()}
    return evaluate_astyx(gt, dt).metrics


@pytest.mark.parametrize("seed", [0, 1])
def test_random_case_scored_by_both_protocols(seed):
    """With an untilted camera and headings to the camera's right (yaw in [-pi, 0]: no mirroring), the
    camera frame is only a relabelling of the radar axes, so the pipeline equals the default protocol
    on boxes with length and width swapped and raised by h / 2. With the errors off, it equals the
    default protocol itself. The 2D height rules ignore nothing at these distances and sizes."""
    gt_objs, dt_objs = random_frames(seed)
    calib = camera()

    def rpfa(geometry):
        gt = {f: rpfa_eval_boxes(o, calib, geometry=geometry) for f, o in gt_objs.items()}
        dt = {f: rpfa_eval_boxes(o, calib, geometry=geometry) for f, o in dt_objs.items()}
        assert all((b.heights() > 40.0).all() for b in list(gt.values()) + list(dt.values()))
        return evaluate_astyx_rpfa(gt, dt)

    for geometry, swap, raise_ in ((PIPELINE, True, True), (RpfaGeometry(camera_frame=True, swap_length_width=False,
                                                                          centre_as_bottom=False), False, False),
                                   (CORRECT, False, False), (ONLY_SWAP, True, False), (ONLY_CENTRE, False, True)):
        result = rpfa(geometry)
        reference = default_protocol(gt_objs, dt_objs, swap, raise_)
        for level in ("easy", "moderate", "hard"):
            for metric in ("3d", "bev"):
                for recall in ("r11", "r40"):
                    assert result.metrics[level]["Car"][metric][recall] == pytest.approx(
                        reference[level]["Car"][metric][recall], abs=1e-9), (geometry, level, metric, recall)
    pipeline = rpfa(PIPELINE)
    assert pipeline.protocol == "astyx-rpfa" and set(pipeline.metrics["moderate"]) == {"Car", "Car_strict"}
    assert pipeline.metrics["moderate"]["Car_strict"]["3d"]["r40"] < pipeline.metrics["moderate"]["Car"]["3d"]["r40"]
    # The errors change the figures (a test that the editing above is not a no-op).
    assert pipeline.metrics["moderate"]["Car"]["3d"] != default_protocol(gt_objs, dt_objs)["moderate"]["Car"]["3d"]
    assert pipeline.num_valid_gt["moderate"]["Car"] == sum(1 for objs in gt_objs.values() for o in objs
                                                           if o.classname == "Car" and o.occlusion <= 1)
