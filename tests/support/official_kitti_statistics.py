"""A literal pure-Python port of kitti-object-eval-python's matching (compute_statistics_jit,
get_thresholds, the pr accumulation of eval_class), for tests only: the vectorised engine in
mvfan.eval.kitti_ap must agree with it exactly."""

import numpy as np

NO_DETECTION = -10000000


def compute_statistics(overlaps, gt_flags, dt_flags, dt_scores, gt_alpha, dt_alpha, dc_overlaps, metric,
                       min_overlap, thresh=0.0, compute_fp=False, compute_aos=False):
    det_size, gt_size = len(dt_flags), len(gt_flags)
    assigned_detection = [False] * det_size
    ignored_threshold = [False] * det_size
    if compute_fp:
        for i in range(det_size):
            if dt_scores[i] < thresh:
                ignored_threshold[i] = True
    tp, fp, fn, similarity = 0, 0, 0, 0
    thresholds, delta = [], []
    for i in range(gt_size):
        if gt_flags[i] == -1:
            continue
        det_idx, valid_detection, max_overlap, assigned_ignored_det = -1, NO_DETECTION, 0, False
        for j in range(det_size):
            if dt_flags[j] == -1 or assigned_detection[j] or ignored_threshold[j]:
                continue
            overlap, dt_score = overlaps[j, i], dt_scores[j]
            if not compute_fp and overlap > min_overlap and dt_score > valid_detection:
                det_idx, valid_detection = j, dt_score
            elif compute_fp and overlap > min_overlap and (overlap > max_overlap or assigned_ignored_det) and dt_flags[j] == 0:
                max_overlap, det_idx, valid_detection, assigned_ignored_det = overlap, j, 1, False
            elif compute_fp and overlap > min_overlap and valid_detection == NO_DETECTION and dt_flags[j] == 1:
                det_idx, valid_detection, assigned_ignored_det = j, 1, True
        if valid_detection == NO_DETECTION and gt_flags[i] == 0:
            fn += 1
        elif valid_detection != NO_DETECTION and (gt_flags[i] == 1 or dt_flags[det_idx] == 1):
            assigned_detection[det_idx] = True
        elif valid_detection != NO_DETECTION:
            tp += 1
            thresholds.append(dt_scores[det_idx])
            if compute_aos:
                delta.append(gt_alpha[i] - dt_alpha[det_idx])
            assigned_detection[det_idx] = True
    if compute_fp:
        for i in range(det_size):
            if not (assigned_detection[i] or dt_flags[i] == -1 or dt_flags[i] == 1 or ignored_threshold[i]):
                fp += 1
        nstuff = 0
        if metric == 0 and dc_overlaps is not None:
            for i in range(dc_overlaps.shape[1]):
                for j in range(det_size):
                    if assigned_detection[j] or dt_flags[j] in (-1, 1) or ignored_threshold[j]:
                        continue
                    if dc_overlaps[j, i] > min_overlap:
                        assigned_detection[j] = True
                        nstuff += 1
        fp -= nstuff
        if compute_aos:
            tmp = np.zeros(fp + len(delta))
            for i in range(len(delta)):
                tmp[i + fp] = (1.0 + np.cos(delta[i])) / 2.0
            similarity = np.sum(tmp) if (tp > 0 or fp > 0) else -1
    return tp, fp, fn, similarity, thresholds


def get_thresholds(scores, num_gt, num_sample_pts=41):
    scores = sorted(scores)[::-1]
    current_recall, out = 0, []
    for i, score in enumerate(scores):
        l_recall = (i + 1) / num_gt
        r_recall = (i + 2) / num_gt if i < len(scores) - 1 else l_recall
        if (r_recall - current_recall) < (current_recall - l_recall) and i < len(scores) - 1:
            continue
        out.append(score)
        current_recall += 1 / (num_sample_pts - 1.0)
    return out


def eval_curve(frames, metric, min_overlap, compute_aos):
    """frames: list of dicts with the MatchInput fields. Returns (precision, recall, aos) 41-arrays."""
    num_valid_gt = sum(int((np.asarray(f["gt_flags"]) == 0).sum()) for f in frames)
    scores = []
    for f in frames:
        scores += compute_statistics(f["overlaps"], f["gt_flags"], f["dt_flags"], f["dt_scores"], f["gt_alpha"],
                                     f["dt_alpha"], f.get("dontcare_overlaps"), metric, min_overlap)[4]
    thresholds = get_thresholds(scores, num_valid_gt) if num_valid_gt else []
    pr = np.zeros((len(thresholds), 4))
    for f in frames:
        for t, thr in enumerate(thresholds):
            tp, fp, fn, sim, _ = compute_statistics(f["overlaps"], f["gt_flags"], f["dt_flags"], f["dt_scores"], f["gt_alpha"],
                                                    f["dt_alpha"], f.get("dontcare_overlaps"), metric, min_overlap,
                                                    thresh=thr, compute_fp=True, compute_aos=compute_aos)
            pr[t, 0] += tp
            pr[t, 1] += fp
            pr[t, 2] += fn
            if sim != -1:
                pr[t, 3] += sim
    precision, recall, aos = np.zeros(41), np.zeros(41), np.zeros(41)
    for i in range(len(thresholds)):
        recall[i] = pr[i, 0] / (pr[i, 0] + pr[i, 2])
        precision[i] = pr[i, 0] / (pr[i, 0] + pr[i, 1])
        if compute_aos:
            aos[i] = pr[i, 3] / (pr[i, 0] + pr[i, 1])
    for i in range(len(thresholds)):
        precision[i] = np.max(precision[i:])
        recall[i] = np.max(recall[i:])
        if compute_aos:
            aos[i] = np.max(aos[i:])
    return precision, recall, aos
