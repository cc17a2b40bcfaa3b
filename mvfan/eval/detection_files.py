"""Detection files on disk: KITTI result files for View-of-Delft, ground-truth-style JSON for Astyx.

VoD / KITTI (what the official VoD devkit and OpenPCDet read): ``<out>/<frame_id>.txt``, one line
a detection, 16 single-space-separated fields, camera frame::

    type -1 -1 alpha x1 y1 x2 y2 h w l x y z rotation_y score

truncation and occlusion are ``-1`` as in OpenPCDet's result files; ``(x, y, z)`` is the bottom
centre; ``x1 y1 x2 y2`` the 8 projected corners' min/max clipped to the image. A frame without
detections gets an empty file: the devkit takes its frame set from the files present.

Astyx has no KITTI camera convention, so its detections keep the dataset's own layout
(``groundtruth_obj3d``), radar frame, one ``<frame_id>.json`` a frame::

    {"objects": [{"classname": "Car", "center3d": [x, y, z], "dimension3d": [l, w, h],
                  "orientation_quat": [w, 0, 0, z], "score": s}, ...]}

with the yaw-only quaternion ``[cos(yaw/2), 0, 0, sin(yaw/2)]``, the exact inverse of
:func:`mvfan.data.astyx.quaternion_to_yaw`. docs/detection_files.md gives both formats field by field.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Sequence

import numpy as np

from mvfan.data.astyx import ASTYX_CLASSES, AstyxObject, json_number, parse_astyx_object, read_json
from mvfan.data.dataset import is_frame_id
from mvfan.data.kitti_format import DONTCARE, KittiObject, VodCalibration, parse_label_line, radar_to_camera_boxes, read_text
from mvfan.errors import DataFormatError, MvfanError, PathLike
from mvfan.io import write_atomic, write_output
from mvfan.reliability import Interrupted
from mvfan.structures import Detections

__all__ = [
    "INCOMPLETE", "ScoredAstyxObject", "astyx_detection_json", "astyx_detection_records", "check_complete", "frame_file",
    "read_astyx_dir", "read_kitti_dir", "vod_detection_objects", "vod_detection_records", "write_astyx_detection_file", "write_astyx_detections",
    "write_vod_detection_file", "write_vod_detections", "writing_detection_folder", "yaw_to_quaternion",
]

UNKNOWN = -1  # truncation / occlusion of a detection: KITTI and OpenPCDet result files write -1


def frame_file(out_dir: PathLike, frame_id: str, suffix: str, what: str = "detections") -> Path:
    """``<out_dir>/<frame_id><suffix>``, refusing a frame id that is not a plain file name.

    Frame ids come from split lists and other files a user may not have written: ``../x``, an
    absolute path, a separator or a newline must never let a writer leave ``out_dir``.
    """
    if not is_frame_id(frame_id):
        raise MvfanError(f"{what}: frame id {frame_id!r:.80} cannot be a file name (letters, digits, '_' or '-' only)")
    return Path(out_dir) / f"{frame_id}{suffix}"


def _boxes64(detections: Detections) -> np.ndarray:
    """(N, 7) float64 radar boxes of the detections."""
    return detections.boxes.tensor.detach().to("cpu").double().numpy().reshape(-1, 7)


def _scores64(detections: Detections) -> List[float]:
    return [float(s) for s in detections.scores.detach().to("cpu").double().tolist()]


# --------------------------------------------------------------------------- VoD / KITTI


def vod_detection_objects(detections: Detections, calib: VodCalibration) -> List[KittiObject]:
    """The detections as KITTI camera-frame objects (truncation and occlusion -1, the score set)."""
    names = detections.class_names
    for name in set(names):
        if not name or any(c.isspace() for c in name):
            raise MvfanError(f"detections {detections.frame_id}: class name {name!r} cannot be a KITTI label type (no spaces)")
    cam = radar_to_camera_boxes(_boxes64(detections), calib)
    scores = _scores64(detections)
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
    _write(Path(path), text)


def write_vod_detections(out_dir: PathLike, detections: Iterable[Detections],
                         calib_for: Callable[[str], VodCalibration], expected: Optional[int] = None) -> List[Path]:
    """Write ``<out_dir>/<frame_id>.txt`` for every frame; returns the paths in input order.

    ``calib_for(frame_id)`` gives the frame's calibration (e.g. ``VodDataset.load_calib``). Files of
    other frames already in ``out_dir`` are left alone (and would join the devkit's frame set).
    While it writes, ``out_dir/INCOMPLETE`` marks the folder (:func:`writing_detection_folder`);
    ``expected`` (the number of frames, when known) goes into that marker.
    """
    return _write_all(out_dir, detections, ".txt", lambda p, d: write_vod_detection_file(p, d, calib_for(d.frame_id)), expected)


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
    paths = _frame_paths(directory, frame_ids, ".txt", "KITTI label/detection")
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


# --------------------------------------------------------------------------- Astyx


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
        for i, (box, score) in enumerate(zip(_boxes64(detections), _scores64(detections)))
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
    _write(Path(path), astyx_detection_json(detections))


def write_astyx_detections(out_dir: PathLike, detections: Iterable[Detections], expected: Optional[int] = None) -> List[Path]:
    """Write ``<out_dir>/<frame_id>.json`` for every frame; returns the paths in input order (marked as for VoD)."""
    return _write_all(out_dir, detections, ".json", write_astyx_detection_file, expected)


def read_astyx_dir(directory: PathLike, frame_ids: Optional[Sequence[str]] = None,
                   require_score: bool = True) -> Dict[str, List[ScoredAstyxObject]]:
    """Parse a folder of Astyx detection (or ``groundtruth_obj3d``) JSON files: ``{frame_id: objects}``.

    Every ``*.json`` (sorted by id) or exactly ``frame_ids``. With ``require_score`` every object
    needs a finite numeric ``score``. Errors are DataFormatErrors naming the file and the object.
    """
    paths = _frame_paths(directory, frame_ids, ".json", "Astyx detection")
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


# --------------------------------------------------------------------------- shared


def _write(path: Path, text: str) -> None:
    write_output(path, text, "detection file")


def make_detection_folder(out_dir: PathLike) -> Path:
    """Create a detection folder (and its parents); an existing folder is kept as it is."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise MvfanError(f"detection folder {out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise MvfanError(f"cannot create detection folder {out}: {err.strerror or err}") from None
    return out


def _write_all(out_dir: PathLike, detections: Iterable[Detections], suffix: str,
               write_one: Callable[[Path, Detections], None], expected: Optional[int] = None) -> List[Path]:
    out = make_detection_folder(out_dir)
    paths: List[Path] = []
    seen = set()
    with writing_detection_folder(out, lambda: len(paths), expected):
        for det in detections:  # may be computed as they come (mvfan.engine.inference.iter_predictions)
            path = frame_file(out, det.frame_id, suffix)
            if det.frame_id in seen:
                raise MvfanError(f"detections: frame {det.frame_id!r} given twice; one file a frame")
            seen.add(det.frame_id)
            write_one(path, det)
            paths.append(path)
    return paths


# The file that marks a detection folder as being written, or left incomplete (a run interrupted,
# killed, or stopped by a failed write): `mvfan evaluate --pred-dir` refuses such a folder.
INCOMPLETE = "INCOMPLETE"


@contextmanager
def writing_detection_folder(out: Path, written: Callable[[], int], expected: Optional[int] = None) -> Iterator[None]:
    """Mark ``out`` incomplete (``out/INCOMPLETE``) while its detection files are written; unmark it when done.

    A run that is interrupted, fails or is killed leaves the marker, so that its folder, which holds
    only the frames written so far, cannot be scored as if it were complete.
    ``written()`` counts the files written so far, ``expected`` is the total (None: unknown).
    """
    marker = Path(out) / INCOMPLETE
    marked_before = marker.is_file()  # an earlier run's files may still be there, incomplete
    write_output(marker, f"mvfan is writing the detection files of this folder (process {os.getpid()}, started "
                 f"{time.strftime('%Y-%m-%d %H:%M:%S')}); they are complete once this file is gone\n", "the marker")
    try:
        yield
    except BaseException as err:
        if written() == 0 and not marked_before:  # nothing written: the folder is left as it was
            _remove_quietly(marker)
            raise
        of = f" of {expected}" if expected is not None else ""
        cause = f"interrupted by {err.name}" if isinstance(err, Interrupted) else "stopped by an error"
        try:  # best effort: on a full disk the first marker stays, which says as much
            write_atomic(marker, f"incomplete: {cause} after {written()}{of} detection files\n")
        except OSError:
            pass
        if isinstance(err, Interrupted):
            err.note(f"{out} holds the {written()}{of} detection files written so far and is marked incomplete "
                     f"({marker}), which `mvfan evaluate` refuses")
        raise
    try:
        marker.unlink()
    except OSError as err:
        raise MvfanError(f"cannot remove {marker} (the folder's files are complete): {err.strerror or err}") from None


def _remove_quietly(path: Path) -> None:
    try:
        path.unlink(missing_ok=True)
    except OSError:
        pass


def check_complete(directory: PathLike) -> None:
    """Refuse a detection folder marked incomplete by :func:`writing_detection_folder` (MvfanError naming it)."""
    marker = Path(directory) / INCOMPLETE
    if marker.is_file():
        try:
            why = marker.read_text(encoding="utf-8", errors="replace").strip().splitlines()[0][:200]
        except (OSError, IndexError):
            why = "no reason recorded"
        raise MvfanError(f"{directory}: the detection files are incomplete ({marker}: {why}); scoring them would evaluate only "
                         "the frames written so far: write the folder again (`mvfan predict ... --overwrite`)")


def _frame_paths(directory: PathLike, frame_ids: Optional[Sequence[str]], suffix: str, what: str) -> Dict[str, Path]:
    folder = Path(directory)
    if not folder.is_dir():
        raise DataFormatError(folder, f"{what} folder not found" + (" (it is a file)" if folder.exists() else ""))
    if frame_ids is None:
        found = sorted(p for p in folder.glob(f"*{suffix}") if p.is_file())
        if not found:
            raise DataFormatError(folder, f"no {what} files (*{suffix}) in this folder; expected one <frame_id>{suffix} a frame")
        return {p.name[: -len(suffix)]: p for p in found}
    ids = [str(i) for i in frame_ids]
    unsafe = [i for i in ids if not is_frame_id(i)]
    if unsafe:
        raise DataFormatError(folder, f"listed frame id {unsafe[0][:60]!r} cannot be a file name in this folder "
                              "(letters, digits, '_' or '-' only)")
    paths = {i: folder / f"{i}{suffix}" for i in ids}
    missing = [i for i, p in paths.items() if not p.is_file()]
    if missing:
        raise DataFormatError(folder, f"{len(missing)} of {len(paths)} listed frames have no {what} file (first: "
                              f"{missing[0]}{suffix}); a frame without detections still needs an (empty) file")
    return paths
