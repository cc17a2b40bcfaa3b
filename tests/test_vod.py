"""VoD loader: DATASETS.md check values, conversions both ways, file quirks and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import write_split, write_vod_frame
from mvfan.data.kitti_format import (
    camera_box_corners, camera_to_radar_boxes, parse_kitti_labels, parse_vod_calib, radar_to_camera_boxes,
)
from mvfan.datasets.vod.loader import VOD_REFERENCE_CALIB, VodDataset, camera_view_mask, resolve_vod_root
from mvfan.errors import DataFormatError

# DATASETS.md: frame 00549, first three labels, radar frame (x, y, z, l, w, h, yaw)
CHECK_RADAR = np.array([
    [11.4985, -2.9383, 0.3906, 2.0832, 0.7675, 1.2025, -0.0786],
    [6.7380, 4.7129, 0.6671, 2.1465, 0.6453, 1.2560, -3.0807],
    [23.9115, 10.7053, 0.0178, 2.2014, 2.7372, 1.4806, -1.4996],
])
CHECK_CLASSES = ("bicycle", "bicycle", "bicycle_rack")

CALIB_TEXT = (
    "P0: 1495.468642 0.0 961.272442 0.0 0.0 1495.468642 624.89592 0.0 0.0 0.0 1.0 0.0\n"
    "P1: 1495.468642 0.0 961.272442 0.0 0.0 1495.468642 624.89592 0.0 0.0 0.0 1.0 0.0\n"
    "P2: 1495.468642 0.0 961.272442 0.0 0.0 1495.468642 624.89592 0.0 0.0 0.0 1.0 0.0\n"
    "P3: 1495.468642 0.0 961.272442 0.0 0.0 1495.468642 624.89592 0.0 0.0 0.0 1.0 0.0\n"
    "R0_rect: 1.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 1.0\n"
    "Tr_velo_to_cam: -0.013857 -0.9997468 0.01772762 0.05283124 0.10934269 -0.01913807 -0.99381983 0.98100483 "
    "0.99390751 -0.01183297 0.1095802 1.44445002\n"
    "Tr_imu_to_velo: "  # empty, trailing space, no final newline: as in the release
)


def independent_camera_labels(boxes_radar: np.ndarray) -> np.ndarray:
    """Camera (x, y, z, h, w, l, ry) written out with a 4x4 homogeneous matrix, not the library's helpers."""
    tr = np.eye(4)
    tr[:3] = VOD_REFERENCE_CALIB.Tr_velo_to_cam
    rows = []
    for x, y, z, l, w, h, yaw in boxes_radar:
        bottom = tr @ np.array([x, y, z - h / 2, 1.0])
        rows.append([bottom[0], bottom[1], bottom[2], h, w, l, -yaw - math.pi / 2])
    return np.array(rows)


def label_text(classes, cam: np.ndarray, fields: int = 16) -> str:
    lines = []
    for name, (x, y, z, h, w, l, ry) in zip(classes, cam):
        line = f"{name} 0 0 0.0 0.0 0.0 10.0 10.0 {h:.6f} {w:.6f} {l:.6f} {x:.6f} {y:.6f} {z:.6f} {ry:.6f}"
        lines.append(line + (" 1" if fields == 16 else ""))
    return "\n".join(lines) + "\n"


def test_calib_parses_by_key_with_release_quirks():
    calib = parse_vod_calib("calib.txt", CALIB_TEXT)
    np.testing.assert_allclose(calib.Tr_velo_to_cam, VOD_REFERENCE_CALIB.Tr_velo_to_cam)
    np.testing.assert_allclose(calib.P2, VOD_REFERENCE_CALIB.P2)
    # order does not matter: parse by key
    shuffled = "\n".join(reversed(CALIB_TEXT.splitlines()))
    np.testing.assert_allclose(parse_vod_calib("c.txt", shuffled).Tr_velo_to_cam, calib.Tr_velo_to_cam)


def test_check_values_camera_to_radar(tmp_path):
    root = tmp_path / "radar_5frames"
    write_vod_frame(root, "00549", np.zeros((0, 7)), label_text(CHECK_CLASSES, independent_camera_labels(CHECK_RADAR)), calib=CALIB_TEXT)
    write_split(root, "val", ["00549"])
    frame = VodDataset(tmp_path, "val", num_scans=5)[0]
    assert frame.class_names == CHECK_CLASSES
    assert frame.labels.tolist() == [-1, -1, -1]  # carried as other classes
    np.testing.assert_allclose(frame.boxes.tensor.numpy(), CHECK_RADAR, atol=1e-4)


def test_radar_to_camera_is_exact_inverse():
    cam = radar_to_camera_boxes(CHECK_RADAR, VOD_REFERENCE_CALIB)
    np.testing.assert_allclose(np.c_[cam.location, cam.hwl, cam.rotation_y], independent_camera_labels(CHECK_RADAR), atol=1e-9)
    back = camera_to_radar_boxes(cam.location, cam.hwl, cam.rotation_y, VOD_REFERENCE_CALIB)
    np.testing.assert_allclose(back, CHECK_RADAR, atol=1e-9)
    # alpha = wrap(ry - atan2(x, z)) in [-pi, pi)
    expected = (cam.rotation_y - np.arctan2(cam.location[:, 0], cam.location[:, 2]) + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(cam.alpha, expected)
    assert np.all((cam.alpha >= -np.pi) & (cam.alpha < np.pi))
    # rotation_y = -yaw - pi/2 is not wrapped: it spans [-3pi/2, pi/2)
    assert np.all(cam.rotation_y < np.pi / 2) and np.all(cam.rotation_y >= -1.5 * np.pi)


def test_projected_2d_box_is_min_max_of_corners_clipped():
    cam = radar_to_camera_boxes(CHECK_RADAR, VOD_REFERENCE_CALIB)
    corners = camera_box_corners(cam.location, cam.hwl, cam.rotation_y)  # (3, 8, 3)
    # bottom face corners sit at the label's y (bottom centre), the top face h above
    np.testing.assert_allclose(corners[:, :4, 1], cam.location[:, 1:2].repeat(4, 1))
    np.testing.assert_allclose(corners[:, 4:, 1], (cam.location[:, 1] - cam.hwl[:, 0])[:, None].repeat(4, 1))
    p = VOD_REFERENCE_CALIB.P2
    hom = corners.reshape(-1, 3) @ p[:, :3].T + p[:, 3]
    uv = (hom[:, :2] / hom[:, 2:]).reshape(3, 8, 2)
    expected = np.c_[uv.min(1), uv.max(1)]
    expected[:, [0, 2]] = expected[:, [0, 2]].clip(0, 1935)
    expected[:, [1, 3]] = expected[:, [1, 3]].clip(0, 1215)
    np.testing.assert_allclose(cam.bbox, expected)
    # the second bicycle at y = +4.7 m (left) is cut by the image border: x1 clipped to 0
    assert cam.bbox[1, 0] == 0.0


def test_labels_with_15_and_16_fields_and_every_class(tmp_path):
    cam = independent_camera_labels(CHECK_RADAR)
    objs15 = parse_kitti_labels("l.txt", label_text(CHECK_CLASSES, cam, fields=15))
    objs16 = parse_kitti_labels("l.txt", label_text(CHECK_CLASSES, cam, fields=16))
    assert [o.score for o in objs15] == [None] * 3 and [o.score for o in objs16] == [1.0] * 3
    assert [o.type for o in objs16] == list(CHECK_CLASSES)


def test_training_then_testing_lookup_and_empty_points(vod_root):
    train = VodDataset(vod_root, "train")
    assert train.frame_ids == ("00001", "00003")
    f1, f3 = train[0], train[1]
    assert f1.num_points == 40 and f1.class_names == ("Car",) and f1.labels.tolist() == [0]
    assert f3.num_points == 0 and len(f3.boxes) == 0 and f3.has_labels
    test = VodDataset(vod_root, "test")[0]
    assert test.num_points == 5 and not test.has_labels and len(test.boxes) == 0


def test_root_resolution_accepts_both_folder_names(tmp_path, vod_root):
    assert resolve_vod_root(vod_root) == vod_root
    assert resolve_vod_root(vod_root.parent, 1) == vod_root
    (tmp_path / "radar_3_scans" / "ImageSets").mkdir(parents=True)
    assert resolve_vod_root(tmp_path, 3) == tmp_path / "radar_3_scans"
    with pytest.raises(DataFormatError, match="radar_5frames"):
        resolve_vod_root(tmp_path, 5)


def test_camera_view_filter():
    xyz = np.array([[10.0, 0.0, 0.0], [10.0, 30.0, 0.0], [-5.0, 0.0, 0.0], [10.0, 0.0, 20.0]])
    assert camera_view_mask(xyz, VOD_REFERENCE_CALIB).tolist() == [True, False, False, False]


def test_camera_view_filter_in_dataset(vod_root):
    full = VodDataset(vod_root, "train")[0]
    filtered = VodDataset(vod_root, "train", camera_view_filter=True)[0]
    keep = camera_view_mask(full.points[:, :3].numpy().astype(np.float64), VOD_REFERENCE_CALIB)
    assert 0 < filtered.num_points == int(keep.sum()) < full.num_points


def test_point_feature_selection(vod_root):
    frame = VodDataset(vod_root, "train", point_features=("x", "y", "z", "v_r_comp"))[0]
    assert frame.feature_names == ("x", "y", "z", "v_r_comp") and frame.points.shape == (40, 4)
    with pytest.raises(DataFormatError, match="mag"):
        VodDataset(vod_root, "train", point_features=("x", "y", "z", "mag"))[0]


# ---------------------------------------------------------------- bad input


def test_truncated_bin(vod_root):
    path = vod_root / "training" / "velodyne" / "00001.bin"
    path.write_bytes(path.read_bytes()[:-3])
    with pytest.raises(DataFormatError, match=r"00001\.bin.*multiple of 28"):
        VodDataset(vod_root, "train")[0]


def test_non_finite_point(vod_root):
    pts = np.ones((3, 7), dtype="<f4")
    pts[2, 5] = np.nan
    pts.tofile(vod_root / "training" / "velodyne" / "00003.bin")
    with pytest.raises(DataFormatError, match=r"00003\.bin.*'v_r_comp'.*point 2"):
        VodDataset(vod_root, "train")[1]


@pytest.mark.parametrize(
    "line, match",
    [
        ("Car 0 1 0.1 1 2 3 4 1.5 1.8 4.2 1 1.5 15", r"line 1: expected 15 or 16"),
        ("Car 0 1 0.1 1 2 3 4 1.5 1.8 4.2 1 1.5 15 -1.57 1 7", r"line 1: expected 15 or 16"),
        ("Car 0 1 0.1 1 2 3 4 1.5 abc 4.2 1 1.5 15 -1.57", r"line 1, field 'w': expected a number, got 'abc'"),
        ("Car 0 1 0.1 1 2 3 4 1.5 1.8 4.2 1 nan 15 -1.57", r"line 1, field 'y': expected a finite number"),
        ("Car 0 7 0.1 1 2 3 4 1.5 1.8 4.2 1 1.5 15 -1.57", r"line 1, field 'occluded'"),
        ("Car 0 1 0.1 1 2 3 4 0 1.8 4.2 1 1.5 15 -1.57", r"line 1, field 'h': expected a positive size"),
        ("Truck 0 1 0.1 1 2 3 4 1.5 1.8 4.2 1 1.5 15 -1.57", r"line 1, field 'type': unknown class 'Truck'"),
    ],
)
def test_bad_label_lines(vod_root, line, match):
    (vod_root / "training" / "label_2" / "00001.txt").write_text("\n" + line + "\n")
    with pytest.raises(DataFormatError, match=r"00001\.txt, " + match.replace("line 1", "line 2")):
        VodDataset(vod_root, "train")[0]


def test_missing_calib_and_label_files(vod_root):
    (vod_root / "training" / "label_2" / "00003.txt").unlink()
    with pytest.raises(DataFormatError, match=r"train\.txt, line 2: frame '00003': missing label file"):
        VodDataset(vod_root, "train")
    (vod_root / "training" / "calib" / "00001.txt").unlink()
    with pytest.raises(DataFormatError, match=r"line 1: frame '00001': missing calibration file.*2 of 2 frames"):
        VodDataset(vod_root, "train")


def test_split_naming_absent_frame(vod_root):
    write_split(vod_root, "val", ["00001", "12345"])
    with pytest.raises(DataFormatError, match=r"val\.txt, line 2: frame '12345': no point file"):
        VodDataset(vod_root, "val")
    with pytest.raises(DataFormatError, match=r"split 'nope' not found; available: test, train, val"):
        VodDataset(vod_root, "nope")


def test_split_with_duplicate_or_bad_ids(vod_root):
    write_split(vod_root, "dup", ["00001", "00001"])
    with pytest.raises(DataFormatError, match="listed twice"):
        VodDataset(vod_root, "dup")
    (vod_root / "ImageSets" / "bad.txt").write_text("00001\n../etc/passwd\n")
    with pytest.raises(DataFormatError, match=r"bad\.txt, line 2: expected one frame id"):
        VodDataset(vod_root, "bad")


@pytest.mark.parametrize(
    "text, match",
    [
        (CALIB_TEXT.replace("Tr_velo_to_cam", "Tr_other"), "missing calibration entry 'Tr_velo_to_cam'"),
        (CALIB_TEXT.replace("R0_rect: 1.0 0.0", "R0_rect: 1.0"), r"line 5, field 'R0_rect': expected 9 numbers, got 8"),
        (CALIB_TEXT.replace("P2: 1495.468642", "P2: x"), r"line 3, field 'P2': expected a number, got 'x'"),
        ("garbage line\n", r"line 1: expected 'KEY: values'"),
    ],
)
def test_bad_calib(vod_root, text, match):
    (vod_root / "training" / "calib" / "00001.txt").write_text(text)
    with pytest.raises(DataFormatError, match=r"00001\.txt, " + match if "line" in match else match):
        VodDataset(vod_root, "train")[0]


def test_non_utf8_label(vod_root):
    (vod_root / "training" / "label_2" / "00001.txt").write_bytes(b"Car \xff\xfe")
    with pytest.raises(DataFormatError, match="not UTF-8"):
        VodDataset(vod_root, "train")[0]


def test_values_beyond_float32_are_refused(vod_root):
    path = vod_root / "training" / "label_2" / "00001.txt"
    fields = path.read_text().split()
    fields[11] = "1e39"  # camera x
    path.write_text(" ".join(fields) + "\n")
    with pytest.raises(DataFormatError, match=r"00001\.txt: object 1 of the file: y is out of the float32 range"):
        VodDataset(vod_root, "train")[0]


# A standard KITTI DontCare row (the example): truncation, occlusion and alpha unknown, placeholder box.
DONTCARE_ROW = "DontCare -1 -1 -10 97.8 445.1 154.9 513.2 -1 -1 -1 -1000 -1000 -1000 -10"


def test_dontcare_rows_are_read_as_the_official_code_reads_them():
    (obj,) = parse_kitti_labels("l.txt", DONTCARE_ROW + "\n")
    assert (obj.type, obj.f2, obj.occluded, obj.alpha) == ("DontCare", "-1", -1, -10.0)
    assert obj.bbox == (97.8, 445.1, 154.9, 513.2) and (obj.h, obj.w, obj.l) == (-1.0, -1.0, -1.0)
    assert obj.location == (-1000.0, -1000.0, -1000.0) and obj.rotation_y == -10.0 and obj.score is None


@pytest.mark.parametrize("line, match", [
    # Only DontCare rows may carry the placeholders; on every other row they keep today's errors.
    ("Car -1 -1 -10 97.8 445.1 154.9 513.2 -1 -1 -1 -1000 -1000 -1000 -10",
     r"line 1, field 'occluded': expected an occlusion level 0, 1, 2 \(or 3\), got '-1'"),
    ("Car -1 0 -10 97.8 445.1 154.9 513.2 -1 -1 -1 -1000 -1000 -1000 -10", r"line 1, field 'h': expected a positive size"),
    ("dontcare -1 -1 -10 97.8 445.1 154.9 513.2 -1 -1 -1 -1000 -1000 -1000 -10", r"line 1, field 'occluded'"),
    # DontCare rows still need finite numbers and a known occlusion code.
    ("DontCare -1 -1 -10 97.8 nan 154.9 513.2 -1 -1 -1 -1000 -1000 -1000 -10", r"line 1, field 'y1': expected a finite number"),
    ("DontCare -1 5 -10 97.8 445.1 154.9 513.2 -1 -1 -1 -1000 -1000 -1000 -10", r"line 1, field 'occluded'"),
])
def test_placeholders_are_valid_on_dontcare_rows_only(line, match):
    with pytest.raises(DataFormatError, match=match):
        parse_kitti_labels("l.txt", line + "\n")


def test_dontcare_rows_in_vod_labels_are_kept_for_evaluation_only(vod_root):
    label = vod_root / "training" / "label_2" / "00001.txt"
    label.write_text(label.read_text() + DONTCARE_ROW + "\n")
    ds = VodDataset(vod_root, "train")
    assert [o.type for o in ds.load_labels("00001", keep_dontcare=True)] == ["Car", "DontCare"]
    assert [o.type for o in ds.load_labels("00001")] == ["Car"]
    frame = ds[0]  # training sees the objects only
    assert frame.class_names == ("Car",) and len(frame.boxes) == 1
