"""Score detections against a dataset split (what `mvfan evaluate` and validation run), through the dataset's entry."""

from __future__ import annotations

import sys
from typing import Dict, Optional, Sequence

from mvfan.config.dataset_names import resolve_protocol
from mvfan.data.dataset import RadarDataset
from mvfan.datasets import DATASETS, entry_of
from mvfan.errors import MvfanError, PathLike
from mvfan.eval.boxes import EvalBoxes
from mvfan.eval.detection_files import check_complete
from mvfan.eval.protocol import ProtocolResult
from mvfan.structures import Detections

__all__ = ["evaluate_detections", "evaluate_prediction_dir", "load_ground_truth"]


def _check_frames(pred_ids, split_ids, pred_dir: PathLike, split: str) -> tuple:
    """Detections may only name frames of the split; split frames without a file are left out."""
    known = set(split_ids)
    unknown = [f for f in pred_ids if f not in known]
    if unknown:
        raise MvfanError(
            f"{pred_dir}: {len(unknown)} detection files name frames that are not in split {split!r} "
            f"(no ground truth), e.g. {', '.join(unknown[:5])}"
        )
    absent = [f for f in split_ids if f not in set(pred_ids)]
    if absent:
        return (f"{len(absent)} of the {len(split_ids)} frames of split {split!r} have no detection file and are not "
                f"evaluated (the devkit evaluates the files present), e.g. {', '.join(absent[:3])}",)
    return ()


def load_ground_truth(dataset: str, data_root: PathLike, split: str, frame_ids=None,
                      protocol: Optional[str] = None) -> Dict[str, EvalBoxes]:
    """Ground truth of a split (or of some of its frames) in the evaluator's form."""
    protocol = resolve_protocol(dataset, protocol)
    entry = DATASETS[dataset]
    ds = entry.open(data_root, split)
    return entry.ground_truth(ds, ds.frame_ids if frame_ids is None else frame_ids, protocol)


def evaluate_prediction_dir(dataset: str, data_root: PathLike, pred_dir: PathLike, split: str = "val",
                            protocol: Optional[str] = None, warn=None) -> ProtocolResult:
    """Score the detection files of ``pred_dir`` with one of the dataset's protocols.

    Args:
        dataset: a key of :data:`mvfan.datasets.DATASETS`: ``"vod"`` (KITTI label files, camera
            frame) or ``"astyx"`` (JSON, radar frame).
        data_root: the dataset root holding the split list and the ground truth.
        pred_dir: one detection file per frame (docs/detection_files.md).
        split: the split whose ground truth is used; every detection file must name one of its frames.
        protocol: ``vod`` (default) or ``vod-devkit-1.0.3``; ``astyx`` (default) or ``astyx-rpfa``
            (:data:`mvfan.config.dataset_names.PROTOCOLS`, docs/evaluation.md).
        warn: called with each note (default: print to stderr).
    """
    warn = warn or (lambda text: print(f"mvfan evaluate: {text}", file=sys.stderr))
    protocol = resolve_protocol(dataset, protocol)
    check_complete(pred_dir)  # a folder an interrupted or failed run left half written
    entry = DATASETS[dataset]
    ds = entry.open(data_root, split)
    predictions = entry.read_detections(pred_dir)
    for note in _check_frames(list(predictions), ds.frame_ids, pred_dir, split):
        warn(note)
    return entry.score(ds, predictions, protocol)


def evaluate_detections(ds: RadarDataset, detections: Sequence[Detections], protocol: Optional[str] = None) -> ProtocolResult:
    """Score in-memory detections of frames of ``ds`` (a loader of :data:`mvfan.datasets.DATASETS`) with one of its protocols.

    The detections go through exactly the records their files would hold
    (:meth:`~mvfan.datasets.entry.DatasetEntry.detection_records`), so the figures equal those of
    writing the files and running :func:`evaluate_prediction_dir` on them. ``protocol`` as there
    (default: the dataset's default).
    """
    entry = entry_of(ds)
    protocol = resolve_protocol(entry.name, protocol)
    by_frame = {d.frame_id: d for d in detections}
    unknown = [f for f in by_frame if f not in set(ds.frame_ids)]
    if unknown:
        raise MvfanError(f"detections name {len(unknown)} frames that are not in the split, e.g. {', '.join(unknown[:3])}")
    records = {f: entry.detection_records(ds, d) for f, d in by_frame.items()}
    return entry.score(ds, records, protocol)
