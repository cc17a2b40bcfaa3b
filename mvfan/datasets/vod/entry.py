"""View-of-Delft's entry of :data:`mvfan.datasets.DATASETS`, and its ground truth for evaluation."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence

from mvfan.config.schema import DataConfig
from mvfan.data.dataset import Transform
from mvfan.data.kitti_format import KittiObject
from mvfan.datasets.entry import DatasetEntry
from mvfan.datasets.vod.detection_files import read_kitti_dir, vod_detection_records, write_vod_detection_file, write_vod_detections
from mvfan.datasets.vod.loader import VodDataset
from mvfan.datasets.vod.protocol import PROTOCOL_DEVKIT_1_0_3, evaluate_vod
from mvfan.errors import PathLike
from mvfan.eval.boxes import EvalBoxes
from mvfan.eval.protocol import ProtocolResult
from mvfan.structures import Detections

__all__ = ["VOD", "VodEntry", "vod_ground_truth"]


def vod_ground_truth(ds: VodDataset, frame_ids: Iterable[str]) -> Dict[str, EvalBoxes]:
    """The label files as the evaluator reads them, DontCare rows included (they absorb 2D false positives)."""
    return {f: EvalBoxes.from_kitti(ds.load_labels(f, keep_dontcare=True)) for f in frame_ids}


@dataclass(frozen=True)
class VodEntry(DatasetEntry):
    """VoD: KITTI label and result files in the camera frame, scored by the VoD devkit's protocols."""

    def open(self, root: PathLike, split: str, num_scans: int = 1) -> VodDataset:
        return VodDataset(root, split, num_scans=num_scans)

    def from_config(self, data: DataConfig, root: PathLike, split: str, transforms: Optional[Transform],
                    seed: int) -> VodDataset:
        return VodDataset(
            root, split, num_scans=data.num_scans, classes=data.classes, point_features=data.point_features,
            camera_view_filter=data.camera_view_filter, transforms=transforms, seed=seed,
        )

    def read_detections(self, directory: PathLike) -> Dict[str, List[KittiObject]]:
        return read_kitti_dir(directory, require_score=True)

    def detection_records(self, ds: VodDataset, detections: Detections) -> List[KittiObject]:
        return vod_detection_records(detections, ds.load_calib(detections.frame_id))

    def write_detection_file(self, ds: VodDataset, path: PathLike, detections: Detections) -> None:
        write_vod_detection_file(path, detections, ds.load_calib(detections.frame_id))

    def write_detections(self, ds: VodDataset, detections: Iterable[Detections], out_dir: PathLike) -> List[Path]:
        return write_vod_detections(out_dir, detections, ds.load_calib, expected=len(ds))

    def ground_truth(self, ds: VodDataset, frame_ids: Sequence[str], protocol: str) -> Dict[str, EvalBoxes]:
        return vod_ground_truth(ds, frame_ids)  # both protocols read the labels alike

    def score(self, ds: VodDataset, records: Dict[str, List[KittiObject]], protocol: str) -> ProtocolResult:
        dt = {f: EvalBoxes.from_kitti(objs) for f, objs in records.items()}
        return evaluate_vod(vod_ground_truth(ds, list(records)), dt, devkit_1_0_3=protocol == PROTOCOL_DEVKIT_1_0_3)


# The figure VoD's papers lead with: 3D mAP over the entire annotated area, AP|R11.
VOD = VodEntry(name="vod", headline_metric="entire_area.mAP.3d.r11", detection_suffix=".txt")
