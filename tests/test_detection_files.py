"""Detection files: VoD/KITTI result files and Astyx JSON, write -> read round trips, malformed
files, and the perturbed-ground-truth detections of the simulator."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from mvfan.data.kitti_format import camera_box_corners, camera_to_radar_boxes, objects_to_arrays, project_boxes_2d
from mvfan.datasets.astyx.detection_files import read_astyx_dir, write_astyx_detection_file, write_astyx_detections, yaw_to_quaternion
from mvfan.datasets.astyx.loader import AstyxDataset, quaternion_to_yaw
from mvfan.datasets.vod.detection_files import read_kitti_dir, write_vod_detection_file, write_vod_detections
from mvfan.datasets.vod.loader import VOD_DETECTION_CLASSES, VOD_IMAGE_SIZE, VOD_REFERENCE_CALIB, VodDataset
from mvfan.errors import DataFormatError, MvfanError
from mvfan.sim import write_dataset
from mvfan.sim.dataset import in_detection_view
from mvfan.sim.detections import write_perturbed_detections
from mvfan.structures import Boxes3D, Detections


def angle_diff(a, b) -> np.ndarray:
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    return np.abs((d + np.pi) % (2 * np.pi) - np.pi)


@pytest.fixture(scope="module")
def sim_vod(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim") / "vod"
    write_dataset("vod", root, 6, seed=0, progress=False)
    return root


@pytest.fixture(scope="module")
def sim_astyx(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim") / "astyx"
    write_dataset("astyx", root, 6, seed=0, progress=False)
    return root


def detections_of(frame, rng) -> Detections:
    """The frame's detection-class ground truth as detections with random scores."""
    keep = frame.labels >= 0
    n = int(keep.sum())
    return Detections(frame.frame_id, frame.boxes[keep], torch.from_numpy(rng.uniform(0.01, 1.0, n)), frame.labels[keep], frame.classes)


# --------------------------------------------------------------------------- VoD round trip


def test_vod_round_trip_recovers_radar_boxes(sim_vod, tmp_path):
    rng = np.random.default_rng(0)
    frames = [f for split in ("train", "val") for f in VodDataset(sim_vod, split)]
    dets = [detections_of(f, rng) for f in frames] + [Detections.empty("99999", VOD_DETECTION_CLASSES)]
    assert sum(len(d) for d in dets) >= 10
    ds = VodDataset(sim_vod, "train")
    paths = write_vod_detections(tmp_path / "det", dets, lambda i: VOD_REFERENCE_CALIB if i == "99999" else ds.load_calib(i))
    assert [p.name for p in paths] == [f"{d.frame_id}.txt" for d in dets]
    read = read_kitti_dir(tmp_path / "det", require_score=True)
    assert list(read) == sorted(d.frame_id for d in dets)
    for det in dets:
        objects = read[det.frame_id]
        assert len(objects) == len(det)
        if not objects:
            continue
        assert [o.type for o in objects] == list(det.class_names)
        assert all(o.f2 == "-1" and o.occluded == -1 for o in objects)
        np.testing.assert_allclose([o.score for o in objects], det.scores.double().numpy(), atol=1e-6)
        radar = camera_to_radar_boxes(*objects_to_arrays(objects), VOD_REFERENCE_CALIB)
        truth = det.boxes.tensor.double().numpy()
        np.testing.assert_allclose(radar[:, :6], truth[:, :6], atol=1e-4)
        assert angle_diff(radar[:, 6], truth[:, 6]).max() < 1e-4


def test_vod_2d_boxes_are_projected_and_clipped(tmp_path):
    # one box in view, one straddling the left image edge, one far to the side (outside the image)
    boxes = Boxes3D([[15.0, 0.0, 0.0, 4.0, 1.8, 1.5, 0.0], [6.0, 5.0, 0.0, 4.0, 1.8, 1.5, 0.5], [3.0, -20.0, 0.0, 4.0, 1.8, 1.5, 1.0]])
    det = Detections("00001", boxes, torch.tensor([0.9, 0.5, 0.1]), torch.tensor([0, 0, 0]), VOD_DETECTION_CLASSES)
    write_vod_detection_file(tmp_path / "00001.txt", det, VOD_REFERENCE_CALIB)
    objects = read_kitti_dir(tmp_path)["00001"]
    bbox = np.array([o.bbox for o in objects])
    width, height = VOD_IMAGE_SIZE
    assert (bbox[:, [0, 2]] >= 0).all() and (bbox[:, [0, 2]] <= width - 1).all()
    assert (bbox[:, [1, 3]] >= 0).all() and (bbox[:, [1, 3]] <= height - 1).all()
    assert (bbox[:, 2] >= bbox[:, 0]).all() and (bbox[:, 3] >= bbox[:, 1]).all()
    location, hwl, ry = objects_to_arrays(objects)
    expected = project_boxes_2d(camera_box_corners(location, hwl, ry), VOD_REFERENCE_CALIB)
    np.testing.assert_allclose(bbox, expected, atol=0.01)
    assert bbox[0, 3] - bbox[0, 1] > 40  # a real box, not a dummy the devkit would ignore
    assert bbox[1, 0] == 0.0 and bbox[1, 2] > 0  # straddles the left edge: clipped
    alpha = np.array([o.alpha for o in objects])
    assert angle_diff(alpha, ry - np.arctan2(location[:, 0], location[:, 2])).max() < 1e-5


def test_empty_detections_write_empty_files(tmp_path):
    (tmp_path / "vod").mkdir()
    write_vod_detection_file(tmp_path / "vod" / "00003.txt", Detections.empty("00003", VOD_DETECTION_CLASSES), VOD_REFERENCE_CALIB)
    assert (tmp_path / "vod" / "00003.txt").read_bytes() == b""
    assert read_kitti_dir(tmp_path / "vod", require_score=True) == {"00003": []}
    paths = write_astyx_detections(tmp_path / "astyx", [Detections.empty("000003", ("Car",))])
    assert json.loads(paths[0].read_text()) == {"objects": []}
    assert read_astyx_dir(tmp_path / "astyx") == {"000003": []}


# --------------------------------------------------------------------------- Astyx round trip


def test_astyx_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(1)
    n = 40
    yaw = np.concatenate([[math.pi, -math.pi + 1e-12, 0.0, math.pi / 2, -math.pi / 2], rng.uniform(-math.pi, math.pi, n - 5)])
    boxes = np.column_stack([rng.uniform(0, 90, n), rng.uniform(-30, 30, n), rng.uniform(-3, 3, n), rng.uniform(0.5, 12, (n, 3)), yaw])
    det = Detections("000042", Boxes3D(torch.from_numpy(boxes)), torch.from_numpy(rng.uniform(0, 1, n)), torch.zeros(n, dtype=torch.int64), ("Car",))
    write_astyx_detection_file(tmp_path / "000042.json", det)
    objects = read_astyx_dir(tmp_path, require_score=True)["000042"]
    truth = det.boxes.tensor.numpy()
    assert np.array_equal(np.array([o.center for o in objects]), truth[:, :3])
    assert np.array_equal(np.array([o.dims for o in objects]), truth[:, 3:6])
    assert angle_diff([o.yaw for o in objects], truth[:, 6]).max() < 1e-9
    assert [o.score for o in objects] == det.scores.tolist()
    assert all(o.classname == "Car" and o.occlusion == -1 for o in objects)


def test_yaw_to_quaternion_inverts_the_loader():
    for yaw in np.linspace(-math.pi, math.pi, 101):
        q = yaw_to_quaternion(float(yaw))
        assert abs(math.hypot(*q) - 1.0) < 1e-15
        assert angle_diff(quaternion_to_yaw(q), yaw) < 1e-12


def test_astyx_real_ground_truth_round_trip(astyx_root, tmp_path):
    ds = AstyxDataset(astyx_root, "dev_val")
    frames = [ds[i] for i in range(5)]
    dets = [Detections(f.frame_id, f.boxes, torch.ones(len(f.boxes)), torch.zeros(len(f.boxes), dtype=torch.int64), ("Car",)) for f in frames]
    write_astyx_detections(tmp_path, dets)
    read = read_astyx_dir(tmp_path, [f.frame_id for f in frames])
    for det in dets:
        objects = read[det.frame_id]
        truth = det.boxes.tensor.double().numpy()
        assert np.array_equal(np.array([o.center for o in objects]).reshape(-1, 3), truth[:, :3])
        assert angle_diff([o.yaw for o in objects], truth[:, 6]).max(initial=0) < 1e-6  # float32 yaw of the loader
    # the release's own ground-truth files read with the same reader (score -1, occlusion kept)
    gt = read_astyx_dir(astyx_root / "groundtruth_obj3d", ds.frame_ids[:3], require_score=False)
    for frame_id, objects in gt.items():
        expected = ds.load_objects(frame_id)
        assert [o.yaw for o in objects] == [o.yaw for o in expected]
        assert [o.occlusion for o in objects] == [o.occlusion for o in expected]
        assert all(o.score == -1 for o in objects)


# --------------------------------------------------------------------------- malformed files

GOOD = "Car -1 -1 -1.57 100.00 500.00 300.00 700.00 1.5 1.8 4.2 1.0 1.5 15.0 -1.57 0.9"


def _with(field: int, value: str) -> str:
    tokens = GOOD.split()
    tokens[field] = value
    return " ".join(tokens)


@pytest.mark.parametrize("line, field", [
    (" ".join(GOOD.split()[:15]), "score"),  # 15 fields: no score
    (_with(9, "abc"), "w"),
    (_with(11, "nan"), "x"),
    (_with(12, "inf"), "y"),
    (_with(8, "-1.5"), "h"),
    (_with(15, "NaN"), "score"),
    (_with(2, "5"), "occluded"),
    (" ".join(GOOD.split()[:14]), None),  # 14 fields
])
def test_malformed_kitti_detection_names_file_line_field(tmp_path, line, field):
    path = tmp_path / "00001.txt"
    path.write_text(GOOD + "\n" + line + "\n")
    with pytest.raises(DataFormatError) as info:
        read_kitti_dir(tmp_path, require_score=True)
    err = info.value
    assert err.path == str(path) and err.line == 2 and err.field == field
    assert "00001.txt, line 2" in str(err)


def test_unknown_occlusion_only_in_detection_files(tmp_path):
    (tmp_path / "00001.txt").write_text(GOOD + "\n")
    assert read_kitti_dir(tmp_path, require_score=True)["00001"][0].occluded == -1
    with pytest.raises(DataFormatError, match="occlusion"):
        read_kitti_dir(tmp_path, require_score=False)  # ground truth: 0-3 only
    (tmp_path / "00001.txt").write_text(_with(2, "1")[: -len(" 0.9")] + "\n")  # a 15-field label line
    assert read_kitti_dir(tmp_path, require_score=False)["00001"][0].score is None


@pytest.mark.parametrize("change, field", [
    ({"score": None}, "score"),
    ({"score": float("nan")}, "score"),
    ({"score": "high"}, "score"),
    ({"dimension3d": [4.0, -1.8, 1.5]}, "dimension3d"),
    ({"center3d": [1.0, 2.0]}, "center3d"),
    ({"classname": "Spaceship"}, "classname"),
])
def test_malformed_astyx_detection_names_file_and_field(tmp_path, change, field):
    obj = {"classname": "Car", "center3d": [10.0, 1.0, 0.0], "dimension3d": [4.0, 1.8, 1.5], "orientation_quat": [1.0, 0, 0, 0], "score": 0.5}
    bad = {k: v for k, v in {**obj, **change}.items() if v is not None}
    path = tmp_path / "000001.json"
    path.write_text(json.dumps({"objects": [obj, bad]}))
    with pytest.raises(DataFormatError) as info:
        read_astyx_dir(tmp_path)
    assert info.value.path == str(path) and info.value.field == field and "objects[1]" in str(info.value)


def test_folder_errors(tmp_path):
    with pytest.raises(MvfanError, match="not found"):
        read_kitti_dir(tmp_path / "absent")
    (tmp_path / "notes.md").write_text("x")
    (tmp_path / "00002.txt.tmp").write_text("half a file")
    with pytest.raises(MvfanError, match=r"no KITTI label/detection files \(\*\.txt\)"):
        read_kitti_dir(tmp_path)
    with pytest.raises(MvfanError, match=r"no Astyx detection files \(\*\.json\)"):
        read_astyx_dir(tmp_path)
    (tmp_path / "00001.txt").write_text("")
    assert read_kitti_dir(tmp_path) == {"00001": []}  # other names are ignored
    with pytest.raises(DataFormatError, match=r"1 of 2 listed frames have no .* file \(first: 00009\.txt\)"):
        read_kitti_dir(tmp_path, ["00001", "00009"])


def test_writers_refuse_duplicate_and_unsafe_frame_ids(tmp_path):
    empty = Detections.empty("00001", VOD_DETECTION_CLASSES)
    with pytest.raises(MvfanError, match="given twice"):
        write_vod_detections(tmp_path, [empty, empty], lambda i: VOD_REFERENCE_CALIB)
    with pytest.raises(MvfanError, match="file name"):
        write_astyx_detections(tmp_path, [Detections.empty("../x", ("Car",))])
    with pytest.raises(MvfanError, match="not an Astyx class"):
        write_astyx_detections(tmp_path, [Detections("000001", Boxes3D([[5, 0, 0, 1, 1, 1, 0]]), [0.5], [0], ("car",))])


# --------------------------------------------------------------------------- perturbed detections


def _tree(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.mark.parametrize("fmt", ["vod", "astyx"])
def test_perturbed_detections_deterministic_one_file_per_frame(fmt, sim_vod, sim_astyx, tmp_path):
    root = sim_vod if fmt == "vod" else sim_astyx
    suffix = ".txt" if fmt == "vod" else ".json"
    split_ids = (root / "ImageSets" / "train.txt").read_text().split()
    a = write_perturbed_detections(fmt, root, "train", tmp_path / "a", seed=0, progress=False)
    write_perturbed_detections(fmt, root, "train", tmp_path / "b", seed=0, progress=False)
    write_perturbed_detections(fmt, root, "train", tmp_path / "c", seed=1, progress=False)
    assert sorted(_tree(tmp_path / "a")) == sorted(f"{i}{suffix}" for i in split_ids)
    assert _tree(tmp_path / "a") == _tree(tmp_path / "b")
    assert _tree(tmp_path / "a") != _tree(tmp_path / "c")
    assert a.frames == len(split_ids) and a.detections == a.kept + a.false_positives > 0
    assert f"{a.frames} {fmt} detection files" in a.format()
    read = read_kitti_dir(tmp_path / "a") if fmt == "vod" else read_astyx_dir(tmp_path / "a")
    assert sum(len(v) for v in read.values()) == a.detections
    assert all(0 < o.score < 1 for objects in read.values() for o in objects)
    with pytest.raises(MvfanError, match="not empty"):
        write_perturbed_detections(fmt, root, "train", tmp_path / "a", progress=False)


def test_perturbed_vod_without_noise_is_the_ground_truth(sim_vod, tmp_path):
    summary = write_perturbed_detections("vod", sim_vod, "train", tmp_path, miss_rate=0.0, false_positives_per_frame=0.0,
                                         center_sigma_m=0.0, yaw_sigma_rad=0.0, size_sigma=0.0, progress=False)
    ds = VodDataset(sim_vod, "train")
    read = read_kitti_dir(tmp_path)
    for frame in ds:
        keep = (frame.labels >= 0).numpy()
        objects = read[frame.frame_id]
        radar = camera_to_radar_boxes(*objects_to_arrays(objects), ds.load_calib(frame.frame_id))
        truth = frame.boxes.tensor.double().numpy()[keep]
        order = np.lexsort(truth[:, :2].T)
        np.testing.assert_allclose(radar[np.lexsort(radar[:, :2].T), :6], truth[order, :6], atol=1e-4)
        bbox = np.array([o.bbox for o in objects]).reshape(-1, 4)
        assert (bbox >= 0).all() and (bbox[:, [0, 2]] <= VOD_IMAGE_SIZE[0] - 1).all() and (bbox[:, [1, 3]] <= VOD_IMAGE_SIZE[1] - 1).all()
    assert summary.missed == 0 and summary.false_positives == 0 and summary.kept > 0


def test_perturbed_scores_fall_with_jitter(sim_vod, tmp_path):
    def mean_score(sigma, out):
        write_perturbed_detections("vod", sim_vod, "train", out, miss_rate=0.0, false_positives_per_frame=0.0,
                                   center_sigma_m=sigma, progress=False)
        return np.mean([o.score for objects in read_kitti_dir(out).values() for o in objects])

    assert mean_score(0.0, tmp_path / "sharp") > mean_score(1.0, tmp_path / "blurred") + 0.2


@pytest.mark.parametrize("fmt", ["vod", "astyx"])
def test_false_positives_lie_in_the_detection_view(fmt, sim_vod, sim_astyx, tmp_path):
    root = sim_vod if fmt == "vod" else sim_astyx
    summary = write_perturbed_detections(fmt, root, "train", tmp_path, miss_rate=1.0, false_positives_per_frame=4.0, progress=False)
    assert summary.kept == 0 and summary.false_positives == summary.detections > 5
    if fmt == "vod":
        calib = VodDataset(root, "train").load_calib
        boxes = np.concatenate([camera_to_radar_boxes(*objects_to_arrays(v), calib(k)) for k, v in read_kitti_dir(tmp_path).items() if v])
        assert {o.type for v in read_kitti_dir(tmp_path).values() for o in v} <= set(VOD_DETECTION_CLASSES)
    else:
        boxes = np.array([(*o.center, *o.dims, o.yaw) for v in read_astyx_dir(tmp_path).values() for o in v])
    assert in_detection_view(fmt, boxes[:, :3]).all()


def test_perturbed_detections_on_real_astyx(astyx_root, tmp_path):
    summary = write_perturbed_detections("astyx", astyx_root, "dev_val", tmp_path, seed=3, progress=False)
    ids = AstyxDataset(astyx_root, "dev_val").frame_ids
    assert sorted(p.stem for p in tmp_path.iterdir()) == sorted(ids)
    read = read_astyx_dir(tmp_path, ids)
    assert sum(len(v) for v in read.values()) == summary.detections
    assert summary.kept + summary.missed == sum(o.classname == "Car" for i in ids for o in AstyxDataset(astyx_root, "dev_val").load_objects(i))


def test_dontcare_rows_in_detection_files_need_no_score(tmp_path):
    dontcare = "DontCare -1 -1 -10 97.8 445.1 154.9 513.2 -1 -1 -1 -1000 -1000 -1000 -10"
    (tmp_path / "00001.txt").write_text(GOOD + "\n" + dontcare + "\n" + dontcare + " 0.5\n")
    objects = read_kitti_dir(tmp_path, require_score=True)["00001"]
    assert [(o.type, o.score) for o in objects] == [("Car", 0.9), ("DontCare", None), ("DontCare", 0.5)]
    # Any other 15-field line in a detection file still lacks its score.
    (tmp_path / "00001.txt").write_text(" ".join(GOOD.split()[:15]) + "\n")
    with pytest.raises(DataFormatError, match="missing the score"):
        read_kitti_dir(tmp_path, require_score=True)
