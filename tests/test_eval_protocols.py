"""The VoD and Astyx protocols: filters, regions, levels and the regression values."""

import math

import numpy as np
import pytest

from mvfan.data.kitti_format import KittiObject
from mvfan.datasets.astyx.protocol import evaluate_astyx, astyx_flags
from mvfan.datasets.vod.protocol import evaluate_vod, vod_flags
from mvfan.errors import MvfanError
from mvfan.eval.boxes import EvalBoxes
from mvfan.eval.boxes import compute_overlaps
from mvfan.eval.kitti_ap import evaluate_curve
from mvfan.eval.protocol import match_input

SIZES = {"Car": (1.6, 1.8, 4.2), "Pedestrian": (1.7, 0.6, 0.7), "Cyclist": (1.7, 0.7, 1.8)}


def obj(cls, x, z, ry=0.0, score=None, height_px=80.0, alpha=None, hwl=None):
    h, w, l = hwl or SIZES.get(cls, (1.5, 1.5, 1.5))
    alpha = ry - math.atan2(x, z) if alpha is None else alpha
    u = 1000.0 + 100.0 * x + 7.0 * z  # distinct image boxes for distinct objects
    return KittiObject(cls, "0", 0, alpha, (u, 500.0 - height_px, u + 40.0, 500.0), h, w, l, (x, 1.5, z), ry, score)


def sample_like_frames():
    """Car 1, Pedestrian 16, Cyclist 8 valid objects; in the corridor 1 / 8 / 8 (EVALUATION.md)."""
    frames = {
        "00001": [obj("Car", 0.0, 10.0)] + [obj("Pedestrian", -3 + 0.8 * i, 6.0) for i in range(8)],
        "00002": [obj("Pedestrian", 8 + 1.0 * i, 12.0) for i in range(8)] + [obj("Cyclist", -3 + 2 * i, 15.0, 1.2) for i in range(4)],
        "00003": [obj("Cyclist", -3 + 2 * i, 20.0, -0.4) for i in range(4)] + [obj("rider", 0, 30.0)],
    }
    gt = {f: EvalBoxes.from_kitti(o) for f, o in frames.items()}
    dt = {f: EvalBoxes.from_kitti([o.__class__(**{**o.__dict__, "score": 1.0}) for o in objs if o.type != "rider"]) for f, objs in frames.items()}
    return gt, dt


def test_detections_equal_to_ground_truth_give_the_devkit_regression_values():
    gt, dt = sample_like_frames()
    res = evaluate_vod(gt, dt).metrics
    entire, corridor = res["entire_area"], res["driving_corridor"]
    for metric in ("3d", "bev", "2d", "aos"):
        assert [round(entire[c][metric]["r11"], 2) for c in ("Car", "Pedestrian", "Cyclist")] == [9.09, 36.36, 18.18]
        assert [round(corridor[c][metric]["r11"], 2) for c in ("Car", "Pedestrian", "Cyclist")] == [9.09, 18.18, 18.18]
    assert entire["mAP"]["3d"]["r11"] == pytest.approx((9.0909 + 36.3636 + 18.1818) / 3, abs=1e-3)
    assert set(res) == {"entire_area", "driving_corridor"}
    assert set(entire) == {"Car", "Pedestrian", "Cyclist", "mAP"}
    assert set(entire["Car"]) == {"3d", "bev", "2d", "aos"} and set(entire["Car"]["3d"]) == {"r11", "r40"}


def test_height_rules_40_px():
    gt = EvalBoxes.from_kitti([obj("Car", 0, 10, height_px=40.0), obj("Car", 3, 10, height_px=40.5)])
    dt = EvalBoxes.from_kitti([obj("Car", 0, 10, 0, 0.9, height_px=40.0), obj("Car", 3, 10, 0, 0.9, height_px=39.9),
                               obj("Pedestrian", 6, 10, 0, 0.9, height_px=20.0)])
    gt_flags, dt_flags = vod_flags(gt, dt, "Car", "entire_area")
    assert gt_flags.tolist() == [1, 0]  # GT ignored at <= 40 px
    assert dt_flags.tolist() == [0, 1, 1]  # detections ignored below 40 px, whatever their class


def test_corridor_ignores_but_does_not_remove():
    gt = EvalBoxes.from_kitti([obj("Car", 3.9, 10.0, ry=0.0), obj("Car", -1.0, 12.0)])
    # A detection just outside the corridor (x = 4.05) overlaps the GT inside it (x = 3.9).
    dt = EvalBoxes.from_kitti([obj("Car", 4.05, 10.0, ry=0.0, score=0.9), obj("Car", -1.0, 12.0, score=0.5)])
    gt_flags, dt_flags = vod_flags(gt, dt, "Car", "driving_corridor")
    assert gt_flags.tolist() == [0, 0] and dt_flags.tolist() == [1, 0]
    ov = compute_overlaps([dt], [gt])[0]["3d"]
    assert ov[0, 0] > 0.5
    curve = evaluate_curve([match_input(gt, dt, ov, gt_flags, dt_flags)], 0.5)
    assert curve.num_valid_gt == 2
    assert curve.recall[0] == 1.0 and curve.precision[0] == 1.0  # absorbed: neither FN nor TP
    # The entire area has no spatial filter: both detections are true positives.
    gt_e, dt_e = vod_flags(gt, dt, "Car", "entire_area")
    assert dt_e.tolist() == [0, 0]
    far = EvalBoxes.from_kitti([obj("Car", 0.0, 30.0)])
    assert vod_flags(far, far, "Car", "driving_corridor")[0].tolist() == [1]


def test_aos_of_a_detection_flipped_by_pi():
    gt = {"1": EvalBoxes.from_kitti([obj("Car", 0.0, 10.0, ry=0.2)])}
    flipped = {"1": EvalBoxes.from_kitti([obj("Car", 0.0, 10.0, ry=0.2 + math.pi, score=0.8)])}
    res = evaluate_vod(gt, flipped).metrics["entire_area"]["Car"]
    assert res["3d"]["r11"] == pytest.approx(100 / 11)  # IoU is blind to the flip
    assert res["aos"]["r11"] == pytest.approx(0.0, abs=1e-9)


def test_class_names_match_case_insensitively_and_neighbours_are_ignored():
    gt = EvalBoxes.from_kitti([obj("car", 0, 10), obj("Van", 5, 10), obj("Person_sitting", 8, 10)])
    dt = EvalBoxes.from_kitti([obj("CAR", 0, 10, score=0.5), obj("Car", 5, 10, score=0.5)])
    assert vod_flags(gt, dt, "Car", "entire_area")[0].tolist() == [0, 1, -1]
    assert vod_flags(gt, dt, "Car", "entire_area")[1].tolist() == [0, 0]
    assert vod_flags(gt, dt, "Pedestrian", "entire_area")[0].tolist() == [-1, -1, 1]


def test_detection_frames_absent_from_ground_truth_are_an_error():
    gt, dt = sample_like_frames()
    dt["99999"] = dt["00001"]
    with pytest.raises(MvfanError, match="99999"):
        evaluate_vod(gt, dt)


def radar(names, boxes, occlusion=None, scores=None):
    return EvalBoxes.from_radar(names, np.array(boxes, dtype=float), scores=scores, occlusion=occlusion)


def test_astyx_levels_are_cumulative_on_occlusion():
    cars = [[10 + 6 * i, 0, 0, 4.1, 1.8, 1.6, 0.1 * i] for i in range(6)]
    gt = {"0": radar(["Car"] * 6 + ["Truck"], cars + [[50, 5, 0, 8, 2.5, 3, 0]], occlusion=[0, 0, 1, 1, 2, 2, 0])}
    dt = {"0": radar(["Car"] * 7, cars + [[50, 5, 0, 8, 2.5, 3, 0]], scores=np.linspace(1, 0.4, 7))}
    res = evaluate_astyx(gt, dt)
    assert res.num_valid_gt == {"easy": {"Car": 2}, "moderate": {"Car": 4}, "hard": {"Car": 6}}
    # The truck is another class: the Car detection on it is a false positive at the lowest score.
    for level in ("easy", "moderate", "hard"):
        assert set(res.metrics[level]["Car"]) == {"3d", "bev"}
    assert res.metrics["hard"]["Car"]["3d"]["r11"] == pytest.approx(100 * 2 / 11)
    gt_flags, dt_flags = astyx_flags(gt["0"], dt["0"], "Car", "easy")
    assert gt_flags.tolist() == [0, 0, 1, 1, 1, 1, -1] and dt_flags.tolist() == [0] * 7


def test_devkit_1_0_3_offsets_turn_detections_by_0_01_rad_and_shift_image_boxes():
    from mvfan.datasets.vod.protocol import devkit_shifted
    gt = EvalBoxes.from_kitti([obj("Car", 1.0, 12.0, ry=0.3)])
    # A detection turned by -0.01 rad becomes identical to the ground truth once the devkit adds 0.01.
    dt = EvalBoxes.from_kitti([obj("Car", 1.0, 12.0, ry=0.29, score=0.9)])
    shifted = compute_overlaps([devkit_shifted(dt)], [gt])[0]
    plain = compute_overlaps([dt], [gt])[0]
    assert shifted["3d"][0, 0] == pytest.approx(1.0, abs=1e-12) and shifted["bev"][0, 0] == pytest.approx(1.0, abs=1e-12)
    assert plain["3d"][0, 0] < 0.999
    assert np.allclose(devkit_shifted(dt).bbox, dt.bbox + 0.01)
    # The height rule still reads the unshifted box.
    assert vod_flags(gt, dt, "Car", "entire_area")[1].tolist() == [0]
    default = evaluate_vod({"f": gt}, {"f": dt})
    package = evaluate_vod({"f": gt}, {"f": dt}, devkit_1_0_3=True)
    assert (default.protocol, package.protocol) == ("vod", "vod-devkit-1.0.3")
    assert default.metrics["entire_area"]["Car"]["3d"]["r11"] == package.metrics["entire_area"]["Car"]["3d"]["r11"] == pytest.approx(100 / 11)


def test_the_default_has_no_offsets_and_the_1_0_3_option_has_them():
    """A pair whose 3D IoU straddles 0.5 only with the package's +0.01 rad: matched there, missed by default."""
    gt = EvalBoxes.from_kitti([obj("Car", 0.0, 10.0, ry=0.0)])
    from mvfan.datasets.vod.protocol import devkit_shifted
    # Turned by -angle: the package sees -angle + 0.01. Bisect for the angle where the plain IoU falls to 0.5.
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = (lo + hi) / 2
        d = EvalBoxes.from_kitti([obj("Car", 0.0, 10.0, ry=-mid, score=0.9)])
        lo, hi = (mid, hi) if compute_overlaps([d], [gt])[0]["3d"][0, 0] > 0.5 else (lo, mid)
    dt = EvalBoxes.from_kitti([obj("Car", 0.0, 10.0, ry=-(hi + 0.002), score=0.9)])
    assert compute_overlaps([dt], [gt])[0]["3d"][0, 0] < 0.5 < compute_overlaps([devkit_shifted(dt)], [gt])[0]["3d"][0, 0]
    assert evaluate_vod({"f": gt}, {"f": dt}).metrics["entire_area"]["Car"]["3d"]["r11"] == 0.0
    assert evaluate_vod({"f": gt}, {"f": dt}, devkit_1_0_3=True).metrics["entire_area"]["Car"]["3d"]["r11"] == pytest.approx(100 / 11)


def test_protocol_names_are_checked_per_dataset():
    from mvfan.config.dataset_names import resolve_protocol
    assert resolve_protocol("vod") == "vod" and resolve_protocol("astyx", "") == "astyx"
    assert resolve_protocol("vod", "vod-devkit-1.0.3") == "vod-devkit-1.0.3"
    assert resolve_protocol("astyx", "astyx-rpfa") == "astyx-rpfa"
    with pytest.raises(MvfanError, match=r"'astyx-rpfa' does not apply to vod \(it is a protocol of astyx\); vod protocols: vod, vod-devkit-1.0.3"):
        resolve_protocol("vod", "astyx-rpfa")
    with pytest.raises(MvfanError, match="unknown dataset 'kitti'"):
        resolve_protocol("kitti")


def test_dontcare_regions_absorb_2d_false_positives_and_count_nowhere_else():
    from mvfan.data.kitti_format import parse_label_line
    dontcare = parse_label_line("DontCare -1 -1 -10 97.8 445.1 154.9 513.2 -1 -1 -1 -1000 -1000 -1000 -10", "l.txt", 2)
    car = obj("Car", 0.0, 10.0)
    hit = obj("Car", 0.0, 10.0, score=0.9)
    # A higher-scoring Car detection far from the car in 3D whose image box lies inside the DontCare region.
    fp = KittiObject("Car", "-1", -1, 0.0, (100.0, 450.0, 150.0, 510.0), 1.6, 1.8, 4.2, (-6.0, 1.5, 20.0), 0.0, 0.95)
    dt = {"f": EvalBoxes.from_kitti([fp, hit])}
    with_dc = evaluate_vod({"f": EvalBoxes.from_kitti([car, dontcare])}, dt)
    without = evaluate_vod({"f": EvalBoxes.from_kitti([car])}, dt)
    car_with, car_without = with_dc.metrics["entire_area"]["Car"], without.metrics["entire_area"]["Car"]
    assert car_with["2d"]["r11"] == pytest.approx(100 / 11)  # the false positive is absorbed: precision 1
    assert car_without["2d"]["r11"] == pytest.approx(100 / 11 / 2)  # counted: precision 1/2 at the one threshold
    for metric in ("3d", "bev"):  # DontCare boxes play no part in BEV and 3D
        assert car_with[metric] == car_without[metric] and car_with[metric]["r11"] == pytest.approx(100 / 11 / 2)
    # The region is no ground truth of any class: the counts do not change.
    assert with_dc.num_valid_gt == without.num_valid_gt and with_dc.num_valid_gt["entire_area"]["Car"] == 1
