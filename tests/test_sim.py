"""Radar scene simulator: determinism, exact on-disk layouts, Doppler physics, statistics."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mvfan.data.kitti_format import camera_to_radar_boxes, objects_to_arrays, parse_kitti_labels, parse_vod_calib
from mvfan.datasets.astyx.loader import read_astyx_calibration, read_astyx_objects, read_astyx_points
from mvfan.datasets.vod.loader import VOD_CLASSES, VOD_FEATURES, VOD_REFERENCE_CALIB
from mvfan.errors import MvfanError
from mvfan.sim import SimFrame, simulate_frame, write_dataset
from mvfan.sim.astyx_format import DOPPLER_STEP, fold_doppler, magnitude
from mvfan.sim.measure import measure
from mvfan.sim.profiles import VOD_SENSOR
from mvfan.sim.rays import line_of_sight, segment_hits
from mvfan.sim.sensor import GROUND, Pose, _Scatter
from mvfan.sim.world import WorldBuilder

ASTYX_CLASSES = {"Car", "Truck", "Bus", "Person", "Trailer", "Cyclist", "Towed Object", "Other Vehicle", "Motorcyclist"}


@pytest.fixture(scope="module")
def vod_frames():
    return [simulate_frame("vod", i, seed=0) for i in range(30)]


@pytest.fixture(scope="module")
def astyx_frames():
    return [simulate_frame("astyx", i, seed=0) for i in range(6)]


def assert_same(a: SimFrame, b: SimFrame) -> None:
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.boxes, b.boxes)
    assert a.class_names == b.class_names


# --------------------------------------------------------------------------- determinism and API


def test_frames_depend_only_on_seed_and_index():
    later = simulate_frame("vod", 7, seed=3)
    simulate_frame("vod", 2, seed=3)  # other frames in between change nothing
    assert_same(simulate_frame("vod", 7, seed=3), later)
    other = simulate_frame("vod", 7, seed=4)
    assert other.points.shape != later.points.shape or not np.array_equal(other.points, later.points)


def test_simframe_types(vod_frames, astyx_frames):
    for f in vod_frames[:3] + astyx_frames[:2]:
        assert f.points.dtype == np.float32 and f.points.shape[1] == len(f.feature_names)
        assert f.boxes.dtype == np.float64 and f.boxes.shape == (len(f.class_names), 7)
        assert np.all((f.boxes[:, 6] > -math.pi) & (f.boxes[:, 6] <= math.pi))
        assert np.all(f.boxes[:, 3:6] > 0)
        assert f.occlusion.dtype == np.int64 and set(f.occlusion.tolist()) <= {0, 1, 2}
        assert f.point_source.shape == (len(f.points),)
    assert vod_frames[0].feature_names == VOD_FEATURES and vod_frames[0].frame_id == "00000"
    assert astyx_frames[0].feature_names == ("x", "y", "z", "v_r", "mag") and astyx_frames[0].frame_id == "000000"


def test_bad_arguments_raise_mvfan_errors(tmp_path):
    with pytest.raises(MvfanError, match="astyx"):
        simulate_frame("astyx", 0, seed=0, scans=3)
    with pytest.raises(MvfanError, match="scans"):
        simulate_frame("vod", 0, seed=0, scans=2)
    with pytest.raises(MvfanError, match="format"):
        simulate_frame("kitti", 0, seed=0)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("x")
    with pytest.raises(MvfanError, match="not empty"):
        write_dataset("vod", tmp_path / "full", 1, progress=False)
    write_dataset("vod", tmp_path / "full", 1, progress=False, overwrite=True)
    assert (tmp_path / "full" / "keep.txt").read_text() == "x"


# --------------------------------------------------------------------------- multi-scan


def test_multi_scan_time_column_and_current_scan():
    single = simulate_frame("vod", 5, seed=1, scans=1)
    five = simulate_frame("vod", 5, seed=1, scans=5)
    assert set(np.unique(five.points[:, 6]).tolist()) == {0.0, -1.0, -2.0, -3.0, -4.0}
    assert set(np.unique(simulate_frame("vod", 5, seed=1, scans=3).points[:, 6]).tolist()) == {0.0, -1.0, -2.0}
    # the current scan and the labels do not depend on how many scans are accumulated
    np.testing.assert_array_equal(five.points[five.points[:, 6] == 0], single.points)
    np.testing.assert_array_equal(five.boxes, single.boxes)
    assert len(five.points) > 3 * len(single.points)


# --------------------------------------------------------------------------- Doppler physics


def _pose(speed: float) -> Pose:
    v = np.array([speed, 0.0, 0.0])
    return Pose(np.eye(3), np.array([0.0, 0.0, VOD_SENSOR.height_m]), v, v)


def _exact_sensor():
    return VOD_SENSOR.replace(sigma_range_m=0.0, sigma_azimuth_deg=0.0, sigma_elevation_deg=0.0, sigma_doppler_ms=0.0, sigma_rcs_db=0.0)


def _one_point(pos, vel) -> _Scatter:
    return _Scatter(np.array([pos], float), np.array([vel], float), np.zeros(1), np.ones(1), np.zeros(1, dtype=np.int64))


def test_doppler_signs_and_compensation():
    rng = np.random.default_rng(0)
    sensor = _exact_sensor()
    ahead = (20.0, 0.0, VOD_SENSOR.height_m)
    # an object driving towards a standing ego: negative v_r, equal to v_r_comp
    det = measure(_one_point(ahead, (-5.0, 0.0, 0.0)), _pose(0.0), sensor, rng)
    assert det.v_r[0] == pytest.approx(-5.0) and det.v_r_comp[0] == pytest.approx(-5.0)
    # a static point ahead of an ego driving at 10 m/s: approaching at -10, compensated 0
    det = measure(_one_point(ahead, (0.0, 0.0, 0.0)), _pose(10.0), sensor, rng)
    assert det.v_r[0] == pytest.approx(-10.0) and det.v_r_comp[0] == pytest.approx(0.0, abs=1e-9)
    # a point 90 degrees to the side has no radial velocity from a forward-driving ego
    det = measure(_one_point((0.0, 15.0, VOD_SENSOR.height_m), (0.0, 0.0, 0.0)), _pose(10.0), sensor, rng)
    assert det.v_r[0] == pytest.approx(0.0, abs=1e-9)
    # an object moving with the ego at the same speed: zero relative, +- own speed compensated
    det = measure(_one_point(ahead, (10.0, 0.0, 0.0)), _pose(10.0), sensor, rng)
    assert det.v_r[0] == pytest.approx(0.0, abs=1e-9) and det.v_r_comp[0] == pytest.approx(10.0)


def test_static_world_has_near_zero_compensated_velocity(vod_frames):
    static = []
    for f in vod_frames:
        src = f.point_source
        names = np.asarray(f.class_names + ("",))[np.maximum(src, 0)]
        parked = (src >= 0) & ~f.moving[np.maximum(src, 0)] & np.isin(names, ["Car", "bicycle", "bicycle_rack"])
        static.append(f.points[(src == GROUND) | parked, 5])
    static = np.abs(np.concatenate(static))
    assert static.size > 1000
    assert np.mean(static < 0.5) > 0.99
    assert np.median(static) < 0.1


def test_standing_ego_measures_compensated_velocity_directly(vod_frames):
    standing = [f for f in vod_frames if f.ego_velocity[0] == 0.0]
    driving = [f for f in vod_frames if f.ego_velocity[0] > 2.0]
    assert standing and driving
    for f in standing:
        np.testing.assert_array_equal(f.points[:, 4], f.points[:, 5])
    assert not np.array_equal(driving[0].points[:, 4], driving[0].points[:, 5])


def test_doppler_and_rcs_carry_imperfect_class_information(vod_frames):
    rcs, moving = {"Car": [], "Pedestrian": []}, {"Pedestrian": [], "Car": []}
    for f in vod_frames:
        for i, name in enumerate(f.class_names):
            if name in rcs:
                pts = f.points[f.point_source == i]
                rcs[name].append(pts[:, 3])
                moving[name].append(np.abs(pts[:, 5]) > 0.5)
    car, ped = np.concatenate(rcs["Car"]), np.concatenate(rcs["Pedestrian"])
    assert car.mean() > ped.mean() + 4  # cars reflect more, on average
    assert np.mean(ped > np.median(car)) > 0.05  # ... but the distributions overlap
    ped_moving = np.concatenate(moving["Pedestrian"]).mean()
    assert 0.1 < ped_moving < 0.9  # walking and standing pedestrians


# --------------------------------------------------------------------------- geometry


def test_ray_box_occlusion():
    b = WorldBuilder()
    b.add("facade", 10.0, 0.0, (1.0, 4.0, 3.0))  # a wall across the view, 9.5-10.5 m ahead
    world = b.build()
    origin = np.array([0.0, 0.0, 0.7])
    pts = np.array([[20.0, 0.0, 1.0], [5.0, 0.0, 1.0], [20.0, 8.0, 1.0], [9.5, 0.0, 1.0]])
    src = np.array([-1, -1, -1, 0])  # the last point lies on the wall itself
    assert line_of_sight(world, origin, pts, src, np.random.default_rng(0)).tolist() == [False, True, True, True]
    hit = segment_hits(origin, pts[:1], world.centre, world.size, world.yaw)
    assert hit.tolist() == [True]


def test_rider_boxes_coincide_with_their_two_wheelers(vod_frames):
    seen = 0
    for f in vod_frames:
        names = np.array(f.class_names)
        for box in f.boxes[names == "rider"]:
            carriers = f.boxes[np.isin(names, ["Cyclist", "moped_scooter", "motor", "ride_other", "ride_uncertain"])]
            assert np.min(np.hypot(carriers[:, 0] - box[0], carriers[:, 1] - box[1])) < 1e-3
            seen += 1
    assert seen > 0


# --------------------------------------------------------------------------- statistics


def test_points_per_frame_near_the_real_sensors(vod_frames, astyx_frames):
    vod = np.mean([len(f.points) for f in vod_frames])
    astyx = np.mean([len(f.points) for f in astyx_frames])
    assert 240 <= vod <= 370, vod  # real VoD single scan: 305 (242-352)
    assert 1000 <= astyx <= 3000, astyx  # real Astyx: median 1974
    moving = np.mean(np.abs(np.concatenate([f.points[:, 5] for f in vod_frames])) > 0.5)
    assert 0.08 < moving < 0.25, moving  # real: 15.7%


def test_astyx_doppler_folded_and_quantised_and_mag_on_grid(astyx_frames):
    pts = np.concatenate([f.points for f in astyx_frames]).astype(np.float64)
    steps = pts[:, 3] / float(DOPPLER_STEP)
    assert np.abs(steps - np.round(steps)).max() < 1e-4
    assert steps.min() >= -63 - 1e-6 and steps.max() <= 64 + 1e-6
    assert np.all(pts[:, 4] * 2 == np.round(pts[:, 4] * 2)) and pts[:, 4].min() >= 45 and pts[:, 4].max() <= 102
    assert fold_doppler(np.array([6.0]))[0] == pytest.approx(round(6.0 / 0.0812) * 0.0812 - 128 * 0.0812, abs=1e-5)
    assert magnitude(np.array([-3.0, 0.0]))[0] == 45.0


# --------------------------------------------------------------------------- files


def test_vod_dataset_layout_and_labels(tmp_path):
    out = tmp_path / "vod"
    summary = write_dataset("vod", out, 5, seed=2, progress=False, val_fraction=0.4)
    assert (out / "ImageSets" / "train.txt").read_text() == "00000\n00001\n00002\n"
    assert (out / "ImageSets" / "val.txt").read_text() == "00003\n00004\n"
    assert summary.frames == 5 and summary.mean_points_per_frame > 0 and "moving share" in summary.format()
    for i in range(5):
        frame = simulate_frame("vod", i, seed=2)
        fid = frame.frame_id
        blob = (out / "training" / "velodyne" / f"{fid}.bin").read_bytes()
        assert len(blob) % 28 == 0
        np.testing.assert_array_equal(np.frombuffer(blob, dtype="<f4").reshape(-1, 7), frame.points)
        calib = parse_vod_calib(out / "training" / "calib" / f"{fid}.txt")
        np.testing.assert_allclose(calib.Tr_velo_to_cam, VOD_REFERENCE_CALIB.Tr_velo_to_cam)
        text = (out / "training" / "label_2" / f"{fid}.txt").read_text()
        lines = text.splitlines()
        assert len(lines) == len(frame.class_names)
        for line, name, moving, occ in zip(lines, frame.class_names, frame.moving, frame.occlusion):
            fields = line.split(" ")
            assert len(fields) == 16 and fields[-1] == "1" and fields[0] == name and name in VOD_CLASSES
            assert fields[1] == str(int(moving)) and fields[2] == str(occ)
        objects = parse_kitti_labels(out / "training" / "label_2" / f"{fid}.txt")
        boxes = camera_to_radar_boxes(*objects_to_arrays(objects), VOD_REFERENCE_CALIB)
        diff = boxes - frame.boxes
        diff[:, 6] = (diff[:, 6] + np.pi) % (2 * np.pi) - np.pi
        assert np.abs(diff).max(initial=0) < 1e-9
    assert not list(out.rglob("*.tmp"))


def test_astyx_dataset_layout(tmp_path):
    out = tmp_path / "astyx"
    write_dataset("astyx", out, 2, seed=0, progress=False, val_fraction=0.5)
    assert json.loads((out / "dataset.json").read_text())["frames"] == ["000000", "000001"]
    assert (out / "ImageSets" / "val.txt").read_text() == "000001\n"
    frame = simulate_frame("astyx", 1, seed=0)
    radar = (out / "radar_6455" / "000001.txt").read_text()
    lines = radar.split("\n")
    assert lines[0] == "" and lines[1] == "X Y Z V_r Mag" and all(len(l.split(" ")) == 5 for l in lines[2:-1])
    np.testing.assert_array_equal(read_astyx_points(out / "radar_6455" / "000001.txt"), frame.points)
    truth = json.loads((out / "groundtruth_obj3d" / "000001.json").read_text())
    assert set(truth) == {"header", "frame_flag", "frame_index", "objects"} and truth["frame_index"] == 1
    keys = {"center3d", "classname", "created_by", "dimension3d", "label_certainty", "measured_by", "object_id",
            "occlusion", "orientation_quat", "score"}
    assert truth["objects"] and all(set(o) == keys for o in truth["objects"])
    assert {o["classname"] for o in truth["objects"]} <= ASTYX_CLASSES
    objects = read_astyx_objects(out / "groundtruth_obj3d" / "000001.json")
    boxes = np.array([(*o.center, *o.dims, o.yaw) for o in objects])
    np.testing.assert_allclose(boxes, frame.boxes, atol=1e-12)
    pitch = [abs(o.quaternion[1]) + abs(o.quaternion[2]) for o in objects]
    assert min(pitch) > 0.01  # the sensor tilt is in the quaternions
    calib = read_astyx_calibration(out / "calibration" / "000001.json")
    cam_forward = calib.camera_to_radar[:3, 2]  # camera z axis in the radar frame
    assert cam_forward[0] > 0.99
    sensors = {s["sensor_uid"] for s in json.loads((out / "calibration" / "000001.json").read_text())["sensors"]}
    assert sensors == {"radar_6455", "lidar_vlp16", "camera_front"}
