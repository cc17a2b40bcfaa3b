"""Astyx HiRes2019's entry of :data:`mvfan.datasets.DATASETS`, and its ground truth for evaluation."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence

from mvfan.config.schema import DataConfig
from mvfan.data.dataset import Transform
from mvfan.datasets.astyx.detection_files import (
    ScoredAstyxObject, astyx_detection_records, read_astyx_dir, write_astyx_detection_file, write_astyx_detections,
)
from mvfan.datasets.astyx.loader import AstyxDataset, astyx_objects_to_boxes
from mvfan.datasets.astyx.protocol import astyx_eval_boxes, evaluate_astyx
from mvfan.datasets.astyx.rpfa import PROTOCOL_NAME as ASTYX_RPFA, evaluate_astyx_rpfa, rpfa_eval_boxes
from mvfan.datasets.entry import DatasetEntry
from mvfan.errors import MvfanError, PathLike
from mvfan.eval.boxes import EvalBoxes
from mvfan.eval.protocol import ProtocolResult
from mvfan.structures import Detections

__all__ = ["ASTYX", "AstyxEntry", "astyx_ground_truth"]


def astyx_ground_truth(ds: AstyxDataset, frame_ids: Iterable[str], protocol: str = "astyx") -> Dict[str, EvalBoxes]:
    """Ground truth of ``frame_ids`` as ``protocol`` (``astyx`` or ``astyx-rpfa``) sees it."""
    if protocol == ASTYX_RPFA:
        return {f: rpfa_eval_boxes(ds.load_objects(f), ds.load_calib(f)) for f in frame_ids}
    out = {}
    for f in frame_ids:
        objects = ds.load_objects(f)
        out[f] = astyx_eval_boxes([o.classname for o in objects], astyx_objects_to_boxes(objects),
                                  occlusion=[o.occlusion for o in objects])
    return out


@dataclass(frozen=True)
class AstyxEntry(DatasetEntry):
    """Astyx: the release's own JSON layout in the radar frame, scored by the ``astyx`` or ``astyx-rpfa`` protocol."""

    def open(self, root: PathLike, split: str, num_scans: int = 1) -> AstyxDataset:
        if num_scans != 1:
            raise MvfanError(f"--scans: Astyx has single scans only, got {num_scans}")
        return AstyxDataset(root, split)

    def from_config(self, data: DataConfig, root: PathLike, split: str, transforms: Optional[Transform],
                    seed: int) -> AstyxDataset:
        return AstyxDataset(root, split, classes=data.classes, point_features=data.point_features, transforms=transforms, seed=seed)

    def read_detections(self, directory: PathLike) -> Dict[str, List[ScoredAstyxObject]]:
        return read_astyx_dir(directory, require_score=True)

    def detection_records(self, ds: AstyxDataset, detections: Detections) -> List[ScoredAstyxObject]:
        return astyx_detection_records(detections)

    def write_detection_file(self, ds: AstyxDataset, path: PathLike, detections: Detections) -> None:
        write_astyx_detection_file(path, detections)

    def write_detections(self, ds: AstyxDataset, detections: Iterable[Detections], out_dir: PathLike) -> List[Path]:
        return write_astyx_detections(out_dir, detections, expected=len(ds))

    def ground_truth(self, ds: AstyxDataset, frame_ids: Sequence[str], protocol: str) -> Dict[str, EvalBoxes]:
        return astyx_ground_truth(ds, frame_ids, protocol)

    def score(self, ds: AstyxDataset, records: Dict[str, List[ScoredAstyxObject]], protocol: str) -> ProtocolResult:
        gt = astyx_ground_truth(ds, list(records), protocol)
        if protocol == ASTYX_RPFA:
            return evaluate_astyx_rpfa(gt, {f: rpfa_eval_boxes(objs, ds.load_calib(f)) for f, objs in records.items()})
        dt = {f: astyx_eval_boxes([o.classname for o in objs], astyx_objects_to_boxes(objs), scores=[o.score for o in objs])
              for f, objs in records.items()}
        return evaluate_astyx(gt, dt)


# The figure Astyx's papers lead with: Car 3D AP at the moderate level, AP|R11.
ASTYX = AstyxEntry(name="astyx", headline_metric="moderate.Car.3d.r11", detection_suffix=".json")
