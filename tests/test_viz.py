"""Tests of mvfan.viz: BEV PNG figures (files, sizes, what gets drawn where, validation, Frame wrapper)."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
import torch

import mvfan.viz.bev as bev
from mvfan.structures import Boxes3D, Detections, Frame
from mvfan.viz import FIGURE_SIZE_IN, GT_COLOURS, PRED_COLOUR, class_colour, render_bev, render_frame

CLASSES = ("Car", "Pedestrian", "Cyclist")
FEATURES = ("x", "y", "z", "rcs", "v_r", "v_r_comp", "time")
RANGE = (0.0, -25.0, -3.0, 50.0, 25.0, 2.0)
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
DPI = 60


def _frame(points: torch.Tensor, boxes, labels, feature_names=FEATURES, frame_id="00042") -> Frame:
    boxes = Boxes3D(torch.as_tensor(boxes, dtype=torch.float32).reshape(-1, 7))
    return Frame(
        frame_id=frame_id,
        points=points,
        feature_names=feature_names,
        boxes=boxes,
        class_names=tuple(CLASSES[c] if c >= 0 else "rider" for c in labels),
        labels=list(labels),
        classes=CLASSES,
        occlusion=[0] * len(labels),
    )


def _render(path: Path, gt=None, gt_labels=None, pred=None, scores=None, **kwargs) -> np.ndarray:
    """Render with no points at DPI and return the (H, W, 4) image."""
    render_bev(path, None, None, gt, gt_labels, pred, scores, None, CLASSES, point_range_m=RANGE, dpi=DPI, **kwargs)
    return mpimg.imread(path)


def _strong(image: np.ndarray, colour: str) -> np.ndarray:
    """(H, W) mask of pixels strongly of one primary colour (line cores, not anti-aliased edges)."""
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    if colour == "green":
        return (g > 0.35) & (r < 0.2) & (b < 0.2)
    if colour == "red":
        return (r > 0.8) & (g < 0.25) & (b < 0.25)  # above coolwarm's darkest red (0.71)
    raise AssertionError(colour)


def _big_car(x: float, y: float) -> list:
    return [[x, y, 0.0, 10.0, 6.0, 1.6, 0.0]]


# --------------------------------------------------------------------------- files


def test_png_written_with_signature_and_figure_size(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.uniform([0, -25, -2], [50, 25, 2], size=(200, 3))
    doppler = rng.normal(0.0, 3.0, size=200)
    path = tmp_path / "nested" / "dir" / "bev.png"
    out = render_bev(
        str(path), xyz, doppler, _big_car(20, 5), [0], [[21.0, 5.0, 0.0, 4.0, 2.0, 1.5, 0.3]], [0.8], [0],
        CLASSES, point_range_m=RANGE, title="a frame", dpi=DPI,
    )
    assert out == path and path.is_file()
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    image = mpimg.imread(path)
    assert image.shape[:2] == (round(FIGURE_SIZE_IN[1] * DPI), round(FIGURE_SIZE_IN[0] * DPI))


def test_dpi_sets_the_pixel_size(tmp_path):
    for dpi in (30, 50):
        render_bev(tmp_path / f"{dpi}.png", None, None, None, None, None, None, None, CLASSES, point_range_m=RANGE, dpi=dpi)
        assert mpimg.imread(tmp_path / f"{dpi}.png").shape[:2] == (FIGURE_SIZE_IN[1] * dpi, FIGURE_SIZE_IN[0] * dpi)


def test_empty_inputs_write_a_png(tmp_path):
    render_bev(tmp_path / "none.png", None, None, None, None, None, None, None, CLASSES, point_range_m=RANGE, dpi=DPI)
    render_bev(
        tmp_path / "zero.png", np.zeros((0, 3)), np.zeros(0), np.zeros((0, 7)), np.zeros(0, dtype=np.int64),
        torch.zeros(0, 7), torch.zeros(0), torch.zeros(0, dtype=torch.int64), CLASSES, point_range_m=RANGE, dpi=DPI,
    )
    frame = _frame(torch.zeros(0, 7), torch.zeros(0, 7), [])
    render_frame(tmp_path / "frame.png", frame, Detections.empty("00042", CLASSES), point_range_m=RANGE, dpi=DPI)
    render_frame(tmp_path / "frame_nodet.png", frame, None, point_range_m=RANGE, dpi=DPI)
    for name in ("none", "zero", "frame", "frame_nodet"):
        assert (tmp_path / f"{name}.png").read_bytes()[:8] == PNG_SIGNATURE


def test_no_pyplot_figure_is_left_open(tmp_path):
    import matplotlib.pyplot as plt

    before = plt.get_fignums()
    _render(tmp_path / "a.png", _big_car(20, 0), [0])
    assert plt.get_fignums() == before


# --------------------------------------------------------------------------- what is drawn where


def test_gt_box_is_drawn_green(tmp_path):
    empty = _strong(_render(tmp_path / "empty.png"), "green").sum()
    with_box = _strong(_render(tmp_path / "box.png", _big_car(25, 0), [0]), "green").sum()
    assert with_box > empty + 200


@pytest.mark.parametrize(
    "x, y, upper, left",
    [(38.0, 14.0, True, True), (38.0, -14.0, True, False), (12.0, 14.0, False, True), (12.0, -14.0, False, False)],
)
def test_gt_box_lands_where_it_should(tmp_path, x, y, upper, left):
    """x (forward) points up the page and +y (left) to the left of the page."""
    mask = _strong(_render(tmp_path / "box.png", _big_car(x, y), [0]), "green")  # (H, W)
    rows, cols = np.nonzero(mask)
    assert rows.size > 200
    height, width = mask.shape
    assert (np.median(rows) < height / 2) == upper
    assert (np.median(cols) < width / 2) == left


def test_heading_line_points_to_the_front(tmp_path):
    """yaw 0 and yaw pi share the outline; only the heading line differs, and it points forward (up) for yaw 0."""
    ahead = _strong(_render(tmp_path / "ahead.png", _big_car(25, 0), [0]), "green")  # (H, W)
    behind = _strong(_render(tmp_path / "behind.png", [[25.0, 0.0, 0.0, 10.0, 6.0, 1.6, np.pi]], [0]), "green")
    only_ahead, only_behind = np.nonzero(ahead & ~behind)[0], np.nonzero(behind & ~ahead)[0]
    assert only_ahead.size > 10 and only_behind.size > 10
    centre_row = np.median(np.nonzero(ahead)[0])
    assert np.median(only_ahead) < centre_row < np.median(only_behind)


def test_other_class_box_is_not_drawn(tmp_path):
    empty = _strong(_render(tmp_path / "empty.png"), "green").sum()
    other = _strong(_render(tmp_path / "other.png", _big_car(25, 0), [-1]), "green").sum()
    assert other == empty


def test_prediction_is_drawn_red_and_respects_the_threshold(tmp_path):
    assert PRED_COLOUR == "red"
    gt, pred = _big_car(25, 8), _big_car(25, -8)
    no_pred = _strong(_render(tmp_path / "gt.png", gt, [0]), "red").sum()
    drawn = _strong(_render(tmp_path / "pred.png", gt, [0], pred, [0.9], score_threshold=0.5), "red").sum()
    below = _strong(_render(tmp_path / "low.png", gt, [0], pred, [0.3], score_threshold=0.5), "red").sum()
    assert drawn > no_pred + 100
    assert below == no_pred


def test_class_colours():
    assert [class_colour(i) for i in range(3)] == list(GT_COLOURS) == ["green", "blue", "gold"]
    extra = [class_colour(i) for i in range(3, 8)]
    assert len(set(extra)) == 5 and not set(extra) & set(GT_COLOURS) and PRED_COLOUR not in extra
    assert class_colour(8) == class_colour(3)
    with pytest.raises(ValueError, match="class_colour"):
        class_colour(-1)


def test_doppler_colour_range_is_symmetric():
    norm = bev._doppler_norm(np.array([0.1, -0.2, 0.3]))
    assert (norm.vmin, norm.vmax) == (-1.0, 1.0)  # never narrower than +-1 m/s
    values = np.concatenate([np.linspace(-4.0, 4.0, 99), [100.0]])
    norm = bev._doppler_norm(values)
    assert norm.vmin == -norm.vmax and norm.vmax == pytest.approx(np.percentile(np.abs(values), 95))
    assert bev._doppler_norm(np.array([np.nan])).vmax == 1.0


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "changes, message",
    [
        (dict(gt_boxes=np.zeros((3, 5))), r"render_bev: gt_boxes must be \(M, 7\), got \(3, 5\)"),
        (dict(points_xyz=np.zeros((4, 2))), r"points_xyz must be \(N, 3\), got \(4, 2\)"),
        (dict(doppler=np.zeros(3)), r"doppler has 3 rows but points_xyz has 4"),
        (dict(doppler=np.zeros((4, 1))), r"doppler must be \(N,\), got \(4, 1\)"),
        (dict(gt_labels=[0, 1]), r"gt_labels has 2 rows but gt_boxes has 1"),
        (dict(gt_labels=[3]), r"gt_labels must lie in \[-1, 3\)"),
        (dict(gt_labels=[0.5]), r"gt_labels must hold integer"),
        (dict(pred_boxes=torch.zeros(2, 6)), r"pred_boxes must be \(K, 7\), got \(2, 6\)"),
        (dict(pred_scores=[0.5, 0.6]), r"pred_scores has 2 rows but pred_boxes has 1"),
        (dict(pred_labels=[-1]), r"pred_labels must lie in \[0, 3\)"),
        (dict(gt_boxes=[[0, 0, 0, 0, 1, 1, 0]]), r"render_bev: gt_boxes: .*positive"),
        (dict(point_range_m=(0, 0, 0, 1, 1)), r"point_range_m must be 6"),
        (dict(point_range_m=(5, -1, 0, 5, 1, 1)), r"empty x or y range"),
        (dict(dpi=0), r"dpi must be a positive integer"),
    ],
)
def test_validation_raises_value_error(tmp_path, changes, message):
    args = dict(
        points_xyz=np.zeros((4, 3)), doppler=np.zeros(4), gt_boxes=_big_car(20, 0), gt_labels=[0],
        pred_boxes=_big_car(20, 0), pred_scores=[0.5], pred_labels=[0],
    )
    options = dict(point_range_m=RANGE, dpi=DPI)
    for key, value in changes.items():
        (options if key in options else args)[key] = value
    with pytest.raises(ValueError, match=message):
        render_bev(tmp_path / "x.png", **args, classes=CLASSES, **options)
    assert not (tmp_path / "x.png").exists()


# --------------------------------------------------------------------------- render_frame and torch inputs


def _spy(monkeypatch) -> list:
    """Record the arguments render_frame passes to render_bev (which still runs)."""
    calls, original = [], bev.render_bev

    def spy(*args, **kwargs):
        calls.append((args, kwargs))
        return original(*args, **kwargs)

    monkeypatch.setattr(bev, "render_bev", spy)
    return calls


def test_render_frame_on_a_hand_built_frame(tmp_path, monkeypatch):
    calls = _spy(monkeypatch)
    points = torch.zeros(5, len(FEATURES))
    points[:, 0] = torch.linspace(5, 40, 5)
    points[:, FEATURES.index("v_r_comp")] = torch.tensor([-3.0, -1.0, 0.0, 1.0, 3.0])
    frame = _frame(points, [_big_car(25, 5)[0], _big_car(10, -5)[0]], [0, -1])
    detections = Detections("00042", Boxes3D(torch.tensor(_big_car(40, -10))), torch.tensor([0.7]), torch.tensor([0]), CLASSES)
    out = render_frame(tmp_path / "f" / "frame.png", frame, detections, point_range_m=RANGE, dpi=DPI)
    assert out.read_bytes()[:8] == PNG_SIGNATURE
    args, kwargs = calls[-1]
    assert torch.equal(args[2], points[:, FEATURES.index("v_r_comp")])
    assert kwargs["title"] == "frame 00042" and kwargs["doppler_label"] == bev.DOPPLER_LABEL
    assert torch.equal(args[5], detections.boxes.tensor) and args[8] == CLASSES

    image = mpimg.imread(out)
    no_boxes = frame.select_boxes(torch.tensor([False, False]))
    empty = mpimg.imread(render_frame(tmp_path / "e.png", no_boxes, None, point_range_m=RANGE, dpi=DPI))
    assert _strong(image, "green").sum() > _strong(empty, "green").sum() + 200
    assert _strong(image, "red").sum() > _strong(empty, "red").sum() + 100


def test_render_frame_doppler_fallback(tmp_path, monkeypatch):
    calls = _spy(monkeypatch)
    names = ("x", "y", "z", "rcs", "v_r")
    frame = _frame(torch.ones(3, 5), [], [], feature_names=names)
    render_frame(tmp_path / "vr.png", frame, None, point_range_m=RANGE, dpi=DPI, title="custom")
    args, kwargs = calls[-1]
    assert torch.equal(args[2], frame.points[:, 4]) and "v_r" in kwargs["doppler_label"]
    assert kwargs["title"] == "custom"
    no_doppler = _frame(torch.ones(3, 4), [], [], feature_names=names[:4])
    render_frame(tmp_path / "none.png", no_doppler, None, point_range_m=RANGE, dpi=DPI)
    assert calls[-1][0][2] is None


def test_render_frame_rejects_detections_of_other_classes(tmp_path):
    frame = _frame(torch.zeros(0, 7), [], [])
    with pytest.raises(ValueError, match="render_frame: frame 00042: detections classes"):
        render_frame(tmp_path / "x.png", frame, Detections.empty("00042", ("Car",)), point_range_m=RANGE, dpi=DPI)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float64])
def test_torch_inputs_of_any_dtype(tmp_path, dtype):
    xyz = torch.rand(50, 3, dtype=torch.float32).mul(torch.tensor([50.0, 50.0, 2.0])).sub(torch.tensor([0.0, 25.0, 1.0]))
    xyz = xyz.to(dtype).requires_grad_(True)
    doppler = torch.randn(50).to(dtype)
    boxes = torch.tensor(_big_car(25, -6), dtype=dtype, requires_grad=True)
    image = _render_torch(tmp_path / "t.png", xyz, doppler, boxes)
    assert _strong(image, "green").sum() > 200 and _strong(image, "red").sum() > 100


def _render_torch(path: Path, xyz, doppler, boxes) -> np.ndarray:
    labels = torch.tensor([0], dtype=torch.int32)
    pred = boxes + torch.tensor([0.0, 12.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=boxes.dtype)  # beside the GT box
    render_bev(path, xyz, doppler, boxes, labels, pred, torch.tensor([0.9]), labels, CLASSES, point_range_m=RANGE, dpi=DPI)
    return mpimg.imread(path)
