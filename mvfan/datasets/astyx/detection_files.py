"""Astyx detection files: the dataset's own ground-truth layout (``groundtruth_obj3d``), radar frame.

Astyx has no KITTI camera convention, so its detections keep the release's layout, one
``<frame_id>.json`` a frame::

    {"objects": [{"classname": "Car", "center3d": [x, y, z], "dimension3d": [l, w, h],
                  "orientation_quat": [w, 0, 0, z], "score": s}, ...]}

with the yaw-only quaternion ``[cos(yaw/2), 0, 0, sin(yaw/2)]``, the exact inverse of
:func:`mvfan.datasets.astyx.loader.quaternion_to_yaw`. docs/detection_files.md gives the format
field by field; the folder handling is shared (:mod:`mvfan.eval.detection_files`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence

from mvfan.datasets.astyx.loader import ASTYX_CLASSES, AstyxObject, json_number, parse_astyx_object, read_json
from mvfan.errors import DataFormatError, MvfanError, PathLike
from mvfan.eval.detection_files import (
    UNKNOWN, detection_boxes64, detection_frame_paths, detection_scores64, write_detection_folder, write_detection_text,
)
from mvfan.structures import Detections

__all__ = [
    "ScoredAstyxObject", "astyx_detection_json", "astyx_detection_records", "read_astyx_dir", "write_astyx_detection_file",
    "write_astyx_detections", "yaw_to_quaternion",
]


@dataclasses.dataclass(frozen=True)
class ScoredAstyxObject(AstyxObject):
    """An Astyx object with its ``score`` (None when a ground-truth file was read without one).

    In detection files ``occlusion`` is usually absent; it is then -1 (unknown), as are
    ``label_certainty`` (None), ``measured_by`` ({}) and ``object_id`` (None).
    """

    score: Optional[float]


def yaw_to_quaternion(yaw: float) -> List[float]:
    """``[w, x, y, z]`` of a rotation by ``yaw`` about +z: ``quaternion_to_yaw`` gives ``yaw`` back."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def astyx_detection_json(detections: Detections) -> str:
    """The Astyx detection file text of one frame (``{"objects": [...]}``)."""
    names = detections.class_names
    for name in set(names):
        if name not in ASTYX_CLASSES:
            raise MvfanError(f"detections {detections.frame_id}: class {name!r} is not an Astyx class ({', '.join(ASTYX_CLASSES)})")
    objects = [
        {"classname": names[i], "center3d": [float(v) for v in box[0:3]], "dimension3d": [float(v) for v in box[3:6]],
         "orientation_quat": yaw_to_quaternion(float(box[6])), "score": score}
        for i, (box, score) in enumerate(zip(detection_boxes64(detections), detection_scores64(detections)))
    ]
    if not objects:
        return '{"objects": []}\n'
    # One object a line: readable, and still one JSON document.
    return '{"objects": [\n' + ",\n".join(json.dumps(o, sort_keys=True) for o in objects) + "\n]}\n"


def astyx_detection_records(detections: Detections) -> List[ScoredAstyxObject]:
    """The objects a reader gets back from this frame's Astyx JSON file (as written)."""
    where = Path(f"<detections {detections.frame_id}.json>")
    return [_scored_object(obj, where, i, True) for i, obj in enumerate(json.loads(astyx_detection_json(detections))["objects"])]


def write_astyx_detection_file(path: PathLike, detections: Detections) -> None:
    """Write one frame's Astyx detection JSON (``{"objects": []}`` for none), atomically."""
    write_detection_text(Path(path), astyx_detection_json(detections))


def write_astyx_detections(out_dir: PathLike, detections: Iterable[Detections], expected: Optional[int] = None) -> List[Path]:
    """Write ``<out_dir>/<frame_id>.json`` for every frame; returns the paths in input order (marked as for VoD)."""
    return write_detection_folder(out_dir, detections, ".json", write_astyx_detection_file, expected)


def read_astyx_dir(directory: PathLike, frame_ids: Optional[Sequence[str]] = None,
                   require_score: bool = True) -> Dict[str, List[ScoredAstyxObject]]:
    """Parse a folder of Astyx detection (or ``groundtruth_obj3d``) JSON files: ``{frame_id: objects}``.

    Every ``*.json`` (sorted by id) or exactly ``frame_ids``. With ``require_score`` every object
    needs a finite numeric ``score``. Errors are DataFormatErrors naming the file and the object.
    """
    paths = detection_frame_paths(directory, frame_ids, ".json", "Astyx detection")
    return {frame_id: _read_astyx_file(path, require_score) for frame_id, path in paths.items()}


def _read_astyx_file(path: Path, require_score: bool) -> List[ScoredAstyxObject]:
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("objects"), list):
        raise DataFormatError(path, "expected a JSON object with an 'objects' list", field="objects")
    return [_scored_object(obj, path, i, require_score) for i, obj in enumerate(data["objects"])]


def _scored_object(obj: Any, path: Path, index: int, require_score: bool) -> ScoredAstyxObject:
    where = f"objects[{index}]"
    if not isinstance(obj, dict):
        raise DataFormatError(path, f"{where}: expected an object, got {type(obj).__name__}")
    # Detection files carry no occlusion: parse with a placeholder level, then mark it unknown.
    parsed = parse_astyx_object(obj if "occlusion" in obj else {**obj, "occlusion": 0}, path, index)
    occlusion = parsed.occlusion if "occlusion" in obj else UNKNOWN
    score = json_number(obj.get("score"))
    if require_score and score is None:
        problem = "missing key 'score'" if "score" not in obj else f"expected a finite number as score, got {obj['score']!r}"[:200]
        raise DataFormatError(path, f"{where}: {problem}", field="score")
    values = {f.name: getattr(parsed, f.name) for f in dataclasses.fields(AstyxObject)}
    values["occlusion"] = occlusion
    return ScoredAstyxObject(**values, score=score)
