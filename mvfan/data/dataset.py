"""What the VoD and Astyx datasets share: split lists, frame look-up and the item protocol."""

from __future__ import annotations

import re
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple

import numpy as np
import torch

from mvfan.data.kitti_format import read_text
from mvfan.errors import DataFormatError, PathLike
from mvfan.structures import BOX_FIELDS, Boxes3D, Frame

Transform = Callable[[Frame, np.random.Generator], Frame]
_FRAME_ID = re.compile(r"[A-Za-z0-9_\-]+")


def is_frame_id(text: object) -> bool:
    """Whether ``text`` is a frame id: letters, digits, '_' or '-' only, so always a plain file name."""
    return isinstance(text, str) and _FRAME_ID.fullmatch(text) is not None


@dataclass
class SplitIndexProblems:
    """What is wrong with a split's index, recorded (by :func:`collect_split_problems`) instead of raised.

    Attributes:
        split_file: the split list that was read.
        listed: ids on its lines, repeats included.
        duplicates: ``(frame id, line, line of its first listing)`` of every repeated listing (left out of the ids).
        missing: ``(frame id, line, what is missing)`` of every frame whose files are not all there.
    """

    split_file: str = ""
    listed: int = 0
    duplicates: List[Tuple[str, int, int]] = field(default_factory=list)
    missing: List[Tuple[str, int, str]] = field(default_factory=list)
    lines: Dict[str, int] = field(default_factory=dict)


_COLLECTING: ContextVar[Optional[SplitIndexProblems]] = ContextVar("mvfan_split_problems", default=None)


@contextmanager
def collect_split_problems() -> Iterator[SplitIndexProblems]:
    """Within this block a dataset constructor records repeated ids and incomplete frames in the yielded
    object instead of raising at the first one (the start-up check of `mvfan train` reports them all).

    Repeated listings are left out of the dataset's ids; incomplete frames stay in them until the
    caller drops them (:meth:`RadarDataset.drop_frames`). Build one dataset per block.
    """
    problems = SplitIndexProblems()
    token = _COLLECTING.set(problems)
    try:
        yield problems
    finally:
        _COLLECTING.reset(token)


def read_split_file(path: PathLike) -> List[str]:
    """Frame ids of an ImageSets list, one a line (blank lines skipped).

    Raises DataFormatError for ids that are not plain names or that appear twice (inside
    :func:`collect_split_problems`, repeats are recorded and left out instead).
    """
    collecting = _COLLECTING.get()
    ids: List[str] = []
    seen: Dict[str, int] = {}
    for number, raw in enumerate(read_text(path).splitlines(), start=1):
        token = raw.strip()
        if not token:
            continue
        if not is_frame_id(token):
            raise DataFormatError(path, f"expected one frame id (letters, digits, '_' or '-') a line, got {token[:40]!r}", line=number)
        if collecting is not None:
            collecting.listed += 1
        if token in seen:
            if collecting is None:
                raise DataFormatError(path, f"frame id {token!r} listed twice (first on line {seen[token]})", line=number)
            collecting.duplicates.append((token, number, seen[token]))
            continue
        seen[token] = number
        ids.append(token)
    if collecting is not None:
        collecting.split_file = str(path)
        collecting.lines.update(seen)
    return ids


def check_split_frames(split_file: PathLike, ids: Sequence[str], present: Callable[[str], Optional[str]]) -> None:
    """Raise one DataFormatError naming the split file, line and id of the first frame whose files are missing.

    ``present(id)`` returns None when the frame is complete, else a description of what is missing.
    Inside :func:`collect_split_problems` every incomplete frame is recorded instead.
    """
    missing = [(i, problem) for i, problem in ((i, present(i)) for i in ids) if problem]
    collecting = _COLLECTING.get()
    if collecting is not None:
        collecting.missing.extend((i, collecting.lines.get(i, 0), problem) for i, problem in missing)
        return
    if missing:
        first_id, problem = missing[0]
        # The id's line in the file (blank lines count), found again only on this error path.
        lines = [n for n, raw in enumerate(read_text(split_file).splitlines(), start=1) if raw.strip() == first_id]
        line = lines[0] if lines else None
        more = f" ({len(missing)} of {len(ids)} frames are incomplete)" if len(missing) > 1 else ""
        raise DataFormatError(split_file, f"frame {first_id!r}: {problem}{more}", line=line)


def labels_for(class_names: Sequence[str], classes: Sequence[str]) -> torch.Tensor:
    """(M,) int64 index of each class name in ``classes``, -1 for other classes."""
    index = {c: i for i, c in enumerate(classes)}
    return torch.tensor([index.get(c, -1) for c in class_names], dtype=torch.int64)


def make_frame(
    frame_id: str,
    points: np.ndarray,
    feature_names: Sequence[str],
    boxes: np.ndarray,
    class_names: Sequence[str],
    occlusion: Sequence[int],
    classes: Sequence[str],
    *,
    points_file: PathLike,
    labels_file: PathLike,
    has_labels: bool = True,
) -> Frame:
    """A Frame from numpy arrays: float32 points and boxes, labels from ``classes``.

    Values that do not fit float32 (finite in the file, infinite once cast) are refused with a
    DataFormatError naming the file, so nothing non-finite ever enters a Frame.
    """
    with np.errstate(over="ignore"):
        points32 = np.ascontiguousarray(points, dtype=np.float32)
        boxes32 = np.asarray(boxes, dtype=np.float64).reshape(-1, 7).astype(np.float32)
    for path, array, what, names in ((points_file, points32, "point", feature_names), (labels_file, boxes32, "object", BOX_FIELDS)):
        bad = ~np.isfinite(array)
        if bad.any():
            row, col = (int(v) for v in np.argwhere(bad)[0])
            raise DataFormatError(path, f"{what} {row + 1} of the file: {names[col]} is out of the float32 range (|v| > 3.4e38)")
    return Frame(
        frame_id=frame_id,
        points=torch.from_numpy(points32),
        feature_names=tuple(feature_names),
        boxes=Boxes3D(torch.from_numpy(boxes32)),
        class_names=tuple(class_names),
        labels=labels_for(class_names, classes),
        classes=tuple(classes),
        occlusion=torch.tensor(list(occlusion), dtype=torch.int64),
        has_labels=has_labels,
    )


def select_columns(points: np.ndarray, names: Sequence[str], wanted: Optional[Sequence[str]], path: PathLike) -> Tuple[np.ndarray, Tuple[str, ...]]:
    """Keep the ``wanted`` columns (all when None), in that order."""
    if wanted is None:
        return points, tuple(names)
    unknown = [w for w in wanted if w not in names]
    if unknown:
        raise DataFormatError(path, f"unknown point features {unknown}; this dataset has {tuple(names)}", field="point_features")
    if tuple(wanted[:3]) != ("x", "y", "z"):
        raise DataFormatError(path, f"point_features must start with x, y, z, got {tuple(wanted)}", field="point_features")
    return points[:, [list(names).index(w) for w in wanted]], tuple(wanted)


class RadarDataset(torch.utils.data.Dataset):
    """Base of the dataset loaders: an ordered list of frame ids and optional transforms.

    ``dataset[i]`` loads frame i and applies the transforms with a generator seeded by
    ``(seed, epoch, i)``, so augmentations are reproducible whatever the worker layout.
    ``dataset_name`` is the subclass's key in :data:`mvfan.datasets.DATASETS`.
    """

    dataset_name: str = ""

    def __init__(self, frame_ids: Sequence[str], transforms: Optional[Transform] = None, seed: int = 0) -> None:
        self.frame_ids: Tuple[str, ...] = tuple(frame_ids)
        self.transforms = transforms
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.frame_ids)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def drop_frames(self, frame_ids: Iterable[str]) -> None:
        """Leave these frames out (the start-up check found them unusable); the rest keep their order."""
        dropped = set(frame_ids)
        self.frame_ids = tuple(f for f in self.frame_ids if f not in dropped)

    def load_frame(self, frame_id: str) -> Frame:  # pragma: no cover - abstract
        raise NotImplementedError

    def load_boxes(self, frame_id: str) -> Tuple[np.ndarray, List[str]]:  # pragma: no cover - abstract
        """((M, 7) float64 radar-frame boxes, their M class names) of a frame's labels, without reading its points."""
        raise NotImplementedError

    def view_mask(self, frame: Frame) -> Optional[np.ndarray]:
        """(N,) bool: the points of ``frame`` the detector sees beyond the range crop; None where the
        dataset has no such view (VoD: the camera image its configs filter to)."""
        return None

    def __getitem__(self, index: int) -> Frame:
        frame = self.load_frame(self.frame_ids[index])
        if self.transforms is not None:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            frame = self.transforms(frame, rng)
        return frame


def require_dir(path: Path, what: str) -> Path:
    if not path.is_dir():
        raise DataFormatError(path, f"{what} not found (expected a folder)")
    return path
