"""Tests of mvfan.structures: box geometry and validation, packed points, grids, frames, detections."""

from __future__ import annotations

import math

import pytest
import torch

from mvfan.structures import Batch, Boxes3D, Detections, Frame, GridSpec, PointBatch, wrap_angle

PI = math.pi
FEATURES = ("x", "y", "z", "rcs", "v_r", "v_r_comp", "time")


def signed_area(polygon: torch.Tensor) -> torch.Tensor:
    """(N,) shoelace area of (N, K, 2) polygons; positive when counter-clockwise."""
    x, y = polygon[..., 0], polygon[..., 1]
    return 0.5 * (x * torch.roll(y, -1, dims=-1) - torch.roll(x, -1, dims=-1) * y).sum(dim=-1)


# --------------------------------------------------------------------------- Boxes3D validation


@pytest.mark.parametrize(
    "bad, message",
    [
        (torch.zeros(2, 6) + 1, "shape"),
        (torch.ones(7), "shape"),
        (torch.ones(2, 7, 1), "shape"),
        (torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, float("nan")]]), "finite"),
        (torch.tensor([[float("inf"), 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]]), "finite"),
        (torch.tensor([[0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0]]), "positive"),
        (torch.tensor([[0.0, 0.0, 0.0, 1.0, -1.0, 1.0, 0.0]]), "positive"),
        (torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0]]), "positive"),
    ],
)
def test_boxes_validation(bad, message):
    with pytest.raises(ValueError, match=message):
        Boxes3D(bad)


def test_boxes_empty_with_wrong_width_raises():
    with pytest.raises(ValueError, match="shape"):
        Boxes3D(torch.zeros(0, 5))


def test_boxes_empty_and_conversions():
    assert len(Boxes3D.empty()) == 0
    assert Boxes3D([]).tensor.shape == (0, 7)
    assert Boxes3D(torch.zeros(0, 7, dtype=torch.float64)).tensor.dtype == torch.float64
    ints = Boxes3D(torch.tensor([[1, 2, 3, 4, 5, 6, 0]]))
    assert ints.tensor.is_floating_point()
    assert Boxes3D.cat([]).tensor.shape == (0, 7)
    a = Boxes3D([[0, 0, 0, 1, 1, 1, 0]])
    b = Boxes3D([[1, 1, 1, 2, 2, 2, 1], [2, 2, 2, 3, 3, 3, 2]])
    cat = Boxes3D.cat([a, Boxes3D.empty(), b])
    assert len(cat) == 3 and torch.equal(cat.tensor[1:], b.tensor)
    assert len(b[0]) == 1 and torch.equal(b[1].tensor, b.tensor[1:2])
    assert torch.allclose(b.volume(), torch.tensor([8.0, 27.0]))


def test_boxes_do_not_alias_their_input():
    source = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.5]])
    boxes = Boxes3D(source)
    source[0, 0] = 99.0
    assert boxes.tensor[0, 0] == 0.0


# --------------------------------------------------------------------------- yaw wrapping


@pytest.mark.parametrize(
    "yaw, expected",
    [
        (0.0, 0.0),
        (PI, PI),
        (-PI, PI),  # -pi is outside (-pi, pi]: it becomes +pi
        (3 * PI, PI),
        (-3 * PI, PI),
        (2 * PI + 0.1, 0.1),
        (-PI / 2 - 2 * PI, -PI / 2),
        (1.5 * PI, -0.5 * PI),
        (-1.5 * PI, 0.5 * PI),
        (PI - 1e-6, PI - 1e-6),
        (-PI + 1e-6, -PI + 1e-6),
    ],
)
def test_yaw_wrapping(yaw, expected):
    boxes = Boxes3D(torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, yaw]], dtype=torch.float64))
    assert boxes.yaw.item() == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_wrap_angle_range(dtype):
    angles = torch.linspace(-30.0, 30.0, 200_001, dtype=dtype)
    angles = torch.cat([angles, torch.tensor([k * PI for k in range(-9, 10)], dtype=dtype)])
    wrapped = wrap_angle(angles)
    pi = torch.tensor(PI, dtype=dtype)
    assert bool((wrapped > -pi).all()) and bool((wrapped <= pi).all())
    # same angle: sin and cos agree
    assert torch.allclose(torch.sin(wrapped), torch.sin(angles), atol=1e-4)
    assert torch.allclose(torch.cos(wrapped), torch.cos(angles), atol=1e-4)


# --------------------------------------------------------------------------- corners


def test_corners_of_axis_aligned_box():
    boxes = Boxes3D([[1.0, 2.0, 3.0, 4.0, 2.0, 6.0, 0.0]])
    expected = torch.tensor(
        [
            [3.0, 3.0, 0.0], [-1.0, 3.0, 0.0], [-1.0, 1.0, 0.0], [3.0, 1.0, 0.0],  # bottom
            [3.0, 3.0, 6.0], [-1.0, 3.0, 6.0], [-1.0, 1.0, 6.0], [3.0, 1.0, 6.0],  # top
        ]
    )
    assert torch.allclose(boxes.corners()[0], expected)
    assert torch.allclose(boxes.bev_corners()[0], expected[:4, :2])


def test_corners_of_rotated_boxes_by_hand():
    boxes = Boxes3D([[0.0, 0.0, 0.0, 2.0, 1.0, 1.0, PI / 2], [10.0, -2.0, 1.0, 4.0, 2.0, 2.0, PI / 6]])
    bev = boxes.bev_corners()
    # yaw pi/2: the heading is +y; front-left (1, 0.5) in the box frame -> (-0.5, 1)
    assert torch.allclose(bev[0], torch.tensor([[-0.5, 1.0], [-0.5, -1.0], [0.5, -1.0], [0.5, 1.0]]), atol=1e-6)
    # yaw pi/6: cos = sqrt(3)/2, sin = 1/2, centre (10, -2), half sizes (2, 1)
    c, s = math.sqrt(3) / 2, 0.5
    hand = [
        (10 + 2 * c - 1 * s, -2 + 2 * s + 1 * c),  # front-left  (+2, +1)
        (10 - 2 * c - 1 * s, -2 - 2 * s + 1 * c),  # rear-left   (-2, +1)
        (10 - 2 * c + 1 * s, -2 - 2 * s - 1 * c),  # rear-right  (-2, -1)
        (10 + 2 * c + 1 * s, -2 + 2 * s - 1 * c),  # front-right (+2, -1)
    ]
    assert torch.allclose(bev[1], torch.tensor(hand), atol=1e-5)
    assert torch.allclose(bev[1], torch.tensor(
        [[11.2320508, -0.1339746], [7.7679492, -2.1339746], [8.7679492, -3.8660254], [12.2320508, -1.8660254]]
    ), atol=1e-5)
    corners = boxes.corners()
    assert torch.allclose(corners[1, :4, 2], torch.zeros(4)) and torch.allclose(corners[1, 4:, 2], torch.full((4,), 2.0))


def test_bev_corners_counter_clockwise():
    gen = torch.Generator().manual_seed(0)
    t = torch.rand(100, 7, generator=gen)
    t[:, 3:6] += 0.2
    t[:, 6] = (t[:, 6] - 0.5) * 2 * PI
    boxes = Boxes3D(t)
    area = signed_area(boxes.bev_corners())
    assert bool((area > 0).all())
    assert torch.allclose(area, t[:, 3] * t[:, 4], rtol=1e-5)


def test_corner_centroid_is_centre():
    boxes = Boxes3D([[3.0, -1.0, 0.5, 4.0, 2.0, 1.5, 2.5]])
    assert torch.allclose(boxes.corners().mean(dim=1), boxes.centers, atol=1e-6)


# --------------------------------------------------------------------------- points_in_boxes


def test_points_in_boxes_hand_cases():
    boxes = Boxes3D(
        [
            [0.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.0],  # axis aligned, length along x
            [0.0, 0.0, 0.0, 4.0, 2.0, 2.0, PI / 2],  # length along y
            [0.0, 0.0, 0.0, 4.0, 1.0, 2.0, PI / 4],  # diagonal
        ]
    )
    points = torch.tensor(
        [
            [1.9, 0.9, 0.9],  # inside 0
            [2.1, 0.0, 0.0],  # beyond length of 0
            [0.0, 1.1, 0.0],  # beyond width of 0, inside 1
            [0.0, 0.0, 1.1],  # above all
            [2.0, 0.0, 0.0],  # on the surface of 0
            [0.0, 1.9, 0.0],  # inside 1 only
            [0.9, 0.9, 0.0],  # on the diagonal: inside all three
            [0.9, -0.9, 0.0],  # across the diagonal: inside 0 and 1, outside 2
        ]
    )
    expected = torch.tensor(
        [
            [True, False, False],
            [False, False, False],
            [False, True, False],
            [False, False, False],
            [True, False, False],
            [False, True, False],
            [True, True, True],
            [True, True, False],
        ]
    )
    mask = boxes.points_in_boxes(points)
    assert mask.shape == (8, 3) and mask.dtype == torch.bool
    assert torch.equal(mask, expected)


def test_points_in_boxes_empty_and_translated():
    boxes = Boxes3D([[10.0, 5.0, -1.0, 2.0, 2.0, 2.0, 0.3]])
    assert boxes.points_in_boxes(torch.zeros(0, 3)).shape == (0, 1)
    assert Boxes3D.empty().points_in_boxes(torch.zeros(4, 3)).shape == (4, 0)
    assert boxes.points_in_boxes(torch.tensor([[10.0, 5.0, -1.0], [0.0, 0.0, 0.0]])).tolist() == [[True], [False]]
    moved = boxes.translate([1.0, 2.0, 3.0])
    assert moved.points_in_boxes(torch.tensor([[11.0, 7.0, 2.0]])).tolist() == [[True]]


# --------------------------------------------------------------------------- box transforms


def test_flips_are_involutions():
    gen = torch.Generator().manual_seed(1)
    t = torch.rand(50, 7, generator=gen) * 4
    t[:, 6] = (torch.rand(50, generator=gen) - 0.5) * 2 * PI
    t = torch.cat([t, torch.tensor([[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, PI], [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0]])])
    boxes = Boxes3D(t)
    for flip in (Boxes3D.flip_x, Boxes3D.flip_y):
        twice = flip(flip(boxes))
        assert torch.allclose(twice.tensor[:, :6], boxes.tensor[:, :6])
        # compare yaw as angles (pi and -pi are the same heading)
        assert torch.allclose(torch.cos(twice.yaw - boxes.yaw), torch.ones(len(boxes)), atol=1e-6)
        once = flip(boxes)
        assert bool((once.yaw > -PI).all() and (once.yaw <= PI + 1e-6).all())


def test_flips_mirror_the_corners():
    boxes = Boxes3D([[3.0, -1.0, 0.5, 4.0, 2.0, 1.5, 0.7], [-2.0, 4.0, 0.0, 1.0, 0.5, 1.0, -2.9]])
    for flip, axis in ((Boxes3D.flip_y, 1), (Boxes3D.flip_x, 0)):
        sign = torch.ones(3)
        sign[axis] = -1.0
        mirrored = boxes.corners() * sign
        flipped = flip(boxes).corners()
        for m in range(len(boxes)):
            a = sorted(map(tuple, flipped[m].round(decimals=4).tolist()))
            b = sorted(map(tuple, mirrored[m].round(decimals=4).tolist()))
            assert a == b
    assert torch.allclose(boxes.flip_y().yaw, -boxes.yaw)
    assert torch.allclose(boxes.flip_x().yaw[0], torch.tensor(PI - 0.7))


def test_scale_and_input_unchanged():
    boxes = Boxes3D([[3.0, -1.0, 0.5, 4.0, 2.0, 1.5, 0.7]])
    before = boxes.tensor.clone()
    scaled = boxes.scale(1.05)
    assert torch.allclose(scaled.tensor[:, :6], before[:, :6] * 1.05)
    assert torch.allclose(scaled.yaw, before[:, 6])
    boxes.flip_x(), boxes.flip_y(), boxes.translate([1.0, 1.0, 1.0])
    assert torch.equal(boxes.tensor, before)
    with pytest.raises(ValueError):
        boxes.scale(0.0)


# --------------------------------------------------------------------------- PointBatch


@pytest.mark.parametrize(
    "offsets, message",
    [
        ([1, 3, 5], "start at 0"),
        ([0, 3, 2, 5], "non-decreasing"),
        ([0, 3, 4], "end at 4"),
        ([0, 3, 6], "end at 6"),
        ([], "B\\+1"),
        ([[0, 5]], "B\\+1"),
    ],
)
def test_point_batch_offsets_validation(offsets, message):
    with pytest.raises(ValueError, match=message):
        PointBatch(torch.zeros(5, 7), offsets, FEATURES)


def test_point_batch_names_and_dtype_validation():
    with pytest.raises(ValueError, match="7 point columns but 6"):
        PointBatch(torch.zeros(5, 7), [0, 5], FEATURES[:6])
    with pytest.raises(ValueError, match="duplicate"):
        PointBatch(torch.zeros(5, 4), [0, 5], ("x", "y", "z", "x"))
    with pytest.raises(ValueError, match="x, y, z"):
        PointBatch(torch.zeros(5, 3), [0, 5], ("y", "x", "z"))
    with pytest.raises(ValueError, match="floating"):
        PointBatch(torch.zeros(5, 7, dtype=torch.int64), [0, 5], FEATURES)
    with pytest.raises(ValueError, match="\\(N, C\\)"):
        PointBatch(torch.zeros(5), [0, 5], ("x",))


def test_batch_index_with_empty_frames():
    batch = PointBatch(torch.arange(35.0).reshape(5, 7), [0, 0, 3, 3, 5, 5], FEATURES)
    assert batch.batch_size == 5
    assert batch.num_points_per_frame.tolist() == [0, 3, 0, 2, 0]
    assert batch.batch_index.tolist() == [1, 1, 1, 3, 3]
    assert batch.frame(0).shape == (0, 7) and batch.frame(4).shape == (0, 7)
    assert torch.equal(batch.frame(3), torch.arange(21.0, 35.0).reshape(2, 7))
    with pytest.raises(ValueError):
        batch.frame(5)


def test_from_frames_with_empty_frames():
    frames = [torch.zeros(0, 7), torch.ones(2, 7), torch.zeros(0, 7), torch.full((3, 7), 2.0), torch.zeros(0, 7)]
    batch = PointBatch.from_frames(frames, FEATURES)
    assert batch.offsets.tolist() == [0, 0, 2, 2, 5, 5]
    assert batch.batch_size == 5
    for b, f in enumerate(frames):
        assert torch.equal(batch.frame(b), f)
    none = PointBatch.from_frames([], FEATURES)
    assert none.batch_size == 0 and none.points.shape == (0, 7)


def test_from_frames_rejects_wrong_width():
    # 1x14 + 7x6 values reshape to 2 + 6 = 8 rows of 7, and the counts 1 + 7 also sum to 8:
    # the pack goes through with garbage rows unless each frame's width is checked.
    with pytest.raises(ValueError):
        PointBatch.from_frames([torch.zeros(1, 14), torch.zeros(7, 6)], FEATURES)


def test_select_keeps_per_frame_offsets():
    points = torch.arange(8.0).reshape(8, 1).repeat(1, 3)
    batch = PointBatch(points, [0, 3, 3, 6, 8], ("x", "y", "z"))
    mask = torch.tensor([True, False, True, False, False, False, True, True])
    kept = batch.select(mask)
    assert kept.batch_size == 4
    assert kept.offsets.tolist() == [0, 2, 2, 2, 4]
    assert kept.frame(0)[:, 0].tolist() == [0.0, 2.0]
    assert kept.frame(2).shape == (0, 3)  # frame 2 lost all its points but keeps its place
    assert kept.frame(3)[:, 0].tolist() == [6.0, 7.0]
    assert kept.batch_index.tolist() == [0, 0, 3, 3]
    with pytest.raises(ValueError):
        batch.select(torch.ones(7, dtype=torch.bool))


def test_select_rejects_integer_mask():
    batch = PointBatch(torch.arange(9.0).reshape(3, 3), [0, 3], ("x", "y", "z"))
    with pytest.raises(ValueError):
        batch.select(torch.ones(3, dtype=torch.int64))  # would silently give row 1 three times


def test_point_batch_columns():
    points = torch.arange(14.0).reshape(2, 7)
    batch = PointBatch(points, [0, 2], FEATURES)
    assert torch.equal(batch.column("v_r"), points[:, 4])
    assert torch.equal(batch.columns(["v_r_comp", "rcs"]), points[:, [5, 3]])
    assert torch.equal(batch.xyz, points[:, :3])
    with pytest.raises(KeyError, match="mag"):
        batch.column("mag")


# --------------------------------------------------------------------------- GridSpec


def test_grid_shapes_table_1():
    vod_bev = GridSpec((0.0, -25.6, -3.0), (51.2, 25.6, 2.0), (0.16, 0.16, 5.0))
    assert vod_bev.shape == (320, 320, 1)
    vod_cyl = GridSpec((0.0, 0.0, -3.0), (72.4, PI, 2.0), (72.4, PI / 1280, 0.05), ("rho", "phi", "z"))
    assert vod_cyl.shape == (1, 1280, 100)
    astyx_bev = GridSpec((0.0, -39.68, -3.0), (99.84, 39.68, 1.0), (0.16, 0.16, 4.0))
    assert astyx_bev.shape == (624, 496, 1)
    astyx_cyl = GridSpec((0.0, 0.0, -3.0), (100.6, PI, 1.0), (100.6, PI / 1280, 0.04), ("rho", "phi", "z"))
    assert astyx_cyl.shape == (1, 1280, 100)
    assert vod_bev.num_cells == 320 * 320


@pytest.mark.parametrize(
    "lower, upper, cell, message",
    [
        ((0.0, 0.0, 0.0), (51.2, 1.0, 1.0), (0.15, 1.0, 1.0), "whole number"),
        ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (0.3, 1.0, 1.0), "whole number"),
        ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (2.0, 1.0, 1.0), "whole number"),  # less than one cell
        ((0.0, 0.0, 0.0), (0.0, 1.0, 1.0), (0.1, 1.0, 1.0), "empty"),
        ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (0.0, 1.0, 1.0), "positive"),
        ((0.0, 0.0), (1.0, 1.0), (1.0, 1.0), "3 values"),
    ],
)
def test_grid_refuses_bad_specs(lower, upper, cell, message):
    with pytest.raises(ValueError, match=message):
        GridSpec(lower, upper, cell)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cell_index_at_range_edges(dtype):
    grid = GridSpec((0.0, -25.6, -3.0), (51.2, 25.6, 2.0), (0.16, 0.16, 5.0))
    coords = torch.tensor(
        [
            [0.0, -25.6, -3.0],  # the lower corner: inside, cell (0, 0, 0)
            [51.2, 0.0, 0.0],  # x on the upper edge: outside
            [10.0, 25.6, 0.0],  # y on the upper edge: outside
            [10.0, 0.0, 2.0],  # z on the upper edge: outside
            [51.19, 25.59, 1.99],  # just below the upper corner: inside, last cell
            [-0.01, 0.0, 0.0],  # just below the lower x edge: outside
            [0.17, -25.6 + 0.33, 0.0],  # cell (1, 2, 0)
        ],
        dtype=dtype,
    )
    index, inside = grid.cell_index(coords)
    assert inside.tolist() == [True, False, False, False, True, False, True]
    assert index.dtype == torch.int64
    assert index[0].tolist() == [0, 0, 0]
    assert index[4].tolist() == [319, 319, 0]
    assert index[6].tolist() == [1, 2, 0]
    assert bool((index >= 0).all()) and bool((index < torch.tensor(grid.shape)).all())  # clamped
    flat = grid.flat_index(index[6:7])
    assert flat.tolist() == [(1 * 320 + 2) * 1 + 0]


def test_cell_index_cylinder_phi_edges():
    grid = GridSpec((0.0, 0.0, -3.0), (72.4, PI, 2.0), (72.4, PI / 1280, 0.05), ("rho", "phi", "z"))
    coords = torch.tensor([[10.0, 0.0, -3.0], [10.0, PI, 0.0], [10.0, PI - 1e-4, 1.96], [72.4, 1.0, 0.0]], dtype=torch.float64)
    index, inside = grid.cell_index(coords)
    assert inside.tolist() == [True, False, True, False]
    assert index[2].tolist() == [0, 1279, 99]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cell_index_inside_agrees_with_half_open_range(dtype):
    grid = GridSpec((0.0, -25.6, -3.0), (51.2, 25.6, 2.0), (0.16, 0.16, 5.0))
    upper = torch.tensor(grid.upper, dtype=dtype)
    below = torch.nextafter(upper, torch.zeros(3, dtype=dtype))  # the largest values < upper
    coords = torch.diag_embed(below) + (1 - torch.eye(3, dtype=dtype)) * torch.tensor([10.0, 0.0, 0.0], dtype=dtype)
    _, inside = grid.cell_index(coords)
    assert bool(inside.all())


def test_axis_and_cell_centres():
    grid = GridSpec((0.0, -1.0, -3.0), (2.0, 1.0, 2.0), (0.5, 1.0, 5.0))
    assert grid.axis_centres(0).tolist() == [0.25, 0.75, 1.25, 1.75]
    assert grid.axis_centres(1).tolist() == [-0.5, 0.5]
    centres = grid.cell_centres(torch.tensor([[3, 1, 0]]))
    assert torch.allclose(centres, torch.tensor([[1.75, 0.5, -0.5]]))


# --------------------------------------------------------------------------- Frame and Batch


def _frame(frame_id="a", n=3, m=2):
    return Frame(
        frame_id=frame_id,
        points=torch.zeros(n, 7),
        feature_names=FEATURES,
        boxes=Boxes3D(torch.tensor([[1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]]).repeat(m, 1)),
        class_names=("Car", "rider")[:m] if m <= 2 else ("Car",) * m,
        labels=[0, -1][:m] if m <= 2 else [0] * m,
        classes=("Car", "Pedestrian", "Cyclist"),
        occlusion=[0] * m,
    )


def test_frame_validation():
    frame = _frame()
    assert frame.labels.dtype == torch.int64 and frame.num_points == 3
    with pytest.raises(ValueError, match="class names"):
        frame.replace(class_names=("Car",))
    with pytest.raises(ValueError, match="labels"):
        frame.replace(labels=[0, 3])
    with pytest.raises(ValueError, match="labels"):
        frame.replace(labels=[0])
    with pytest.raises(ValueError, match="columns"):
        frame.replace(points=torch.zeros(3, 6))
    with pytest.raises(ValueError, match="x, y, z"):
        frame.replace(feature_names=("y", "x", "z", "rcs", "v_r", "v_r_comp", "time"))


def test_frame_select_boxes():
    frame = _frame()
    kept = frame.select_boxes(torch.tensor([False, True]))
    assert kept.class_names == ("rider",) and kept.labels.tolist() == [-1] and len(kept.boxes) == 1
    none = frame.select_boxes(torch.tensor([False, False]))
    assert len(none.boxes) == 0 and none.class_names == ()
    assert len(frame.boxes) == 2  # the original is untouched


def test_batch_validation_and_access():
    boxes = Boxes3D(torch.tensor([[1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]]).repeat(3, 1))
    points = PointBatch(torch.zeros(4, 7), [0, 1, 1, 4], FEATURES)
    batch = Batch(("a", "b", "c"), points, boxes, [0, 2, 2, 3], [0, 1, -1], ("Car", "Pedestrian"))
    assert batch.batch_size == 3
    assert len(batch.boxes_of(0)) == 2 and len(batch.boxes_of(1)) == 0 and len(batch.boxes_of(2)) == 1
    assert batch.labels_of(0).tolist() == [0, 1] and batch.labels_of(2).tolist() == [-1]
    with pytest.raises(ValueError, match="frame ids"):
        Batch(("a", "b"), points, boxes, [0, 2, 3], [0, 1, -1], ("Car",))
    with pytest.raises(ValueError, match="box_offsets"):
        Batch(("a", "b", "c"), points, boxes, [0, 3], [0, 1, -1], ("Car",))
    with pytest.raises(ValueError, match="end at"):
        Batch(("a", "b", "c"), points, boxes, [0, 1, 1, 2], [0, 1, -1], ("Car",))
    with pytest.raises(ValueError, match="labels"):
        Batch(("a", "b", "c"), points, boxes, [0, 2, 2, 3], [0, 1], ("Car",))
    moved = batch.to(torch.float64)
    assert moved.points.points.dtype == torch.float64 and moved.boxes.tensor.dtype == torch.float64


# --------------------------------------------------------------------------- Detections


def test_detections_validation():
    boxes = Boxes3D(torch.tensor([[1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]]).repeat(2, 1))
    classes = ("Car", "Pedestrian", "Cyclist")
    det = Detections("a", boxes, [0.9, 0.1], [0, 2], classes)
    assert len(det) == 2 and det.class_names == ("Car", "Cyclist")
    assert det.labels.dtype == torch.int64
    with pytest.raises(ValueError, match="scores"):
        Detections("a", boxes, [0.9], [0, 2], classes)
    with pytest.raises(ValueError, match="finite"):
        Detections("a", boxes, [0.9, float("nan")], [0, 2], classes)
    with pytest.raises(ValueError, match="labels"):
        Detections("a", boxes, [0.9, 0.1], [0, 3], classes)
    with pytest.raises(ValueError, match="labels"):
        Detections("a", boxes, [0.9, 0.1], [0, -1], classes)  # no "other" class among detections
    with pytest.raises(ValueError, match="labels"):
        Detections("a", boxes, [0.9, 0.1], [0], classes)
    empty = Detections.empty("b", classes)
    assert len(empty) == 0 and empty.scores.shape == (0,) and empty.class_names == ()
