"""The AP engine against a literal port of the official matching, and hand-computed cases."""

import math

import numpy as np
import pytest

from mvfan.eval.kitti_ap import MatchInput, ap_r11, ap_r40, evaluate_curve, select_thresholds
from support.official_kitti_statistics import eval_curve


def _random_frames(rng, n_frames, with_dontcare=False):
    frames = []
    for _ in range(n_frames):
        g, d = int(rng.integers(0, 7)), int(rng.integers(0, 9))
        ov = rng.uniform(0, 1, (d, g)) * (rng.uniform(0, 1, (d, g)) < 0.5)
        ov[rng.uniform(0, 1, (d, g)) < 0.1] = 0.7  # ties in overlap
        scores = np.round(rng.uniform(0, 1, d), 1)  # ties in score
        frame = dict(
            overlaps=ov, gt_flags=rng.choice([0, 0, 0, 1, -1], g), dt_flags=rng.choice([0, 0, 0, 1, -1], d),
            dt_scores=scores, gt_alpha=rng.uniform(-3, 3, g), dt_alpha=rng.uniform(-3, 3, d),
        )
        if with_dontcare:
            frame["dontcare_overlaps"] = rng.uniform(0, 1, (d, int(rng.integers(0, 3))))
        frames.append(frame)
    return frames


@pytest.mark.parametrize("seed", range(6))
def test_engine_equals_the_official_matching(seed):
    rng = np.random.default_rng(seed)
    frames = _random_frames(rng, 60, with_dontcare=seed % 2 == 1)
    metric = 0 if seed % 2 == 1 else 2
    for min_overlap in (0.25, 0.5, 0.7):
        ref_p, ref_r, ref_a = eval_curve(frames, metric, min_overlap, compute_aos=True)
        got = evaluate_curve([MatchInput(**f) for f in frames], min_overlap, compute_aos=True)
        np.testing.assert_allclose(got.precision, ref_p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got.recall, ref_r, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got.aos, ref_a, rtol=0, atol=1e-12)


def _perfect(n_gt):
    frame = MatchInput(
        overlaps=np.eye(n_gt), gt_flags=np.zeros(n_gt, int), dt_flags=np.zeros(n_gt, int),
        dt_scores=np.ones(n_gt), gt_alpha=np.zeros(n_gt), dt_alpha=np.zeros(n_gt),
    )
    return evaluate_curve([frame], 0.5, compute_aos=True)


@pytest.mark.parametrize("n", list(range(1, 41)))
def test_perfect_detections_give_the_capped_ap(n):
    curve = _perfect(n)
    assert curve.ap_r11 == pytest.approx(100 * math.ceil(n / 4) / 11, abs=1e-9)
    assert curve.aos_r11 == pytest.approx(curve.ap_r11, abs=1e-9)


def test_official_regression_values_for_1_16_8_objects():
    assert round(_perfect(1).ap_r11, 2) == 9.09
    assert round(_perfect(16).ap_r11, 2) == 36.36
    assert round(_perfect(8).ap_r11, 2) == 18.18
    assert _perfect(50).ap_r11 == pytest.approx(100.0)
    assert _perfect(50).ap_r40 == pytest.approx(100.0)


def test_threshold_selection_keeps_41_of_many():
    kept = select_thresholds(np.linspace(0, 1, 400), 400)
    assert len(kept) == 41 and kept[0] == 1.0


def test_ignored_ground_truth_absorbs_a_detection():
    # One valid GT matched, one detection on an ignored GT: no FP, precision stays 1.
    frame = MatchInput(
        overlaps=np.array([[0.9, 0.0], [0.0, 0.8]]), gt_flags=np.array([0, 1]), dt_flags=np.array([0, 0]),
        dt_scores=np.array([0.9, 0.95]), gt_alpha=np.zeros(2), dt_alpha=np.zeros(2),
    )
    assert evaluate_curve([frame], 0.5).precision[0] == 1.0
    unignored = MatchInput(**{**frame.__dict__, "gt_flags": np.array([0, -1])})
    assert evaluate_curve([unignored], 0.5).precision[0] == 0.5


def test_ignored_detection_absorbs_a_ground_truth():
    frame = MatchInput(
        overlaps=np.array([[0.9, 0.0], [0.0, 0.8]]), gt_flags=np.array([0, 0]), dt_flags=np.array([0, 1]),
        dt_scores=np.array([0.9, 0.95]), gt_alpha=np.zeros(2), dt_alpha=np.zeros(2),
    )
    curve = evaluate_curve([frame], 0.5)
    assert curve.num_valid_gt == 2 and curve.recall[0] == 1.0  # absorbed: neither TP nor FN
    assert curve.precision[0] == 1.0
    invisible = MatchInput(**{**frame.__dict__, "dt_flags": np.array([0, -1])})
    assert evaluate_curve([invisible], 0.5).recall[0] == 0.5


def test_aos_for_a_box_flipped_by_pi():
    frame = MatchInput(
        overlaps=np.array([[1.0]]), gt_flags=np.array([0]), dt_flags=np.array([0]), dt_scores=np.array([1.0]),
        gt_alpha=np.array([0.3]), dt_alpha=np.array([0.3 + math.pi]),
    )
    curve = evaluate_curve([frame], 0.5, compute_aos=True)
    assert curve.ap_r11 == pytest.approx(100 / 11)
    assert curve.aos_r11 == pytest.approx(0.0, abs=1e-12)


def test_no_ground_truth_gives_zero_not_nan():
    frame = MatchInput(np.zeros((2, 0)), np.zeros(0, int), np.zeros(2, int), np.ones(2), np.zeros(0), np.zeros(2))
    curve = evaluate_curve([frame], 0.5)
    assert curve.ap_r11 == 0.0 and curve.ap_r40 == 0.0
    assert ap_r11(np.ones(41)) == pytest.approx(100.0) and ap_r40(np.ones(41)) == pytest.approx(100.0)
