"""Astyx loader: DATASETS.md check values, all 410 real frames, built-in splits and bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from mvfan.datasets.astyx.loader import (
    AstyxDataset, astyx_split_file, builtin_split_names, quaternion_to_yaw, read_astyx_calibration, read_astyx_points,
)
from mvfan.errors import DataFormatError


def test_quaternion_check_value():
    # DATASETS.md: quaternion (0.70204, -0.03287, 0.00568, 0.71136) -> yaw 1.582937 (given to 5 digits)
    assert quaternion_to_yaw([0.70204, -0.03287, 0.00568, 0.71136]) == pytest.approx(1.582937, abs=5e-6)
    # pure yaw quaternions, and the scalar-first order
    for yaw in (-3.0, -1.0, 0.0, 0.5, 3.1):
        assert quaternion_to_yaw([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]) == pytest.approx(yaw)
    assert quaternion_to_yaw([2.0, 0, 0, 0]) == 0.0  # normalised first


def test_builtin_splits_are_the_standard_ones():
    assert set(builtin_split_names()) >= {"train", "val", "dev_train", "dev_val"}
    ids = {name: Path(str(astyx_split_file("/nonexistent", name))).read_text().split() for name in ("train", "val", "dev_train", "dev_val")}
    assert len(ids["train"]) == 410 and len(ids["val"]) == 136
    assert sorted(ids["train"] + ids["val"]) == [f"{i:06d}" for i in range(546)]
    assert set(ids["dev_train"]) | set(ids["dev_val"]) == set(ids["train"])
    assert not set(ids["dev_train"]) & set(ids["dev_val"])


def test_frame_000000_check_values(astyx_root):
    ds = AstyxDataset(astyx_root, "train")
    frame = ds[ds.frame_ids.index("000000")]
    assert frame.feature_names == ("x", "y", "z", "v_r", "mag")
    assert frame.num_points == 831
    # ego stationary: DATASETS.md says all V_r = 0; the file holds 0 and +-0.0812 (one Doppler step of noise)
    assert float(frame.points[:, 3].abs().max()) == pytest.approx(0.0812, abs=1e-4)
    box = frame.boxes.tensor[0].double().numpy()
    np.testing.assert_allclose(box[:6], [15.28, 4.24, -0.46, 3.66, 1.80, 1.45], atol=1e-5)
    assert box[6] == pytest.approx(1.582937, abs=1e-5)
    assert len(frame.boxes) == 19 and set(frame.class_names) == {"Car"} and frame.labels.tolist() == [0] * 19
    raw = json.loads((astyx_root / "groundtruth_obj3d" / "000000.json").read_text())
    assert frame.occlusion.tolist() == [o["occlusion"] for o in raw["objects"]]


def test_all_410_frames_match_the_files(astyx_root):
    ds = AstyxDataset(astyx_root, "train")
    assert len(ds) == 410
    total_objects = 0
    for i, frame_id in enumerate(ds.frame_ids):
        frame = ds[i]
        lines = (astyx_root / "radar_6455" / f"{frame_id}.txt").read_text().split("\n")
        assert frame.num_points == sum(1 for l in lines[2:] if l.strip())
        objects = json.loads((astyx_root / "groundtruth_obj3d" / f"{frame_id}.json").read_text())["objects"]
        assert len(frame.boxes) == len(objects)
        assert list(frame.class_names) == [o["classname"] for o in objects]
        total_objects += len(objects)
    assert total_objects == 2371


def test_calibration_selected_by_uid(astyx_root, tmp_path):
    calib = read_astyx_calibration(astyx_root / "calibration" / "000000.json")
    # the camera looks forward: a point 20 m ahead projects near the principal point, in front of the camera
    uv, depth = calib.project_radar(np.array([[20.0, 0.0, 0.0]]))
    assert depth[0] > 19 and abs(uv[0, 0] - calib.camera_K[0, 2]) < 200
    data = json.loads((astyx_root / "calibration" / "000000.json").read_text())
    data["sensors"].reverse()
    (tmp_path / "c.json").write_text(json.dumps(data))
    np.testing.assert_allclose(read_astyx_calibration(tmp_path / "c.json").camera_to_radar, calib.camera_to_radar)


def test_measured_by_key_case(astyx_root):
    ds = AstyxDataset(astyx_root, "train")
    cases = set()
    for frame_id in ds.frame_ids[:80]:
        for obj in ds.load_objects(frame_id):
            cases.add(tuple(sorted(obj.measured_by)))
    assert cases == {("camera", "lidar", "radar")}


# ---------------------------------------------------------------- bad input


@pytest.fixture
def small_root(astyx_root, tmp_path) -> Path:
    root = tmp_path / "astyx"
    for folder in ("radar_6455", "groundtruth_obj3d", "calibration"):
        (root / folder).mkdir(parents=True)
        for fid in ("000000", "000002"):
            suffix = ".txt" if folder == "radar_6455" else ".json"
            shutil.copy(astyx_root / folder / f"{fid}{suffix}", root / folder / f"{fid}{suffix}")
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "mini.txt").write_text("000000\n000002\n")
    return root


def test_local_imagesets_take_precedence(small_root):
    assert AstyxDataset(small_root, "mini").frame_ids == ("000000", "000002")
    with pytest.raises(DataFormatError, match=r"train\.txt, line 3: frame '000003': missing .*radar_6455/000003\.txt.*408 of 410"):
        AstyxDataset(small_root, "train")  # the built-in list names frames this root lacks
    with pytest.raises(DataFormatError, match="built-in Astyx splits"):
        AstyxDataset(small_root, "nope")


@pytest.mark.parametrize(
    "text, match",
    [
        ("X Y Z V_r Mag\n1 2 3 4 5\n", r"line 1: expected an empty first line and the header"),
        ("\nX Y Z Mag\n1 2 3 4\n", r"line 1: expected an empty first line"),
        ("\nX Y Z V_r Mag\n1 2 3 4 5\n1 2 3 4\n", r"line 4: expected 5 numbers"),
        ("\nX Y Z V_r Mag\n1 2 3 4 5\n1 2 x 4 5\n", r"line 4, field 'z': expected a number, got 'x'"),
        ("\nX Y Z V_r Mag\n1 2 3 inf 5\n", r"line 3, field 'v_r': expected a finite number"),
        ("", r"line 1: expected an empty first line"),
    ],
)
def test_bad_radar_files(tmp_path, text, match):
    path = tmp_path / "000001.txt"
    path.write_text(text)
    with pytest.raises(DataFormatError, match=r"000001\.txt, " + match):
        read_astyx_points(path)


def test_header_only_radar_file_is_zero_points(tmp_path):
    path = tmp_path / "p.txt"
    path.write_text("\nX Y Z V_r Mag\n")
    assert read_astyx_points(path).shape == (0, 5)


def _edit_object(root: Path, edit) -> None:
    path = root / "groundtruth_obj3d" / "000002.json"
    data = json.loads(path.read_text())
    edit(data["objects"][0])
    path.write_text(json.dumps(data))


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda o: o.pop("center3d"), r"objects\[0\]: missing key 'center3d'"),
        (lambda o: o.update(dimension3d=[1, 2]), r"field 'dimension3d': objects\[0\]: expected a list of 3 numbers"),
        (lambda o: o.update(orientation_quat=[1, 0, "a", 0]), r"field 'orientation_quat'"),
        (lambda o: o.update(orientation_quat=[0, 0, 0, 0]), r"zero quaternion"),
        (lambda o: o.update(occlusion=5), r"field 'occlusion': objects\[0\]: expected occlusion 0, 1 or 2"),
        (lambda o: o.update(classname="Spaceship"), r"unknown class 'Spaceship'"),
        (lambda o: o.update(dimension3d=[4, -1, 1.5]), r"sizes must be positive"),
    ],
)
def test_bad_ground_truth(small_root, edit, match):
    _edit_object(small_root, edit)
    with pytest.raises(DataFormatError, match=r"000002\.json.*" + match):
        AstyxDataset(small_root, "mini")[1]


def test_invalid_json_names_the_line(small_root):
    path = small_root / "groundtruth_obj3d" / "000002.json"
    path.write_text('{\n  "objects": [\n    {,}\n  ]\n}')
    with pytest.raises(DataFormatError, match=r"000002\.json, line 3: invalid JSON"):
        AstyxDataset(small_root, "mini")[1]


def test_calibration_without_camera(small_root):
    path = small_root / "calibration" / "000002.json"
    data = json.loads(path.read_text())
    data["sensors"] = [s for s in data["sensors"] if s["sensor_uid"] != "camera_front"]
    path.write_text(json.dumps(data))
    with pytest.raises(DataFormatError, match=r"000002\.json, field 'sensor_uid': no sensor 'camera_front'"):
        AstyxDataset(small_root, "mini").load_calib("000002")


def test_missing_files(small_root):
    (small_root / "groundtruth_obj3d" / "000002.json").unlink()
    with pytest.raises(DataFormatError, match=r"mini\.txt, line 2: frame '000002': missing .*000002\.json"):
        AstyxDataset(small_root, "mini")


def test_values_beyond_float32_are_refused(tmp_path):
    path = tmp_path / "p.txt"
    path.write_text("\nX Y Z V_r Mag\n1 2 3 0 50\n4 5 6 1e39 50\n")
    with pytest.raises(DataFormatError, match=r"p\.txt, line 4, field 'v_r': value 1e\+39 is out of the float32 range"):
        read_astyx_points(path)
