"""Astyx HiRes2019 loader for the release's own layout.

``<root>/{radar_6455, groundtruth_obj3d, calibration}/NNNNNN.*``; split lists come from
``<root>/ImageSets/<split>.txt`` when present, else from the lists shipped with mvfan
(``train`` 410 / ``val`` 136, the RPFA-Net lineage split, and ``dev_train`` / ``dev_val``).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from mvfan.data.dataset import RadarDataset, Transform, check_split_frames, make_frame, read_split_file, require_dir, select_columns
from mvfan.data.kitti_format import MIN_SIZE_M, read_text
from mvfan.errors import DataFormatError, PathLike
from mvfan.structures import Frame

ASTYX_FEATURES = ("x", "y", "z", "v_r", "mag")
ASTYX_DETECTION_CLASSES = ("Car",)
ASTYX_CLASSES = ("Car", "Truck", "Bus", "Person", "Trailer", "Cyclist", "Towed Object", "Other Vehicle", "Motorcyclist")
ASTYX_RADAR_HEADER = "X Y Z V_r Mag"
ASTYX_FOLDERS = {"points": ("radar_6455", ".txt"), "labels": ("groundtruth_obj3d", ".json"), "calib": ("calibration", ".json")}


def builtin_split_names() -> List[str]:
    folder = resources.files("mvfan.data") / "splits" / "astyx"
    return sorted(p.name[:-4] for p in folder.iterdir() if p.name.endswith(".txt"))


def astyx_split_file(root: PathLike, split: str) -> Path:
    """The split list: ``<root>/ImageSets/<split>.txt`` if present, else the built-in one."""
    local = Path(root) / "ImageSets" / f"{split}.txt"
    if local.is_file():
        return local
    builtin = resources.files("mvfan.data") / "splits" / "astyx" / f"{split}.txt"
    if builtin.is_file():
        return Path(str(builtin))
    raise DataFormatError(local, f"split {split!r} not found here nor among the built-in Astyx splits ({', '.join(builtin_split_names())})")


def read_astyx_points(path: PathLike, text: Optional[str] = None) -> np.ndarray:
    """(N, 5) float32 ``x y z v_r mag`` from a ``radar_6455`` text file (parsed as float64)."""
    text = read_text(path) if text is None else text
    lines = text.split("\n")
    if len(lines) < 2 or lines[0].strip() != "" or lines[1].strip() != ASTYX_RADAR_HEADER:
        got = lines[:2] if len(lines) >= 2 else lines
        raise DataFormatError(path, f"expected an empty first line and the header {ASTYX_RADAR_HEADER!r} on line 2, got {got!r}", line=1)
    rows = []
    for number, raw in enumerate(lines[2:], start=3):
        tokens = raw.split()
        if not tokens:
            continue
        if len(tokens) != 5:
            raise DataFormatError(path, f"expected 5 numbers ({ASTYX_RADAR_HEADER}), got {len(tokens)}", line=number)
        rows.append((number, tokens))
    if not rows:
        return np.zeros((0, 5), dtype=np.float32)
    try:
        values = np.array([t for _, t in rows], dtype=np.float64)
    except ValueError:
        values = None
    if values is None or not np.isfinite(values).all():
        _locate_bad_value(path, rows)
    too_big = np.abs(values) > np.finfo(np.float32).max
    if too_big.any():
        row, col = (int(v) for v in np.argwhere(too_big)[0])
        raise DataFormatError(path, f"value {values[row, col]:g} is out of the float32 range", line=rows[row][0], field=ASTYX_FEATURES[col])
    return values.astype(np.float32)


def _locate_bad_value(path: PathLike, rows: Sequence[Tuple[int, List[str]]]) -> None:
    for number, tokens in rows:
        for col, token in enumerate(tokens):
            try:
                value = float(token)
            except ValueError:
                raise DataFormatError(path, f"expected a number, got {token!r}", line=number, field=ASTYX_FEATURES[col]) from None
            if not math.isfinite(value):
                raise DataFormatError(path, f"expected a finite number, got {token!r}", line=number, field=ASTYX_FEATURES[col])
    raise DataFormatError(path, "unreadable numbers")  # pragma: no cover - unreachable


def quaternion_to_yaw(q: Sequence[float]) -> float:
    """Yaw (rad) of a quaternion ``[w, x, y, z]``: atan2(2(wz + xy), 1 - 2(y^2 + z^2)); roll and pitch are dropped."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quaternion_to_matrix(q: Sequence[float]) -> np.ndarray:
    """(3, 3) rotation matrix (object -> radar frame) of a quaternion ``[w, x, y, z]``, normalised first."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(np.asarray(q, dtype=np.float64))
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


@dataclass(frozen=True)
class AstyxObject:
    """One ground-truth object, radar frame. ``dims`` = (length, width, height); ``yaw`` from the quaternion."""

    classname: str
    center: Tuple[float, float, float]
    dims: Tuple[float, float, float]
    quaternion: Tuple[float, float, float, float]
    yaw: float
    occlusion: int
    label_certainty: Optional[int]
    measured_by: Dict[str, int]
    object_id: Any


def _numbers(obj: Dict[str, Any], key: str, n: int, path: PathLike, where: str) -> Tuple[float, ...]:
    value = obj.get(key)
    if not isinstance(value, list) or len(value) != n:
        raise DataFormatError(path, f"{where}: expected a list of {n} numbers, got {value!r}"[:200], field=key)
    out = []
    for v in value:
        number = json_number(v)
        if number is None:
            raise DataFormatError(path, f"{where}: expected finite numbers, got {value!r}"[:200], field=key)
        out.append(number)
    return tuple(out)


def json_number(value: Any) -> Optional[float]:
    """A JSON value as a finite float, or None: not a number, a bool, NaN / Infinity, or an integer beyond float range."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        number = float(value)
    except OverflowError:  # JSON integers are unbounded: 1 followed by 400 zeros
        return None
    return number if math.isfinite(number) else None


def parse_astyx_object(obj: Any, path: PathLike, index: int) -> AstyxObject:
    where = f"objects[{index}]"
    if not isinstance(obj, dict):
        raise DataFormatError(path, f"{where}: expected an object, got {type(obj).__name__}")
    for key in ("classname", "center3d", "dimension3d", "orientation_quat", "occlusion"):
        if key not in obj:
            raise DataFormatError(path, f"{where}: missing key {key!r}", field=key)
    name = obj["classname"]
    if name not in ASTYX_CLASSES:
        raise DataFormatError(path, f"{where}: unknown class {name!r:.60}; Astyx classes are {', '.join(ASTYX_CLASSES)}", field="classname")
    center = _numbers(obj, "center3d", 3, path, where)
    dims = _numbers(obj, "dimension3d", 3, path, where)
    if min(dims) < MIN_SIZE_M:
        raise DataFormatError(path, f"{where}: sizes must be positive (at least {MIN_SIZE_M:.3g}), got {list(dims)}", field="dimension3d")
    quat = _numbers(obj, "orientation_quat", 4, path, where)
    if math.sqrt(sum(v * v for v in quat)) < 1e-6:
        raise DataFormatError(path, f"{where}: zero quaternion", field="orientation_quat")
    occlusion = obj["occlusion"]
    if isinstance(occlusion, bool) or occlusion not in (0, 1, 2):
        raise DataFormatError(path, f"{where}: expected occlusion 0, 1 or 2, got {occlusion!r:.60}", field="occlusion")
    measured = {}
    for key, value in obj.items():
        if key.lower() == "measured_by" and isinstance(value, dict):
            measured = {str(k).lower(): value[k] for k in value}
    return AstyxObject(
        classname=name, center=center, dims=dims, quaternion=quat, yaw=quaternion_to_yaw(quat), occlusion=int(occlusion),
        label_certainty=obj.get("label_certainty"), measured_by=measured, object_id=obj.get("object_id"),
    )


def read_json(path: PathLike) -> Any:
    """The parsed JSON document of a file; any parse failure is a DataFormatError naming the file."""
    text = read_text(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise DataFormatError(path, f"invalid JSON: {err.msg}", line=err.lineno) from None
    except ValueError:  # an integer literal beyond Python's digit limit (4300 digits)
        long_number = re.search(r"[0-9]{4301,}", text)
        line = text.count("\n", 0, long_number.start()) + 1 if long_number else None
        raise DataFormatError(path, "invalid JSON: an integer with more than 4300 digits", line=line) from None
    except RecursionError:
        raise DataFormatError(path, "invalid JSON: arrays or objects nested too deeply", line=_deep_nesting_line(text)) from None


def _deep_nesting_line(text: str, depth_limit: int = 500) -> Optional[int]:
    """1-based line where ``[`` / ``{`` nesting first exceeds ``depth_limit`` (strings skipped), or None."""
    depth, in_string, escaped = 0, False, False
    for i, char in enumerate(text):
        if in_string:
            in_string = escaped or char != '"'
            escaped = not escaped and char == "\\"
        elif char == '"':
            in_string = True
        elif char in "[{":
            depth += 1
            if depth > depth_limit:
                return text.count("\n", 0, i) + 1
        elif char in "]}":
            depth -= 1
    return None


def read_astyx_objects(path: PathLike) -> List[AstyxObject]:
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("objects"), list):
        raise DataFormatError(path, "expected a JSON object with an 'objects' list", field="objects")
    return [parse_astyx_object(o, path, i) for i, o in enumerate(data["objects"])]


@dataclass(frozen=True)
class AstyxCalibration:
    """Float64 transforms of one frame: ``T_to_ref_COS`` maps a sensor frame to the radar frame."""

    camera_to_radar: np.ndarray  # (4, 4)
    camera_K: np.ndarray  # (3, 3)
    lidar_to_radar: Optional[np.ndarray] = None  # (4, 4)

    @property
    def radar_to_camera(self) -> np.ndarray:
        return np.linalg.inv(self.camera_to_radar)

    def project_radar(self, xyz: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(N, 3) radar points -> ((N, 2) pixels, (N,) depth along the camera axis), unclipped."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        t = self.radar_to_camera
        cam = xyz @ t[:3, :3].T + t[:3, 3]
        hom = cam @ self.camera_K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            return hom[:, :2] / hom[:, 2:3], cam[:, 2]


def _matrix(value: Any, shape: Tuple[int, int], path: PathLike, field: str) -> np.ndarray:
    rows = value if isinstance(value, list) and all(isinstance(r, list) for r in value) else []
    numbers = [json_number(v) for r in rows for v in r]
    if len(rows) != shape[0] or any(len(r) != shape[1] for r in rows) or None in numbers:
        raise DataFormatError(path, f"expected a finite {shape[0]}x{shape[1]} matrix (a list of {shape[0]} lists of "
                              f"{shape[1]} numbers), got {value!r}"[:200], field=field)
    return np.array(numbers, dtype=np.float64).reshape(shape)


def read_astyx_calibration(path: PathLike) -> AstyxCalibration:
    """Calibration JSON; sensors are selected by ``sensor_uid``, not position."""
    data = read_json(path)
    sensors = data.get("sensors") if isinstance(data, dict) else None
    if not isinstance(sensors, list):
        raise DataFormatError(path, "expected a JSON object with a 'sensors' list", field="sensors")
    by_uid = {s["sensor_uid"]: s.get("calib_data", {}) for s in sensors if isinstance(s, dict) and isinstance(s.get("sensor_uid"), str)}
    if "camera_front" not in by_uid:
        raise DataFormatError(path, f"no sensor 'camera_front' (found {sorted(by_uid)})"[:200], field="sensor_uid")
    cam = by_uid["camera_front"]
    if not isinstance(cam, dict) or "T_to_ref_COS" not in cam or "K" not in cam:
        raise DataFormatError(path, "camera_front calib_data needs 'T_to_ref_COS' and 'K'", field="camera_front")
    camera_to_radar = _matrix(cam["T_to_ref_COS"], (4, 4), path, "camera_front.T_to_ref_COS")
    # radar -> camera is the inverse: refuse a matrix without a finite one here, not at projection time.
    with np.errstate(all="ignore"):
        det = np.linalg.det(camera_to_radar)
        inverse = np.linalg.inv(camera_to_radar) if np.isfinite(det) and abs(det) > 1e-9 else None
    if inverse is None or not np.isfinite(inverse).all():
        raise DataFormatError(path, f"camera_front T_to_ref_COS is not invertible (determinant {det:g})", field="camera_front.T_to_ref_COS")
    lidar = by_uid.get("lidar_vlp16")
    return AstyxCalibration(
        camera_to_radar=camera_to_radar,
        camera_K=_matrix(cam["K"], (3, 3), path, "camera_front.K"),
        lidar_to_radar=_matrix(lidar["T_to_ref_COS"], (4, 4), path, "lidar_vlp16.T_to_ref_COS") if isinstance(lidar, dict) and "T_to_ref_COS" in lidar else None,
    )


def astyx_objects_to_boxes(objects: Sequence[AstyxObject]) -> np.ndarray:
    """(M, 7) radar boxes ``(x, y, z, l, w, h, yaw)``."""
    return np.array([(*o.center, *o.dims, o.yaw) for o in objects], dtype=np.float64).reshape(-1, 7)


class AstyxDataset(RadarDataset):
    """Astyx HiRes2019 frames of one split as :class:`~mvfan.structures.Frame` objects.

    Args:
        root: the release folder (``dataset_astyx_hires2019``).
        split: ``train``, ``val``, ``dev_train``, ``dev_val`` or a list in ``<root>/ImageSets``.
        classes: detection classes (``("Car",)``); other classes get label -1 and are kept.
        point_features: columns to keep, in order (default all five).
        transforms, seed: see RadarDataset.
    """

    dataset_name = "astyx"

    def __init__(
        self,
        root: PathLike,
        split: str = "train",
        *,
        classes: Sequence[str] = ASTYX_DETECTION_CLASSES,
        point_features: Optional[Sequence[str]] = None,
        transforms: Optional[Transform] = None,
        seed: int = 0,
    ) -> None:
        self.root = require_dir(Path(root), "Astyx root")
        require_dir(self.root / ASTYX_FOLDERS["points"][0], "Astyx radar folder radar_6455/")
        self.split = split
        self.classes = tuple(classes)
        self.point_features = None if point_features is None else tuple(point_features)
        split_file = astyx_split_file(self.root, split)
        ids = read_split_file(split_file)
        check_split_frames(split_file, ids, self._missing)
        super().__init__(ids, transforms, seed)

    def path(self, kind: str, frame_id: str) -> Path:
        folder, suffix = ASTYX_FOLDERS[kind]
        return self.root / folder / f"{frame_id}{suffix}"

    def _missing(self, frame_id: str) -> Optional[str]:
        absent = [str(self.path(k, frame_id)) for k in ASTYX_FOLDERS if not self.path(k, frame_id).is_file()]
        return f"missing {', '.join(absent)}" if absent else None

    def load_points(self, frame_id: str) -> np.ndarray:
        return read_astyx_points(self.path("points", frame_id))

    def load_objects(self, frame_id: str) -> List[AstyxObject]:
        return read_astyx_objects(self.path("labels", frame_id))

    def load_calib(self, frame_id: str) -> AstyxCalibration:
        return read_astyx_calibration(self.path("calib", frame_id))

    def load_boxes(self, frame_id: str) -> Tuple[np.ndarray, List[str]]:
        objects = self.load_objects(frame_id)
        return astyx_objects_to_boxes(objects), [o.classname for o in objects]

    def load_frame(self, frame_id: str) -> Frame:
        points, names = select_columns(self.load_points(frame_id), ASTYX_FEATURES, self.point_features, self.path("points", frame_id))
        objects = self.load_objects(frame_id)
        return make_frame(
            frame_id, points, names, astyx_objects_to_boxes(objects), [o.classname for o in objects],
            [o.occlusion for o in objects], self.classes,
            points_file=self.path("points", frame_id), labels_file=self.path("labels", frame_id),
        )
