"""KITTI-style text files as View-of-Delft uses them: calibration and object labels.

Label line (single spaces, 15 or 16 fields)::

    type f2 occluded alpha x1 y1 x2 y2 h w l x y z rotation_y [score]

in the camera frame (x right, y down, z forward), ``(x, y, z)`` the bottom centre. Field 2 is
not truncation in VoD (a moving/static flag or a track id) and is kept as a string.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from mvfan.errors import DataFormatError, PathLike

LABEL_FIELDS = ("type", "f2", "occluded", "alpha", "x1", "y1", "x2", "y2", "h", "w", "l", "x", "y", "z", "rotation_y", "score")
# The smallest size a box may have: below it a positive float64 size becomes 0 once cast to float32.
MIN_SIZE_M = float(np.finfo(np.float32).tiny)
_CALIB_SIZES = {"P0": 12, "P1": 12, "P2": 12, "P3": 12, "R0_rect": 9, "Tr_velo_to_cam": 12, "Tr_imu_to_velo": 12}


def read_text(path: PathLike) -> str:
    """Read a UTF-8 text file, turning a missing file or bad encoding into a DataFormatError."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataFormatError(path, "file not found") from None
    except IsADirectoryError:
        raise DataFormatError(path, "expected a file, found a folder") from None
    except UnicodeDecodeError as err:
        raise DataFormatError(path, f"not UTF-8 text (byte {err.start})") from None
    except OSError as err:
        raise DataFormatError(path, f"cannot read: {err.strerror}") from None


def parse_float(token: str, path: PathLike, line: int, field: str) -> float:
    """One finite float, or a DataFormatError naming the place."""
    try:
        value = float(token)
    except ValueError:
        raise DataFormatError(path, f"expected a number, got {token!r}", line=line, field=field) from None
    if not math.isfinite(value):
        raise DataFormatError(path, f"expected a finite number, got {token!r}", line=line, field=field)
    return value


# --------------------------------------------------------------------------- calibration


@dataclass(frozen=True)
class VodCalibration:
    """VoD calibration of one frame (float64 arrays).

    Args:
        P2: (3, 4) camera projection matrix.
        R0_rect: (3, 3) rectification (the identity in VoD).
        Tr_velo_to_cam: (3, 4) **radar -> camera** transform in the radar folders.
        image_size: (width, height) of the camera image in pixels.
    """

    P2: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    image_size: Tuple[int, int] = (1936, 1216)

    @property
    def radar_to_camera_4x4(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :4] = self.Tr_velo_to_cam
        return m

    @property
    def camera_to_radar_4x4(self) -> np.ndarray:
        return np.linalg.inv(self.radar_to_camera_4x4)

    def radar_to_camera(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) radar-frame points -> (N, 3) camera-frame points (before R0)."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        return xyz @ self.Tr_velo_to_cam[:, :3].T + self.Tr_velo_to_cam[:, 3]

    def camera_to_radar(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N, 3) radar-frame points."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        inv = self.camera_to_radar_4x4
        return xyz @ inv[:3, :3].T + inv[:3, 3]

    def project_camera(self, xyz_cam: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(N, 3) camera-frame points -> ((N, 2) pixel coordinates, (N,) depth), through R0 and P2."""
        xyz = np.asarray(xyz_cam, dtype=np.float64).reshape(-1, 3) @ self.R0_rect.T
        hom = xyz @ self.P2[:, :3].T + self.P2[:, 3]  # (N, 3)
        depth = hom[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = hom[:, :2] / depth[:, None]
        return uv, depth

    def project_radar(self, xyz: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(N, 3) radar-frame points -> ((N, 2) pixels, (N,) depth)."""
        return self.project_camera(self.radar_to_camera(xyz))


def parse_vod_calib(path: PathLike, text: Optional[str] = None) -> VodCalibration:
    """Parse a VoD ``calib/NNNNN.txt`` by key.

    Tolerates an empty ``Tr_imu_to_velo``, trailing spaces and a missing final newline. P2,
    R0_rect and Tr_velo_to_cam are required.
    """
    text = read_text(path) if text is None else text
    values: Dict[str, np.ndarray] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        key, sep, rest = line.partition(":")
        key = key.strip()
        if not sep:
            raise DataFormatError(path, f"expected 'KEY: values', got {raw[:60]!r}", line=number)
        tokens = rest.split()
        if key in _CALIB_SIZES and tokens and len(tokens) != _CALIB_SIZES[key]:
            raise DataFormatError(path, f"expected {_CALIB_SIZES[key]} numbers, got {len(tokens)}", line=number, field=key)
        if not tokens:
            continue  # Tr_imu_to_velo is empty in the radar folders
        values[key] = np.array([parse_float(t, path, number, key) for t in tokens])
    for key in ("P2", "R0_rect", "Tr_velo_to_cam"):
        if key not in values:
            raise DataFormatError(path, f"missing calibration entry {key!r} (found {sorted(values)})", field=key)
    tr = values["Tr_velo_to_cam"].reshape(3, 4)
    # camera -> radar is the inverse: refuse a transform without a finite one here, not when boxes convert.
    with np.errstate(all="ignore"):
        det = np.linalg.det(tr[:, :3])
        invertible = np.isfinite(det) and abs(det) >= 1e-6
        if invertible:
            m = np.eye(4)
            m[:3] = tr
            invertible = bool(np.isfinite(np.linalg.inv(m)).all())
    if not invertible:
        raise DataFormatError(path, f"Tr_velo_to_cam rotation is singular or not finitely invertible (determinant {det:g})", field="Tr_velo_to_cam")
    return VodCalibration(P2=values["P2"].reshape(3, 4), R0_rect=values["R0_rect"].reshape(3, 3), Tr_velo_to_cam=tr)


def format_vod_calib(calib: VodCalibration) -> str:
    """Calibration text in VoD's layout (the empty Tr_imu_to_velo with a trailing space, no final newline)."""

    def row(values: np.ndarray) -> str:
        return " ".join(f"{v:.12e}" for v in np.asarray(values).reshape(-1))

    lines = [f"P{i}: {row(calib.P2)}" for i in range(4)]
    lines += [f"R0_rect: {row(calib.R0_rect)}", f"Tr_velo_to_cam: {row(calib.Tr_velo_to_cam)}", "Tr_imu_to_velo: "]
    return "\n".join(lines)


# --------------------------------------------------------------------------- labels


@dataclass(frozen=True)
class KittiObject:
    """One label line. Camera frame; ``location`` is the bottom centre; sizes are h, w, l."""

    type: str
    f2: str
    occluded: int
    alpha: float
    bbox: Tuple[float, float, float, float]
    h: float
    w: float
    l: float
    location: Tuple[float, float, float]
    rotation_y: float
    score: Optional[float] = None
    line: int = 0

    def format(self) -> str:
        """The label line (no newline); the score is written when present."""
        x1, y1, x2, y2 = self.bbox
        x, y, z = self.location
        fields = [
            self.type, self.f2, str(self.occluded), f"{self.alpha:.6f}",
            f"{x1:.2f}", f"{y1:.2f}", f"{x2:.2f}", f"{y2:.2f}",
            f"{self.h:.6f}", f"{self.w:.6f}", f"{self.l:.6f}",
            f"{x:.6f}", f"{y:.6f}", f"{z:.6f}", f"{self.rotation_y:.6f}",
        ]
        if self.score is not None:
            fields.append(f"{self.score:.6f}")
        return " ".join(fields)


DONTCARE = "DontCare"


def is_dontcare(obj: "KittiObject") -> bool:
    """A KITTI DontCare row (the official code's exact, case-sensitive spelling): an image region, not an object."""
    return obj.type == DONTCARE


def parse_label_line(raw: str, path: PathLike, number: int, *, allow_unknown_occlusion: bool = False) -> KittiObject:
    """One label line. ``allow_unknown_occlusion`` also accepts occlusion -1, as KITTI /
    OpenPCDet detection (result) files write it.

    A ``DontCare`` row is read as the official KITTI code reads it: only its image box means
    anything, so occlusion -1 and placeholder sizes (``-1 -1 -1``), location and angles are
    valid there (any finite numbers); its score (field 16) is optional in detection files too.
    """
    tokens = raw.split()
    if len(tokens) not in (15, 16):
        raise DataFormatError(path, f"expected 15 or 16 space-separated fields ({' '.join(LABEL_FIELDS)}), got {len(tokens)}", line=number)
    nums = [parse_float(tok, path, number, LABEL_FIELDS[i]) for i, tok in enumerate(tokens) if i >= 3]
    dontcare = tokens[0] == DONTCARE
    occluded = parse_float(tokens[2], path, number, "occluded")
    unknown_ok = allow_unknown_occlusion or dontcare
    levels = (-1, 0, 1, 2, 3) if unknown_ok else (0, 1, 2, 3)
    if occluded != int(occluded) or int(occluded) not in levels:
        expected = "-1 (unknown), 0, 1, 2 or 3" if unknown_ok else "0, 1, 2 (or 3)"
        raise DataFormatError(path, f"expected an occlusion level {expected}, got {tokens[2]!r}", line=number, field="occluded")
    h, w, l = nums[5], nums[6], nums[7]
    for name, value in (("h", h), ("w", w), ("l", l)):
        if value < MIN_SIZE_M and not dontcare:
            raise DataFormatError(path, f"expected a positive size (at least {MIN_SIZE_M:.3g}), got {value:g}", line=number, field=name)
    return KittiObject(
        type=tokens[0], f2=tokens[1], occluded=int(occluded), alpha=nums[0], bbox=tuple(nums[1:5]),
        h=h, w=w, l=l, location=tuple(nums[8:11]), rotation_y=nums[11],
        score=nums[12] if len(nums) == 13 else None, line=number,
    )


def parse_kitti_labels(path: PathLike, text: Optional[str] = None) -> List[KittiObject]:
    """All objects of a label file; blank lines are skipped, an empty file is zero objects."""
    text = read_text(path) if text is None else text
    return [parse_label_line(raw, path, n) for n, raw in enumerate(text.splitlines(), start=1) if raw.strip()]


# --------------------------------------------------------------------------- box conversion


def wrap_to_pi(angle):
    """Wrap to [-pi, pi) the way KITTI devkits compute alpha."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi


def camera_box_corners(location: np.ndarray, hwl: np.ndarray, rotation_y: np.ndarray) -> np.ndarray:
    """(M, 8, 3) corners of KITTI camera boxes (bottom-centre ``location``, sizes h, w, l, yaw about camera y)."""
    location = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    h, w, l = (np.asarray(hwl, dtype=np.float64).reshape(-1, 3)[:, i : i + 1] for i in range(3))
    ry = np.asarray(rotation_y, dtype=np.float64).reshape(-1, 1)
    xc = l / 2 * np.array([1, 1, -1, -1, 1, 1, -1, -1])
    yc = -h * np.array([0, 0, 0, 0, 1, 1, 1, 1])
    zc = w / 2 * np.array([1, -1, -1, 1, 1, -1, -1, 1])
    cos, sin = np.cos(ry), np.sin(ry)
    x = cos * xc + sin * zc + location[:, 0:1]
    z = -sin * xc + cos * zc + location[:, 2:3]
    y = yc + location[:, 1:2]
    return np.stack([x, y, z], axis=-1)


def project_boxes_2d(corners_cam: np.ndarray, calib: VodCalibration) -> np.ndarray:
    """(M, 4) image boxes ``(x1, y1, x2, y2)``: min/max of the 8 projected corners, clipped to the image."""
    m = corners_cam.shape[0]
    if m == 0:
        return np.zeros((0, 4))
    uv, _ = calib.project_camera(corners_cam.reshape(-1, 3))
    uv = uv.reshape(m, 8, 2)
    width, height = calib.image_size
    box = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
    box[:, [0, 2]] = np.clip(box[:, [0, 2]], 0, width - 1)
    box[:, [1, 3]] = np.clip(box[:, [1, 3]], 0, height - 1)
    return box


def camera_to_radar_boxes(location: np.ndarray, hwl: np.ndarray, rotation_y: np.ndarray, calib: VodCalibration) -> np.ndarray:
    """KITTI camera boxes -> (M, 7) radar boxes ``(x, y, z, l, w, h, yaw)`` (float64, yaw not yet wrapped).

    centre = inverse(Tr_velo_to_cam) applied to the bottom centre, then z += h / 2 along radar z;
    yaw = -(ry + pi / 2).
    """
    location = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    hwl = np.asarray(hwl, dtype=np.float64).reshape(-1, 3)
    centre = calib.camera_to_radar(location)
    centre[:, 2] += hwl[:, 0] / 2
    yaw = -(np.asarray(rotation_y, dtype=np.float64).reshape(-1) + np.pi / 2)
    return np.concatenate([centre, hwl[:, [2, 1, 0]], yaw[:, None]], axis=1)


@dataclass(frozen=True)
class CameraBoxes:
    """Radar boxes converted to KITTI camera labels (float64, one row per box)."""

    location: np.ndarray  # (M, 3) bottom centre, camera frame
    hwl: np.ndarray  # (M, 3)
    rotation_y: np.ndarray  # (M,)
    alpha: np.ndarray  # (M,)
    bbox: np.ndarray  # (M, 4) projected image box


def radar_to_camera_boxes(boxes_radar: np.ndarray, calib: VodCalibration) -> CameraBoxes:
    """The exact inverse of :func:`camera_to_radar_boxes`, plus the projected 2D box and alpha."""
    boxes = np.asarray(boxes_radar, dtype=np.float64).reshape(-1, 7)
    bottom = boxes[:, 0:3].copy()
    bottom[:, 2] -= boxes[:, 5] / 2
    location = calib.radar_to_camera(bottom)
    hwl = boxes[:, [5, 4, 3]]
    rotation_y = -boxes[:, 6] - np.pi / 2
    alpha = wrap_to_pi(rotation_y - np.arctan2(location[:, 0], location[:, 2]))
    bbox = project_boxes_2d(camera_box_corners(location, hwl, rotation_y), calib)
    return CameraBoxes(location=location, hwl=hwl, rotation_y=rotation_y, alpha=alpha, bbox=bbox)


def objects_to_arrays(objects: Sequence[KittiObject]) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(location (M, 3), hwl (M, 3), rotation_y (M,)) of parsed label objects."""
    location = np.array([o.location for o in objects], dtype=np.float64).reshape(-1, 3)
    hwl = np.array([(o.h, o.w, o.l) for o in objects], dtype=np.float64).reshape(-1, 3)
    ry = np.array([o.rotation_y for o in objects], dtype=np.float64).reshape(-1)
    return location, hwl, ry
