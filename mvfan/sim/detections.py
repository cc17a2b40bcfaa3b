"""Perturbed ground truth as detection files: a stand-in detector for testing the evaluation path.

Each ground-truth object of a detection class is kept with probability ``1 - miss_rate`` and
jittered (centre, size, yaw); its score falls with the jitter through the 3D IoU of the jittered
box with its ground truth, plus noise. False positives (a Poisson number a frame) are boxes of
the detection classes at random places in the detection range, with lower scores. The files are
written in the dataset's detection-file format (its entry of :data:`mvfan.datasets.DATASETS`); everything is seeded per frame id, so
a frame's detections do not depend on which other frames the split holds.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import List, Sequence, Tuple

import numpy as np
import torch
from tqdm import tqdm

from mvfan.data.dataset import RadarDataset, labels_for
from mvfan.datasets import DATASETS
from mvfan.errors import MvfanError, PathLike
from mvfan.eval.detection_files import make_detection_folder, writing_detection_folder
from mvfan.ops.iou import boxes3d_iou_pairwise
from mvfan.sim.dataset import detection_range_m, in_detection_view
from mvfan.sim.profiles import PROFILES
from mvfan.structures import Boxes3D, Detections

# Score model: logit = TP_LOGIT_AT_HALF + TP_LOGIT_SLOPE * (IoU3D - 0.5) + SCORE_NOISE * N(0, 1) for
# kept objects; FP_LOGIT_MEAN + FP_LOGIT_STD * N(0, 1) for false positives. With the default jitter
# a car (IoU ~0.75) scores ~0.88, a pedestrian (IoU ~0.3) ~0.55, a false positive ~0.27 (median).
TP_LOGIT_AT_HALF = 1.0
TP_LOGIT_SLOPE = 4.0
SCORE_NOISE = 0.5
FP_LOGIT_MEAN, FP_LOGIT_STD = -1.0, 0.7
FP_SIZE_SIGMA = 0.1  # log-normal spread of false-positive sizes around the class mean
SCORE_EPS = 1e-6  # scores stay inside (0, 1) once written with 6 decimals
_CANDIDATES_PER_FP = 64  # rejection sampling of false-positive positions inside the detection view
_MIN_BOXES_FOR_PLANE = 10


@dataclass(frozen=True)
class PerturbedDetectionsSummary:
    """What :func:`write_perturbed_detections` wrote."""

    fmt: str
    split: str
    seed: int
    frames: int
    detections: int
    kept: int
    missed: int
    false_positives: int
    out_dir: str

    def format(self) -> str:
        return (f"wrote {self.frames} {self.fmt} detection files ({self.split}, seed {self.seed}): {self.detections} detections "
                f"({self.kept} of {self.kept + self.missed} ground-truth objects kept, {self.false_positives} false positives) "
                f"-> {self.out_dir}")


@dataclass(frozen=True)
class _FrameTruth:
    frame_id: str
    boxes: np.ndarray  # (M, 7) float64 radar boxes
    labels: np.ndarray  # (M,) int64 detection-class index, -1 other classes


@dataclass(frozen=True)
class _Noise:
    miss_rate: float
    false_positives_per_frame: float
    center_sigma_m: float
    yaw_sigma_rad: float
    size_sigma: float

    def __post_init__(self) -> None:
        if not 0.0 <= self.miss_rate <= 1.0:
            raise MvfanError(f"miss_rate: expected a value in [0, 1], got {self.miss_rate}")
        for name in ("false_positives_per_frame", "center_sigma_m", "yaw_sigma_rad", "size_sigma"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise MvfanError(f"{name}: expected a finite value >= 0, got {value}")


def write_perturbed_detections(
    fmt: str, data_root: PathLike, split: str, out_dir: PathLike, seed: int = 0, miss_rate: float = 0.1,
    false_positives_per_frame: float = 1.0, center_sigma_m: float = 0.2, yaw_sigma_rad: float = 0.05,
    size_sigma: float = 0.05, progress: bool = True, overwrite: bool = False,
) -> PerturbedDetectionsSummary:
    """Write one detection file per frame of ``split`` (``vod``: KITTI ``.txt``, ``astyx``: ``.json``).

    Ground truth comes from the dataset loaders (real or simulated data). Centres are jittered by
    N(0, center_sigma_m) per axis, sizes by a factor exp(N(0, size_sigma)) per axis, yaw by
    N(0, yaw_sigma_rad). Refuses a non-empty ``out_dir`` unless ``overwrite`` (stale files of
    other frames would join the evaluated frame set). Deterministic for a seed.
    """
    if fmt not in DATASETS:
        raise MvfanError(f"format: expected {' or '.join(repr(name) for name in DATASETS)}, got {fmt!r}")
    noise = _Noise(miss_rate, false_positives_per_frame, center_sigma_m, yaw_sigma_rad, size_sigma)
    entry = DATASETS[fmt]
    ds = entry.open(data_root, split)
    classes, truths = _load_split(ds)
    out = _prepare(Path(out_dir), overwrite)
    ground = _ground_plane(fmt, truths)
    kept = missed = false_pos = total = written = 0
    # out/INCOMPLETE marks the folder until its last file is written (evaluate refuses it meanwhile).
    with writing_detection_folder(out, lambda: written, len(truths)):
        for truth in tqdm(truths, desc=f"detections {fmt}", unit="frame", disable=not progress):
            rng = np.random.default_rng([seed, zlib.crc32(truth.frame_id.encode("utf-8"))])
            det, n_kept, n_fp = _perturb(fmt, truth, classes, noise, ground, rng)
            entry.write_detection_file(ds, out / f"{truth.frame_id}{entry.detection_suffix}", det)
            written += 1
            kept, false_pos, total = kept + n_kept, false_pos + n_fp, total + len(det)
            missed += int((truth.labels >= 0).sum()) - n_kept
    return PerturbedDetectionsSummary(fmt, split, seed, len(truths), total, kept, missed, false_pos, str(out))


def _load_split(ds: RadarDataset) -> Tuple[Tuple[str, ...], List[_FrameTruth]]:
    """Boxes and labels (of the dataset's detection classes) of every frame; points are not read."""
    truths = []
    for frame_id in ds.frame_ids:
        boxes, names = ds.load_boxes(frame_id)
        truths.append(_FrameTruth(frame_id, boxes, labels_for(names, ds.classes).numpy()))
    return ds.classes, truths


def _prepare(out: Path, overwrite: bool) -> Path:
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise MvfanError(f"detection folder {out}: exists and is not empty (pass overwrite=True to write into it)")
    return make_detection_folder(out)


def _ground_plane(fmt: str, truths: Sequence[_FrameTruth]) -> np.ndarray:
    """(3,) ``a, b, c`` of the road z = a + b x + c y under the boxes' bottoms (least squares over the
    split's ground truth; a flat road at the simulator's sensor height when there are few boxes)."""
    boxes = np.concatenate([t.boxes for t in truths], axis=0) if truths else np.zeros((0, 7))
    bottom = boxes[:, 2] - boxes[:, 5] / 2
    if len(boxes) >= _MIN_BOXES_FOR_PLANE:
        design = np.column_stack([np.ones(len(boxes)), boxes[:, 0], boxes[:, 1]])
        return np.linalg.lstsq(design, bottom, rcond=None)[0]
    height = PROFILES[fmt].sensor.height_m
    return np.array([float(np.median(bottom)) if len(boxes) else -height, 0.0, 0.0])


def _sigmoid(logit: np.ndarray) -> np.ndarray:
    return np.clip(1.0 / (1.0 + np.exp(-logit)), SCORE_EPS, 1.0 - SCORE_EPS)


def _perturb(fmt: str, truth: _FrameTruth, classes: Tuple[str, ...], noise: _Noise, ground: np.ndarray,
             rng: np.random.Generator) -> Tuple[Detections, int, int]:
    """One frame's detections (sorted by score, highest first), the kept count and the FP count."""
    candidates = np.nonzero(truth.labels >= 0)[0]
    keep = candidates[rng.random(len(candidates)) >= noise.miss_rate]
    gt = truth.boxes[keep]  # (K, 7)
    boxes = gt.copy()
    boxes[:, 0:3] += rng.normal(0.0, noise.center_sigma_m, (len(keep), 3))
    boxes[:, 3:6] *= np.exp(rng.normal(0.0, noise.size_sigma, (len(keep), 3)))
    boxes[:, 6] += rng.normal(0.0, noise.yaw_sigma_rad, len(keep))
    iou = boxes3d_iou_pairwise(torch.from_numpy(boxes), torch.from_numpy(gt)).numpy()  # (K,)
    tp_scores = _sigmoid(TP_LOGIT_AT_HALF + TP_LOGIT_SLOPE * (iou - 0.5) + SCORE_NOISE * rng.standard_normal(len(keep)))
    fp_boxes, fp_labels = _false_positives(fmt, classes, noise.false_positives_per_frame, ground, rng)
    fp_scores = _sigmoid(FP_LOGIT_MEAN + FP_LOGIT_STD * rng.standard_normal(len(fp_boxes)))
    all_boxes = np.concatenate([boxes, fp_boxes], axis=0)
    scores = np.concatenate([tp_scores, fp_scores])
    labels = np.concatenate([truth.labels[keep], fp_labels]).astype(np.int64)
    order = np.argsort(-scores, kind="stable")
    det = Detections(truth.frame_id, Boxes3D(torch.from_numpy(all_boxes[order])), torch.from_numpy(scores[order]),
                     torch.from_numpy(labels[order]), classes)
    return det, len(keep), len(fp_boxes)


def _false_positives(fmt: str, classes: Tuple[str, ...], rate: float, ground: np.ndarray,
                     rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
    """(F, 7) boxes and (F,) labels: class-mean sizes on the road, centres inside the detection view
    (the config's point range; for VoD also the camera image). Yaw uniform."""
    n = int(rng.poisson(rate))
    if n == 0:
        return np.zeros((0, 7)), np.zeros(0, dtype=np.int64)
    table = PROFILES[fmt].actors
    labels = rng.integers(0, len(classes), n)
    mean = np.array([table[classes[c]][1][0] for c in labels], dtype=np.float64)  # (F, 3) l, w, h
    size = mean * np.exp(rng.normal(0.0, FP_SIZE_SIGMA, (n, 3)))
    x0, y0, _, x1, y1, _ = detection_range_m(fmt)
    xy = rng.uniform([x0, y0], [x1, y1], (n, _CANDIDATES_PER_FP, 2))  # (F, C, 2)
    z = ground[0] + ground[1] * xy[..., 0] + ground[2] * xy[..., 1] + size[:, None, 2] / 2  # (F, C)
    centres = np.concatenate([xy, z[..., None]], axis=-1)  # (F, C, 3)
    valid = in_detection_view(fmt, centres.reshape(-1, 3)).reshape(n, _CANDIDATES_PER_FP)
    first = valid.argmax(axis=1)  # first valid candidate of each false positive
    found = valid[np.arange(n), first]
    yaw = rng.uniform(-math.pi, math.pi, n)
    boxes = np.column_stack([centres[np.arange(n), first], size, yaw])
    return boxes[found], labels[found].astype(np.int64)
