"""The KITTI-style AP engine shared by the VoD and Astyx protocols (docs/evaluation.md).

It reproduces kitti-object-eval-python (the code behind the official VoD devkit) step by step:
ignore flags, pass 1 that collects the scores of true positives, the choice of up to 41 score
thresholds, pass 2 that counts TP / FP / FN and the AOS similarity per threshold, the running
maximum of precision, and AP|R11 / AP|R40. The one intended difference is the overlap: exact
(mvfan.ops.iou) where the official kernel is float32 and fails on degenerate pairs.

The per-frame greedy matching is vectorised over frames and thresholds: a loop over the ground
truth's rank within its frame, with (frames x thresholds x detections) arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence

import numpy as np

NUM_SAMPLE_POINTS = 41
# kitti-object-eval-python's neighbour classes (its clean_data), kept as in the official code: ground truth
# of the neighbour class of the evaluated one is ignored, not a false negative, and matches no false positive.
NEIGHBOUR_CLASSES = {"car": "van", "pedestrian": "person_sitting"}

__all__ = ["NEIGHBOUR_CLASSES", "MatchInput", "PrecisionCurve", "evaluate_curve", "select_thresholds", "ap_r11", "ap_r40"]


@dataclass(frozen=True)
class MatchInput:
    """One frame, as one class and one metric see it.

    Ground truth and detections flagged -1 (other classes) may be left out: they never match.

    Args:
        overlaps: (D, G) float64 overlap of each detection with each ground truth.
        gt_flags: (G,) int: 0 valid, 1 ignored (absorbs a detection, never an FN), -1 other.
        dt_flags: (D,) int: 0 valid, 1 ignored (absorbs a ground truth, never an FP), -1 other.
        dt_scores: (D,) float64.
        gt_alpha, dt_alpha: (G,), (D,) observation angles, used for AOS only.
        dontcare_overlaps: (D, C) overlap of each detection with the frame's DontCare regions
            (criterion: intersection over the detection's area); only the 2D metric passes them.
    """

    overlaps: np.ndarray
    gt_flags: np.ndarray
    dt_flags: np.ndarray
    dt_scores: np.ndarray
    gt_alpha: np.ndarray
    dt_alpha: np.ndarray
    dontcare_overlaps: Optional[np.ndarray] = None


@dataclass(frozen=True)
class PrecisionCurve:
    """Precision, recall and AOS at the kept score thresholds (41 slots, unused slots 0)."""

    precision: np.ndarray
    recall: np.ndarray
    aos: np.ndarray
    thresholds: np.ndarray
    num_valid_gt: int

    @property
    def ap_r11(self) -> float:
        return ap_r11(self.precision)

    @property
    def ap_r40(self) -> float:
        return ap_r40(self.precision)

    @property
    def aos_r11(self) -> float:
        return ap_r11(self.aos)

    @property
    def aos_r40(self) -> float:
        return ap_r40(self.aos)


def ap_r11(values: np.ndarray) -> float:
    """100/11 x the sum of slots 0, 4, ..., 40, summed in the devkit's order."""
    total = 0.0
    for i in range(0, NUM_SAMPLE_POINTS, 4):
        total = total + values[i]
    return float(total / 11 * 100)


def ap_r40(values: np.ndarray) -> float:
    """100/40 x the sum of slots 1..40, summed in the devkit's order."""
    total = 0.0
    for i in range(1, NUM_SAMPLE_POINTS):
        total = total + values[i]
    return float(total / 40 * 100)


def select_thresholds(scores: np.ndarray, num_gt: int) -> np.ndarray:
    """Keep up to 41 of the true positives' scores so recall advances in steps of about 1/40."""
    scores = np.sort(np.asarray(scores, dtype=np.float64))[::-1]
    current_recall = 0.0
    kept: List[float] = []
    for i, score in enumerate(scores):
        l_recall = (i + 1) / num_gt
        r_recall = (i + 2) / num_gt if i < len(scores) - 1 else l_recall
        if (r_recall - current_recall) < (current_recall - l_recall) and i < len(scores) - 1:
            continue
        kept.append(float(score))
        current_recall += 1 / (NUM_SAMPLE_POINTS - 1.0)
    return np.asarray(kept, dtype=np.float64)


@dataclass
class _Padded:
    """Frames padded to common sizes: F frames, G ground truth, D detections."""

    overlaps: np.ndarray  # (F, D, G), -1 in padding
    gt_flags: np.ndarray  # (F, G), -1 in padding
    dt_flags: np.ndarray  # (F, D), -1 in padding
    scores: np.ndarray  # (F, D), -inf in padding
    gt_alpha: np.ndarray  # (F, G)
    dt_alpha: np.ndarray  # (F, D)
    num_gt: np.ndarray  # (F,)


def _pad(frames: Sequence[MatchInput]) -> _Padded:
    f = len(frames)
    g = max([len(x.gt_flags) for x in frames] + [1])
    d = max([len(x.dt_flags) for x in frames] + [1])
    out = _Padded(
        overlaps=np.full((f, d, g), -1.0), gt_flags=np.full((f, g), -1, dtype=np.int64),
        dt_flags=np.full((f, d), -1, dtype=np.int64), scores=np.full((f, d), -np.inf),
        gt_alpha=np.zeros((f, g)), dt_alpha=np.zeros((f, d)), num_gt=np.zeros(f, dtype=np.int64),
    )
    for i, x in enumerate(frames):
        ng, nd = len(x.gt_flags), len(x.dt_flags)
        out.overlaps[i, :nd, :ng] = x.overlaps
        out.gt_flags[i, :ng], out.dt_flags[i, :nd] = x.gt_flags, x.dt_flags
        out.scores[i, :nd], out.gt_alpha[i, :ng], out.dt_alpha[i, :nd] = x.dt_scores, x.gt_alpha, x.dt_alpha
        out.num_gt[i] = ng
    return out


def _first_true(mask: np.ndarray) -> np.ndarray:
    return np.argmax(mask, axis=-1)


def _collect_tp_scores(p: _Padded, min_overlap: float) -> np.ndarray:
    """Pass 1: each ground truth takes the highest-scoring free detection above the overlap."""
    f, d = p.dt_flags.shape
    rows = np.arange(f)
    assigned = np.zeros((f, d), dtype=bool)
    visible = p.dt_flags != -1
    found: List[np.ndarray] = []
    for gi in range(p.gt_flags.shape[1]):
        gflag = p.gt_flags[:, gi]
        cand = visible & ~assigned & (p.overlaps[:, :, gi] > min_overlap)  # (F, D)
        j = np.argmax(np.where(cand, p.scores, -np.inf), axis=1)  # first of the best scores
        has = cand.any(axis=1) & (gflag != -1)
        tp = has & (gflag == 0) & (p.dt_flags[rows, j] == 0)
        found.append(p.scores[rows[tp], j[tp]])
        assigned[rows[has], j[has]] = True
    return np.concatenate(found) if found else np.zeros(0)


def _count(p: _Padded, min_overlap: float, thresholds: np.ndarray, dontcare: Optional[List[np.ndarray]]):
    """Pass 2: TP, FP, FN and AOS similarity per threshold, summed over frames."""
    f, d = p.dt_flags.shape
    t = len(thresholds)
    above = p.scores[:, None, :] >= thresholds[None, :, None]  # (F, T, D)
    free = np.broadcast_to((p.dt_flags != -1)[:, None, :], (f, t, d)) & above
    assigned = np.zeros((f, t, d), dtype=bool)
    valid_dt = (p.dt_flags == 0)[:, None, :]
    ignored_dt = (p.dt_flags == 1)[:, None, :]
    tp = np.zeros(t, dtype=np.int64)
    fn = np.zeros(t, dtype=np.int64)
    similarity = np.zeros(t)
    for gi in range(p.gt_flags.shape[1]):
        gflag = p.gt_flags[:, gi][:, None]  # (F, 1)
        ov = p.overlaps[:, :, gi][:, None, :]  # (F, 1, D)
        cand = free & ~assigned & (ov > min_overlap)  # (F, T, D)
        cand_valid = cand & valid_dt
        has_valid = cand_valid.any(axis=2)  # (F, T)
        best_valid = np.argmax(np.where(cand_valid, ov, -np.inf), axis=2)  # largest overlap, first on ties
        cand_ignored = cand & ignored_dt
        j = np.where(has_valid, best_valid, _first_true(cand_ignored))  # (F, T)
        has = has_valid | cand_ignored.any(axis=2)
        fn += (~has & (gflag == 0)).sum(axis=0)
        consumed = has & (gflag != -1)
        match_tp = consumed & (gflag == 0) & has_valid
        tp += match_tp.sum(axis=0)
        delta = p.gt_alpha[:, gi][:, None] - p.dt_alpha[np.arange(f)[:, None], j]  # (F, T)
        similarity += np.where(match_tp, (1.0 + np.cos(delta)) / 2.0, 0.0).sum(axis=0)
        fi, ti = np.nonzero(consumed)
        assigned[fi, ti, j[fi, ti]] = True
    unassigned_valid = ~assigned & valid_dt & above  # (F, T, D)
    fp = unassigned_valid.sum(axis=(0, 2))
    if dontcare is not None:
        fp = fp - _dontcare_absorbed(unassigned_valid, dontcare, min_overlap)
    return tp, fp, fn, similarity


def _dontcare_absorbed(unassigned_valid: np.ndarray, dontcare: List[np.ndarray], min_overlap: float) -> np.ndarray:
    """Per threshold, the false positives that overlap a DontCare region (2D metric only)."""
    absorbed = np.zeros(unassigned_valid.shape[1], dtype=np.int64)
    for i, dc in enumerate(dontcare):
        if dc is None or dc.size == 0:
            continue
        hits = (dc > min_overlap).any(axis=1)  # (D_i,)
        nd = len(hits)
        absorbed += (unassigned_valid[i, :, :nd] & hits[None, :]).sum(axis=1)
    return absorbed


def evaluate_curve(frames: Sequence[MatchInput], min_overlap: float, compute_aos: bool = False) -> PrecisionCurve:
    """Precision / recall / AOS curves of one class and metric over all frames."""
    num_valid_gt = int(sum(int((x.gt_flags == 0).sum()) for x in frames))
    zeros = np.zeros(NUM_SAMPLE_POINTS)
    if not frames:
        return PrecisionCurve(zeros, zeros.copy(), zeros.copy(), np.zeros(0), 0)
    padded = _pad(frames)
    thresholds = select_thresholds(_collect_tp_scores(padded, min_overlap), num_valid_gt) if num_valid_gt else np.zeros(0)
    precision, recall, aos = zeros.copy(), zeros.copy(), zeros.copy()
    if len(thresholds):
        dontcare = None
        if any(x.dontcare_overlaps is not None and x.dontcare_overlaps.size for x in frames):
            dontcare = [x.dontcare_overlaps for x in frames]
        tp, fp, fn, similarity = _count(padded, min_overlap, thresholds, dontcare)
        n = len(thresholds)
        recall[:n] = tp / (tp + fn)
        precision[:n] = tp / (tp + fp)
        if compute_aos:
            aos[:n] = similarity / (tp + fp)
        for i in range(n):  # running maximum from the right, over the kept slots only
            precision[i] = np.max(precision[i:])
            recall[i] = np.max(recall[i:])
            aos[i] = np.max(aos[i:])
    return PrecisionCurve(precision, recall, aos, thresholds, num_valid_gt)
