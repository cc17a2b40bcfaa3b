"""Evaluate a folder of detection files against a dataset split (what `mvfan evaluate` runs)."""

from __future__ import annotations

import sys
from typing import Dict, Optional, Sequence

from mvfan.config.protocols import resolve_protocol
from mvfan.data.astyx import AstyxDataset, astyx_objects_to_boxes
from mvfan.data.vod import VodDataset
from mvfan.errors import MvfanError, PathLike
from mvfan.eval.astyx import astyx_eval_boxes, evaluate_astyx
from mvfan.eval.astyx_rpfa import PROTOCOL_NAME as ASTYX_RPFA, evaluate_astyx_rpfa, rpfa_eval_boxes
from mvfan.eval.boxes import EvalBoxes
from mvfan.eval.detection_files import astyx_detection_records, check_complete, read_astyx_dir, read_kitti_dir, vod_detection_records
from mvfan.eval.protocol import ProtocolResult
from mvfan.eval.vod import PROTOCOL_DEVKIT_1_0_3, evaluate_vod
from mvfan.structures import Detections

__all__ = ["astyx_ground_truth", "evaluate_detections", "evaluate_prediction_dir", "load_ground_truth", "vod_ground_truth"]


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


def vod_ground_truth(ds: VodDataset, frame_ids) -> Dict[str, EvalBoxes]:
    """The label files as the evaluator reads them, DontCare rows included (they absorb 2D false positives)."""
    return {f: EvalBoxes.from_kitti(ds.load_labels(f, keep_dontcare=True)) for f in frame_ids}


def astyx_ground_truth(ds: AstyxDataset, frame_ids, protocol: str = "astyx") -> Dict[str, EvalBoxes]:
    """Ground truth of ``frame_ids`` as ``protocol`` (``astyx`` or ``astyx-rpfa``) sees it."""
    if protocol == ASTYX_RPFA:
        return {f: rpfa_eval_boxes(ds.load_objects(f), ds.load_calib(f)) for f in frame_ids}
    out = {}
    for f in frame_ids:
        objects = ds.load_objects(f)
        out[f] = astyx_eval_boxes([o.classname for o in objects], astyx_objects_to_boxes(objects),
                                  occlusion=[o.occlusion for o in objects])
    return out


def load_ground_truth(dataset: str, data_root: PathLike, split: str, frame_ids=None,
                      protocol: Optional[str] = None) -> Dict[str, EvalBoxes]:
    """Ground truth of a split (or of some of its frames) in the evaluator's form."""
    protocol = resolve_protocol(dataset, protocol)
    if dataset == "vod":
        ds = VodDataset(data_root, split)
        return vod_ground_truth(ds, ds.frame_ids if frame_ids is None else frame_ids)
    ds = AstyxDataset(data_root, split)
    return astyx_ground_truth(ds, ds.frame_ids if frame_ids is None else frame_ids, protocol)


def evaluate_prediction_dir(dataset: str, data_root: PathLike, pred_dir: PathLike, split: str = "val",
                            protocol: Optional[str] = None, warn=None) -> ProtocolResult:
    """Score the detection files of ``pred_dir`` with one of the dataset's protocols.

    Args:
        dataset: ``"vod"`` (KITTI label files, camera frame) or ``"astyx"`` (JSON, radar frame).
        data_root: the dataset root holding the split list and the ground truth.
        pred_dir: one detection file per frame (docs/detection_files.md).
        split: the split whose ground truth is used; every detection file must name one of its frames.
        protocol: ``vod`` (default) or ``vod-devkit-1.0.3``; ``astyx`` (default) or ``astyx-rpfa``
            (:data:`mvfan.eval.protocol.PROTOCOLS`, docs/evaluation.md).
        warn: called with each note (default: print to stderr).
    """
    warn = warn or (lambda text: print(f"mvfan evaluate: {text}", file=sys.stderr))
    protocol = resolve_protocol(dataset, protocol)
    check_complete(pred_dir)  # a folder an interrupted or failed run left half written
    ds = VodDataset(data_root, split) if dataset == "vod" else AstyxDataset(data_root, split)
    read = read_kitti_dir if dataset == "vod" else read_astyx_dir
    predictions = read(pred_dir, require_score=True)
    for note in _check_frames(list(predictions), ds.frame_ids, pred_dir, split):
        warn(note)
    return _score_records(ds, predictions, protocol)


def evaluate_detections(ds, detections: Sequence[Detections], protocol: Optional[str] = None) -> ProtocolResult:
    """Score in-memory detections of frames of ``ds`` (a VodDataset or AstyxDataset) with one of its protocols.

    The detections go through exactly the records their files would hold
    (:func:`mvfan.eval.detection_files.vod_detection_records` / ``astyx_detection_records``), so the
    figures equal those of writing the files and running :func:`evaluate_prediction_dir` on them.
    ``protocol`` as there (default: the dataset's default).
    """
    protocol = resolve_protocol("vod" if isinstance(ds, VodDataset) else "astyx", protocol)
    by_frame = {d.frame_id: d for d in detections}
    unknown = [f for f in by_frame if f not in set(ds.frame_ids)]
    if unknown:
        raise MvfanError(f"detections name {len(unknown)} frames that are not in the split, e.g. {', '.join(unknown[:3])}")
    if isinstance(ds, VodDataset):
        records = {f: vod_detection_records(d, ds.load_calib(f)) for f, d in by_frame.items()}
    else:
        records = {f: astyx_detection_records(d) for f, d in by_frame.items()}
    return _score_records(ds, records, protocol)


def _score_records(ds, records: Dict[str, list], protocol: str) -> ProtocolResult:
    """Score detection records of frames of ``ds``: KITTI objects (VoD) or scored Astyx objects, as files hold them."""
    ids = list(records)
    if isinstance(ds, VodDataset):
        dt = {f: EvalBoxes.from_kitti(objs) for f, objs in records.items()}
        return evaluate_vod(vod_ground_truth(ds, ids), dt, devkit_1_0_3=protocol == PROTOCOL_DEVKIT_1_0_3)
    gt = astyx_ground_truth(ds, ids, protocol)
    if protocol == ASTYX_RPFA:
        return evaluate_astyx_rpfa(gt, {f: rpfa_eval_boxes(objs, ds.load_calib(f)) for f, objs in records.items()})
    dt = {f: astyx_eval_boxes([o.classname for o in objs], astyx_objects_to_boxes(objs), scores=[o.score for o in objs])
          for f, objs in records.items()}
    return evaluate_astyx(gt, dt)
