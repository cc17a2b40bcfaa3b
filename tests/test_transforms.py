"""Tests of mvfan.data.transforms: the geometry of each augmentation, and inputs left untouched."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mvfan.data.transforms import (
    Compose,
    GlobalScale,
    RandomFlipY,
    RangeCrop,
    ShufflePoints,
    build_eval_transforms,
    build_train_transforms,
    flip_y,
    range_crop,
    scale,
)
from mvfan.structures import Boxes3D, Frame

VOD_FEATURES = ("x", "y", "z", "rcs", "v_r", "v_r_comp", "time")
CLASSES = ("Car", "Pedestrian", "Cyclist")
VOD_RANGE = (0.0, -25.6, -3.0, 51.2, 25.6, 2.0)


def make_frame(num_points: int = 200, seed: int = 0, frame_id: str = "00000") -> Frame:
    """A VoD-like frame: random points, half of them inside three boxes, with distinct feature values."""
    gen = torch.Generator().manual_seed(seed)
    boxes = torch.tensor(
        [
            [10.0, 3.0, -0.5, 4.0, 1.8, 1.5, 0.4],
            [20.0, -6.0, -0.8, 0.8, 0.6, 1.7, -2.0],
            [35.0, 12.0, -0.6, 1.9, 0.7, 1.4, math.pi],
        ]
    )
    n_in = num_points // 2
    which = torch.randint(0, 3, (n_in,), generator=gen)
    local = (torch.rand(n_in, 3, generator=gen) - 0.5) * 0.9 * boxes[which, 3:6]  # strictly inside
    yaw = boxes[which, 6]
    cos, sin = torch.cos(yaw), torch.sin(yaw)
    inside = torch.stack(
        [local[:, 0] * cos - local[:, 1] * sin, local[:, 0] * sin + local[:, 1] * cos, local[:, 2]], dim=1
    ) + boxes[which, 0:3]
    outside = torch.rand(num_points - n_in, 3, generator=gen) * torch.tensor([60.0, 60.0, 7.0]) - torch.tensor([5.0, 30.0, 4.0])
    xyz = torch.cat([inside, outside])
    extra = torch.randn(num_points, 4, generator=gen)  # rcs, v_r, v_r_comp, time
    return Frame(
        frame_id=frame_id,
        points=torch.cat([xyz, extra], dim=1),
        feature_names=VOD_FEATURES,
        boxes=Boxes3D(boxes),
        class_names=("Car", "Pedestrian", "bicycle"),
        labels=torch.tensor([0, 1, -1]),
        classes=CLASSES,
        occlusion=torch.tensor([0, 1, 2]),
    )


def empty_frame() -> Frame:
    return Frame(
        frame_id="empty",
        points=torch.zeros(0, len(VOD_FEATURES)),
        feature_names=VOD_FEATURES,
        boxes=Boxes3D.empty(),
        class_names=(),
        labels=torch.zeros(0, dtype=torch.int64),
        classes=CLASSES,
        occlusion=torch.zeros(0, dtype=torch.int64),
    )


def frames_equal(a: Frame, b: Frame) -> bool:
    return (
        a.frame_id == b.frame_id
        and a.feature_names == b.feature_names
        and a.points.shape == b.points.shape
        and torch.equal(a.points, b.points)
        and torch.equal(a.boxes.tensor, b.boxes.tensor)
        and a.class_names == b.class_names
        and torch.equal(a.labels, b.labels)
        and torch.equal(a.occlusion, b.occlusion)
        and a.classes == b.classes
        and a.has_labels == b.has_labels
    )


ALL_TRANSFORMS = [
    RangeCrop(VOD_RANGE),
    RandomFlipY(prob=1.0),
    GlobalScale(0.95, 1.05),
    GlobalScale(0.5, 0.5),
    ShufflePoints(),
    build_train_transforms(point_range_m=VOD_RANGE),
    build_eval_transforms(point_range_m=VOD_RANGE),
]


# --------------------------------------------------------------------------- inputs untouched


@pytest.mark.parametrize("transform", ALL_TRANSFORMS, ids=lambda t: type(t).__name__)
def test_inputs_unchanged(transform):
    frame = make_frame()
    points, boxes = frame.points.clone(), frame.boxes.tensor.clone()
    labels, occlusion = frame.labels.clone(), frame.occlusion.clone()
    out = transform(frame, np.random.default_rng(3))
    assert isinstance(out, Frame)
    assert torch.equal(frame.points, points)
    assert torch.equal(frame.boxes.tensor, boxes)
    assert torch.equal(frame.labels, labels)
    assert torch.equal(frame.occlusion, occlusion)
    # Every transform here rewrites the points, so the output's points must be new storage.
    # (Unchanged fields, e.g. the boxes of ShufflePoints, may be shared: frames are immutable.)
    out.points.add_(1.0)
    assert torch.equal(frame.points, points)


@pytest.mark.parametrize("transform", ALL_TRANSFORMS, ids=lambda t: type(t).__name__)
def test_empty_frame_passes_through(transform):
    out = transform(empty_frame(), np.random.default_rng(0))
    assert out.num_points == 0 and len(out.boxes) == 0
    assert out.feature_names == VOD_FEATURES


# --------------------------------------------------------------------------- flip


def test_flip_negates_y_and_yaw_only():
    frame = make_frame()
    out = flip_y(frame)
    assert torch.equal(out.points[:, 1], -frame.points[:, 1])
    keep = [0, 2, 3, 4, 5, 6]
    assert torch.equal(out.points[:, keep], frame.points[:, keep])
    assert torch.allclose(out.boxes.tensor[:, 1], -frame.boxes.tensor[:, 1])
    assert torch.allclose(out.boxes.tensor[:, [0, 2, 3, 4, 5]], frame.boxes.tensor[:, [0, 2, 3, 4, 5]])
    # yaw -> -yaw, compared as angles (pi stays pi after wrapping)
    diff = out.boxes.yaw + frame.boxes.yaw
    assert torch.allclose(torch.sin(diff), torch.zeros(3), atol=1e-6)
    assert torch.allclose(torch.cos(diff), torch.ones(3), atol=1e-6)


def test_flip_keeps_velocities_and_other_features():
    frame = make_frame()
    out = flip_y(frame)
    for name in ("rcs", "v_r", "v_r_comp", "time"):
        c = VOD_FEATURES.index(name)
        assert torch.equal(out.points[:, c], frame.points[:, c]), name


def test_flip_twice_is_identity():
    frame = make_frame()
    twice = flip_y(flip_y(frame))
    assert torch.equal(twice.points, frame.points)
    assert torch.allclose(twice.boxes.tensor, frame.boxes.tensor, atol=1e-6)
    assert twice.class_names == frame.class_names and torch.equal(twice.labels, frame.labels)


def test_flip_keeps_points_in_their_boxes():
    frame = make_frame()
    before = frame.boxes.points_in_boxes(frame.points[:, 0:3])
    out = flip_y(frame)
    after = out.boxes.points_in_boxes(out.points[:, 0:3])
    assert before.sum() > 50  # the test frame does put points in boxes
    assert torch.equal(before, after)


def test_flip_corners_are_mirrored():
    frame = make_frame()
    corners = frame.boxes.corners()  # (M, 8, 3)
    flipped = flip_y(frame).boxes.corners()
    mirrored = corners * torch.tensor([1.0, -1.0, 1.0])
    # same corner set (the order changes with the mirror): compare sorted per box
    for m in range(len(frame.boxes)):
        a = sorted(map(tuple, flipped[m].round(decimals=4).tolist()))
        b = sorted(map(tuple, mirrored[m].round(decimals=4).tolist()))
        assert a == b


def test_random_flip_probability():
    frame = make_frame(num_points=10)
    assert torch.equal(RandomFlipY(prob=0.0)(frame, np.random.default_rng(0)).points, frame.points)
    assert torch.equal(RandomFlipY(prob=1.0)(frame, np.random.default_rng(0)).points[:, 1], -frame.points[:, 1])
    rng = np.random.default_rng(1)
    flipped = sum(
        bool(torch.equal(RandomFlipY(0.5)(frame, rng).points[:, 1], -frame.points[:, 1])) for _ in range(400)
    )
    assert 150 < flipped < 250
    with pytest.raises(ValueError):
        RandomFlipY(prob=1.5)


# --------------------------------------------------------------------------- scale


def test_scale_moves_xyz_and_boxes_together():
    frame = make_frame()
    out = scale(frame, 1.04)
    assert torch.allclose(out.points[:, 0:3], frame.points[:, 0:3] * 1.04)
    assert torch.equal(out.points[:, 3:], frame.points[:, 3:])  # rcs and velocities unchanged
    assert torch.allclose(out.boxes.tensor[:, 0:6], frame.boxes.tensor[:, 0:6] * 1.04)
    assert torch.allclose(out.boxes.yaw, frame.boxes.yaw)
    before = frame.boxes.points_in_boxes(frame.points[:, 0:3])
    after = out.boxes.points_in_boxes(out.points[:, 0:3])
    assert torch.equal(before, after)


def test_global_scale_factor_in_range_and_shared():
    frame = make_frame()
    transform = GlobalScale(0.95, 1.05)
    rng = np.random.default_rng(7)
    factors = []
    for _ in range(200):
        out = transform(frame, rng)
        ratio = out.points[:, 0:3] / frame.points[:, 0:3]  # (N, 3), one factor for all
        s = float(ratio[0, 0])
        assert torch.allclose(ratio, torch.full_like(ratio, s), rtol=1e-5)
        assert torch.allclose(out.boxes.tensor[:, 0:6] / frame.boxes.tensor[:, 0:6], torch.full((3, 6), s), rtol=1e-5)
        factors.append(s)
    assert 0.95 - 1e-6 <= min(factors) and max(factors) <= 1.05 + 1e-6
    assert max(factors) - min(factors) > 0.05  # it does vary
    factors_again = [transform.sample_factor(r) for r in [np.random.default_rng(5)] for _ in range(3)]
    assert all(0.95 <= f <= 1.05 for f in factors_again)


def test_global_scale_validation():
    for low, high in [(0.0, 1.0), (1.1, 1.0), (-1.0, 1.0), (float("nan"), 1.0)]:
        with pytest.raises(ValueError):
            GlobalScale(low, high)
    with pytest.raises(ValueError):
        scale(make_frame(), 0.0)


# --------------------------------------------------------------------------- range crop


def test_range_crop_keeps_exactly_the_in_range_points():
    frame = make_frame(num_points=500)
    out = RangeCrop(VOD_RANGE)(frame, np.random.default_rng(0))
    expected = [
        row for row in frame.points.tolist()
        if 0.0 <= row[0] < 51.2 and -25.6 <= row[1] < 25.6 and -3.0 <= row[2] < 2.0
    ]
    assert 0 < len(expected) < frame.num_points  # the test frame has points on both sides
    assert out.points.tolist() == expected  # same rows, same order


def test_range_crop_edges_are_half_open():
    names = ("x", "y", "z", "v_r", "mag")
    pts = torch.tensor(
        [
            [0.0, 0.0, 0.0, 1.0, 1.0],  # on the lower x edge: kept
            [10.0, -5.0, -1.0, 2.0, 2.0],  # on every lower edge: kept
            [10.0, 5.0, 0.0, 3.0, 3.0],  # on the upper y edge: dropped
            [20.0, 0.0, 0.5, 4.0, 4.0],  # on the upper x edge: dropped
            [5.0, 0.0, 1.0, 5.0, 5.0],  # on the upper z edge: dropped
            [-0.001, 0.0, 0.0, 6.0, 6.0],  # just below lower x: dropped
        ]
    )
    frame = Frame("f", pts, names, Boxes3D.empty(), (), torch.zeros(0), ("Car",), torch.zeros(0))
    out = range_crop(frame, (0.0, -5.0, -1.0, 20.0, 5.0, 1.0))
    assert out.points[:, 3].tolist() == [1.0, 2.0]
    assert out.feature_names == names


def test_range_crop_keeps_boxes_by_centre_in_x_y():
    boxes = Boxes3D(
        [
            [10.0, 0.0, -0.5, 4.0, 2.0, 1.5, 0.0],  # inside
            [50.5, 0.0, -0.5, 4.0, 2.0, 1.5, 0.0],  # centre inside, box sticks out: kept whole
            [52.0, 0.0, -0.5, 4.0, 2.0, 1.5, 0.0],  # centre beyond x_max, corners inside: dropped
            [10.0, -26.0, -0.5, 4.0, 2.0, 1.5, 0.0],  # centre beyond y_min: dropped
            [10.0, 5.0, 9.0, 4.0, 2.0, 1.5, 0.0],  # centre above z_max: kept (z is not checked)
            [51.2, 0.0, -0.5, 4.0, 2.0, 1.5, 0.0],  # centre on x_max: dropped (half-open)
        ]
    )
    frame = Frame(
        "f", torch.zeros(0, 7), VOD_FEATURES, boxes, ("Car", "Pedestrian", "Cyclist", "Car", "rider", "Car"),
        [0, 1, 2, 0, -1, 0], CLASSES, [0, 1, 2, 0, 1, 2],
    )
    out = range_crop(frame, VOD_RANGE)
    assert torch.equal(out.boxes.tensor, boxes.tensor[[0, 1, 4]])
    assert out.class_names == ("Car", "Pedestrian", "rider")
    assert out.labels.tolist() == [0, 1, -1]
    assert out.occlusion.tolist() == [0, 1, 1]


def test_range_crop_validation():
    for bad in [(0, 0, 0, 1, 1), (0, 0, 0, 1, 1, 0), (0, 2, 0, 1, 1, 1), (0, 0, 0, float("inf"), 1, 1)]:
        with pytest.raises(ValueError):
            RangeCrop(bad)


# --------------------------------------------------------------------------- shuffle and pipelines


def test_shuffle_is_a_permutation():
    frame = make_frame(num_points=300)
    out = ShufflePoints()(frame, np.random.default_rng(0))
    assert out.points.shape == frame.points.shape
    assert not torch.equal(out.points, frame.points)
    # every row appears exactly once: sort rows lexicographically and compare
    def sort_rows(p):
        return sorted(map(tuple, p.tolist()))
    assert sort_rows(out.points) == sort_rows(frame.points)
    assert torch.equal(out.boxes.tensor, frame.boxes.tensor)


@pytest.mark.parametrize("transform", ALL_TRANSFORMS, ids=lambda t: type(t).__name__)
def test_seeded_rng_is_reproducible(transform):
    frame = make_frame()
    a = transform(frame, np.random.default_rng(42))
    b = transform(frame, np.random.default_rng(42))
    assert frames_equal(a, b)


def test_different_seeds_differ():
    frame = make_frame()
    pipeline = build_train_transforms(point_range_m=VOD_RANGE)
    outs = [pipeline(frame, np.random.default_rng(seed)) for seed in range(6)]
    assert any(not frames_equal(outs[0], o) for o in outs[1:])


def test_train_pipeline_order_crops_after_scaling():
    # A point just inside x_max leaves the range when scaled up: the crop must see the scaled frame.
    names = ("x", "y", "z", "v_r", "mag")
    pts = torch.tensor([[51.0, 0.0, 0.0, 1.0, 1.0], [10.0, 0.0, 0.0, 2.0, 2.0]])
    frame = Frame("f", pts, names, Boxes3D.empty(), (), torch.zeros(0), ("Car",), torch.zeros(0))
    pipeline = build_train_transforms(point_range_m=VOD_RANGE, flip_y_prob=0.0, scale_range=(1.02, 1.02), shuffle_points=False)
    out = pipeline(frame, np.random.default_rng(0))
    assert out.points[:, 3].tolist() == [2.0]
    assert out.points[0, 0].item() == pytest.approx(10.2)
    assert [type(t).__name__ for t in build_train_transforms(point_range_m=VOD_RANGE).transforms] == [
        "RandomFlipY", "GlobalScale", "RangeCrop", "ShufflePoints",
    ]


def test_train_pipeline_output_inside_range_and_consistent():
    frame = make_frame(num_points=400)
    pipeline = build_train_transforms(point_range_m=VOD_RANGE)
    low, high = torch.tensor(VOD_RANGE[:3]), torch.tensor(VOD_RANGE[3:])
    for seed in range(10):
        out = pipeline(frame, np.random.default_rng(seed))
        xyz = out.points[:, 0:3]
        assert bool(((xyz >= low) & (xyz < high)).all())
        assert len(out.class_names) == len(out.boxes) == out.labels.numel()
        # velocities are a multiset of the input's (crop and shuffle only remove and reorder)
        v_in = set(frame.points[:, 4].tolist())
        assert set(out.points[:, 4].tolist()) <= v_in


def test_eval_pipeline_is_deterministic_crop():
    frame = make_frame(num_points=300)
    out = build_eval_transforms(point_range_m=VOD_RANGE)(frame, np.random.default_rng(0))
    assert frames_equal(out, range_crop(frame, VOD_RANGE))


def test_compose_applies_in_order():
    frame = make_frame()
    composed = Compose([RandomFlipY(1.0), GlobalScale(2.0, 2.0)])
    out = composed(frame, np.random.default_rng(0))
    assert torch.allclose(out.points[:, 1], -2.0 * frame.points[:, 1])
    with pytest.raises(ValueError):
        Compose([RandomFlipY(1.0), 3])


def test_transforms_find_columns_by_name():
    # Astyx columns: the velocity column sits at index 3 here, and must still be left alone.
    names = ("x", "y", "z", "v_r", "mag")
    pts = torch.tensor([[10.0, 2.0, 0.5, -3.0, 40.0]])
    frame = Frame("f", pts, names, Boxes3D.empty(), (), torch.zeros(0), ("Car",), torch.zeros(0))
    flipped = flip_y(frame)
    assert flipped.points.tolist() == [[10.0, -2.0, 0.5, -3.0, 40.0]]
    scaled = scale(frame, 1.05)
    assert scaled.points[0, 3:].tolist() == [-3.0, 40.0]


def test_float64_points_keep_dtype():
    frame = make_frame()
    frame64 = frame.replace(points=frame.points.double())
    out = build_train_transforms(point_range_m=VOD_RANGE)(frame64, np.random.default_rng(0))
    assert out.points.dtype == torch.float64
