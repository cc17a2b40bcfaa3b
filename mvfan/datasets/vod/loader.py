"""View-of-Delft radar loader (the `radar`, `radar_3frames` and `radar_5frames` folders).

A root is the folder that holds ``ImageSets/`` and ``training/`` (KITTI convention), e.g.
``view_of_delft_PUBLIC/radar_5frames``; the VoD top folder also works, with ``num_scans``
choosing the variant. Frames are looked up under ``training/``, then ``testing/``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np

from mvfan.data.dataset import (
    RadarDataset, Transform, check_split_frames, make_frame, read_split_file, select_columns,
)
from mvfan.data.kitti_format import (
    DONTCARE, KittiObject, VodCalibration, camera_to_radar_boxes, is_dontcare, objects_to_arrays, parse_kitti_labels,
    parse_vod_calib,
)
from mvfan.errors import DataFormatError, PathLike
from mvfan.structures import Frame

VOD_FEATURES = ("x", "y", "z", "rcs", "v_r", "v_r_comp", "time")
VOD_DETECTION_CLASSES = ("Car", "Pedestrian", "Cyclist")
VOD_CLASSES = (
    "Car", "Pedestrian", "Cyclist", "rider", "bicycle", "bicycle_rack", "human_depiction",
    "moped_scooter", "motor", "ride_other", "ride_uncertain", "truck", "vehicle_other",
)
VOD_IMAGE_SIZE = (1936, 1216)
VOD_VARIANTS = {1: ("radar",), 3: ("radar_3frames", "radar_3_scans"), 5: ("radar_5frames", "radar_5_scans")}

# The calibration of the VoD radar folders (DATASETS.md); every released frame shares it.
VOD_REFERENCE_CALIB = VodCalibration(
    P2=np.array([[1495.468642, 0.0, 961.272442, 0.0], [0.0, 1495.468642, 624.89592, 0.0], [0.0, 0.0, 1.0, 0.0]]),
    R0_rect=np.eye(3),
    Tr_velo_to_cam=np.array([
        [-0.013857, -0.9997468, 0.01772762, 0.05283124],
        [0.10934269, -0.01913807, -0.99381983, 0.98100483],
        [0.99390751, -0.01183297, 0.1095802, 1.44445002],
    ]),
    image_size=VOD_IMAGE_SIZE,
)


def resolve_vod_root(root: PathLike, num_scans: int = 1) -> Path:
    """The folder holding ImageSets/: ``root`` itself, or its radar / radar_3frames / radar_5frames child."""
    root = Path(root)
    if (root / "ImageSets").is_dir():
        return root
    if num_scans not in VOD_VARIANTS:
        raise DataFormatError(root, f"num_scans must be 1, 3 or 5, got {num_scans}")
    for name in VOD_VARIANTS[num_scans]:
        if (root / name / "ImageSets").is_dir():
            return root / name
    tried = ", ".join(str(root / n) for n in VOD_VARIANTS[num_scans])
    raise DataFormatError(root, f"not a VoD root: no ImageSets/ folder here nor in {tried}")


def read_vod_points(path: PathLike) -> np.ndarray:
    """(N, 7) float32 ``x y z rcs v_r v_r_comp time`` from a velodyne ``.bin`` (N may be 0)."""
    try:
        size = os.path.getsize(path)
    except OSError:
        raise DataFormatError(path, "point file not found") from None
    if size % 28:
        raise DataFormatError(path, f"file size {size} bytes is not a multiple of 28 (7 float32 columns a point): truncated or not a VoD radar file")
    try:
        points = np.fromfile(path, dtype="<f4").reshape(-1, 7)
    except OSError as err:
        raise DataFormatError(path, f"cannot read the point file: {err.strerror or err}") from None
    bad = ~np.isfinite(points)
    if bad.any():
        row, col = (int(v) for v in np.argwhere(bad)[0])
        raise DataFormatError(path, f"non-finite value {points[row, col]} in point {row}", field=VOD_FEATURES[col])
    return points


def camera_view_mask(xyz: np.ndarray, calib: VodCalibration) -> np.ndarray:
    """(N,) points that project into the image: 0 <= u < width, 0 <= v < height, depth >= 0."""
    uv, depth = calib.project_radar(xyz)
    width, height = calib.image_size
    with np.errstate(invalid="ignore"):
        return (depth >= 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)


def vod_objects_to_radar(objects: Sequence[KittiObject], calib: VodCalibration) -> np.ndarray:
    """(M, 7) radar-frame boxes of parsed label objects."""
    location, hwl, ry = objects_to_arrays(objects)
    return camera_to_radar_boxes(location, hwl, ry, calib)


def check_vod_classes(objects: Sequence[KittiObject], path: PathLike) -> None:
    for obj in objects:
        if obj.type not in VOD_CLASSES and not is_dontcare(obj):
            raise DataFormatError(path, f"unknown class {obj.type!r}; VoD classes are {', '.join(VOD_CLASSES)} "
                                  f"(and KITTI's {DONTCARE} regions)", line=obj.line, field="type")


class VodDataset(RadarDataset):
    """VoD frames of one split as :class:`~mvfan.structures.Frame` objects in the radar frame.

    Args:
        root: VoD root (see the module docstring).
        split: ImageSets list name (``train``, ``val``, ``test``, ...).
        num_scans: 1, 3 or 5; picks the variant folder when ``root`` is the VoD top folder.
        classes: detection classes; other annotated classes get label -1 and are kept.
        point_features: columns to keep, in order (default: all seven).
        camera_view_filter: keep only points that project into the camera image.
        transforms: applied to each frame with a seeded generator (see RadarDataset).
    """

    dataset_name = "vod"

    def __init__(
        self,
        root: PathLike,
        split: str = "train",
        *,
        num_scans: int = 1,
        classes: Sequence[str] = VOD_DETECTION_CLASSES,
        point_features: Optional[Sequence[str]] = None,
        camera_view_filter: bool = False,
        transforms: Optional[Transform] = None,
        seed: int = 0,
    ) -> None:
        self.root = resolve_vod_root(root, num_scans)
        self.split = split
        self.classes = tuple(classes)
        self.point_features = None if point_features is None else tuple(point_features)
        self.camera_view_filter = camera_view_filter
        split_file = self.root / "ImageSets" / f"{split}.txt"
        if not split_file.is_file():
            available = sorted(p.stem for p in (self.root / "ImageSets").glob("*.txt"))
            raise DataFormatError(split_file, f"split {split!r} not found; available: {', '.join(available) or 'none'}")
        ids = read_split_file(split_file)
        self._folders = {i: self._find(i) for i in ids}
        check_split_frames(split_file, ids, self._missing)
        super().__init__(ids, transforms, seed)

    def _find(self, frame_id: str) -> Optional[Path]:
        for part in ("training", "testing"):
            if (self.root / part / "velodyne" / f"{frame_id}.bin").is_file():
                return self.root / part
        return None

    def _missing(self, frame_id: str) -> Optional[str]:
        folder = self._folders[frame_id]
        if folder is None:
            return f"no point file velodyne/{frame_id}.bin under {self.root / 'training'} or {self.root / 'testing'}"
        if not (folder / "calib" / f"{frame_id}.txt").is_file():
            return f"missing calibration file {folder / 'calib' / f'{frame_id}.txt'}"
        if folder.name == "training" and not (folder / "label_2" / f"{frame_id}.txt").is_file():
            return f"missing label file {folder / 'label_2' / f'{frame_id}.txt'}"
        return None

    def paths(self, frame_id: str) -> Tuple[Path, Path, Path]:
        """(point file, calibration file, label file) of a frame."""
        folder = self._folders.get(frame_id) or self._find(frame_id)
        if folder is None:
            raise DataFormatError(self.root, f"frame {frame_id!r} not found under training/ or testing/")
        return folder / "velodyne" / f"{frame_id}.bin", folder / "calib" / f"{frame_id}.txt", folder / "label_2" / f"{frame_id}.txt"

    def load_points(self, frame_id: str) -> np.ndarray:
        return read_vod_points(self.paths(frame_id)[0])

    def load_calib(self, frame_id: str) -> VodCalibration:
        return parse_vod_calib(self.paths(frame_id)[1])

    def load_labels(self, frame_id: str, keep_dontcare: bool = False) -> List[KittiObject]:
        """Parsed label lines (camera frame); [] for an unlabelled ``testing/`` frame.

        KITTI ``DontCare`` rows (image regions, not objects; VoD's own labels hold none) are left
        out unless ``keep_dontcare``: the evaluation keeps them, training and the other readers do not.
        """
        path = self.paths(frame_id)[2]
        if not path.is_file() and path.parent.parent.name == "testing":
            return []
        objects = parse_kitti_labels(path)
        check_vod_classes(objects, path)
        return objects if keep_dontcare else [o for o in objects if not is_dontcare(o)]

    def load_boxes(self, frame_id: str) -> Tuple[np.ndarray, List[str]]:
        objects = self.load_labels(frame_id)
        return vod_objects_to_radar(objects, self.load_calib(frame_id)), [o.type for o in objects]

    def view_mask(self, frame: Frame) -> np.ndarray:
        """(N,) the points of ``frame`` that project into the camera image."""
        return camera_view_mask(frame.points[:, :3].numpy(), self.load_calib(frame.frame_id))

    def load_frame(self, frame_id: str) -> Frame:
        point_file, _, label_file = self.paths(frame_id)
        points = self.load_points(frame_id)
        calib = self.load_calib(frame_id)
        if self.camera_view_filter:
            points = points[camera_view_mask(points[:, :3], calib)]
        points, names = select_columns(points, VOD_FEATURES, self.point_features, point_file)
        has_labels = label_file.is_file()
        objects = self.load_labels(frame_id)
        return make_frame(
            frame_id, points, names, vod_objects_to_radar(objects, calib), [o.type for o in objects],
            [o.occluded for o in objects], self.classes, points_file=point_file, labels_file=label_file, has_labels=has_labels,
        )
