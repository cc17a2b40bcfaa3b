"""VoD detection files: KITTI result files, camera frame (what the official VoD devkit and OpenPCDet read).

``<out>/<frame_id>.txt``, one line a detection, 16 single-space-separated fields::

    type -1 -1 alpha x1 y1 x2 y2 h w l x y z rotation_y score

truncation and occlusion are ``-1`` as in OpenPCDet's result files; ``(x, y, z)`` is the bottom
centre; ``x1 y1 x2 y2`` the 8 projected corners' min/max clipped to the image. A frame without
detections gets an empty file: the devkit takes its frame set from the files present.
docs/detection_files.md gives the format field by field; the folder handling is shared
(:mod:`mvfan.eval.detection_files`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Dict, Iterable, List, Optional, Sequence

from mvfan.data.kitti_format import DONTCARE, KittiObject, VodCalibration, parse_label_line, radar_to_camera_boxes, read_text
from mvfan.errors import DataFormatError, MvfanError, PathLike
from mvfan.eval.detection_files import (
    UNKNOWN, detection_boxes64, detection_frame_paths, detection_scores64, write_detection_folder, write_detection_text,
)
from mvfan.structures import Detections

__all__ = ["read_kitti_dir", "vod_detection_objects", "vod_detection_records", "write_vod_detection_file", "write_vod_detections"]


def vod_detection_objects(detections: Detections, calib: VodCalibration) -> List[KittiObject]:
    """The detections as KITTI camera-frame objects (truncation and occlusion -1, the score set)."""
    names = detections.class_names
    for name in set(names):
        if not name or any(c.isspace() for c in name):
            raise MvfanError(f"detections {detections.frame_id}: class name {name!r} cannot be a KITTI label type (no spaces)")
    cam = radar_to_camera_boxes(detection_boxes64(detections), calib)
    scores = detection_scores64(detections)
    return [
        KittiObject(
            type=names[i], f2=str(UNKNOWN), occluded=UNKNOWN, alpha=float(cam.alpha[i]),
            bbox=tuple(float(v) for v in cam.bbox[i]), h=float(cam.hwl[i, 0]), w=float(cam.hwl[i, 1]),
            l=float(cam.hwl[i, 2]), location=tuple(float(v) for v in cam.location[i]),
            rotation_y=float(cam.rotation_y[i]), score=scores[i],
        )
        for i in range(len(detections))
    ]


def vod_detection_records(detections: Detections, calib: VodCalibration) -> List[KittiObject]:
    """The objects a reader gets back from this frame's KITTI file: the values as written (rounded).

    Evaluating these in memory gives exactly the figures of evaluating the written files.
    """
    where = Path(f"<detections {detections.frame_id}.txt>")
    return [parse_label_line(obj.format(), where, i + 1, allow_unknown_occlusion=True)
            for i, obj in enumerate(vod_detection_objects(detections, calib))]


def write_vod_detection_file(path: PathLike, detections: Detections, calib: VodCalibration) -> None:
    """Write one frame's KITTI result file (empty for no detections), atomically."""
    text = "".join(obj.format() + "\n" for obj in vod_detection_objects(detections, calib))
    write_detection_text(Path(path), text)


def write_vod_detections(out_dir: PathLike, detections: Iterable[Detections],
                         calib_for: Callable[[str], VodCalibration], expected: Optional[int] = None) -> List[Path]:
    """Write ``<out_dir>/<frame_id>.txt`` for every frame; returns the paths in input order.

    ``calib_for(frame_id)`` gives the frame's calibration (e.g. ``VodDataset.load_calib``). Files of
    other frames already in ``out_dir`` are left alone (and would join the devkit's frame set).
    While it writes, ``out_dir/INCOMPLETE`` marks the folder (:func:`writing_detection_folder`);
    ``expected`` (the number of frames, when known) goes into that marker.
    """
    return write_detection_folder(out_dir, detections, ".txt", lambda p, d: write_vod_detection_file(p, d, calib_for(d.frame_id)), expected)


def read_kitti_dir(directory: PathLike, frame_ids: Optional[Sequence[str]] = None,
                   require_score: bool = True) -> Dict[str, List[KittiObject]]:
    """Parse a folder of KITTI label / result files: ``{frame_id: objects}``.

    Reads every ``*.txt`` (sorted by id) or exactly ``frame_ids`` (in that order). With
    ``require_score`` (detection files) every line needs the 16th field and may write occlusion
    -1; otherwise 15 or 16 fields and occlusion 0-3 (ground truth). ``DontCare`` rows are read as
    the official code reads them (:func:`mvfan.data.kitti_format.parse_label_line`), in both. Raises DataFormatError naming
    file, line and field; a missing folder, one without ``.txt`` files, or listed frames without a
    file are errors too.
    """
    paths = detection_frame_paths(directory, frame_ids, ".txt", "KITTI label/detection")
    return {frame_id: _read_kitti_file(path, require_score) for frame_id, path in paths.items()}


def _read_kitti_file(path: Path, require_score: bool) -> List[KittiObject]:
    objects = []
    for number, raw in enumerate(read_text(path).splitlines(), start=1):
        if not raw.strip():
            continue
        if require_score and len(raw.split()) == 15 and raw.split()[0] != DONTCARE:
            raise DataFormatError(path, "missing the score (field 16): every detection line needs 16 fields "
                                  "(type trunc occ alpha x1 y1 x2 y2 h w l x y z rotation_y score)", line=number, field="score")
        objects.append(parse_label_line(raw, path, number, allow_unknown_occlusion=require_score))
    return objects
