"""Ground-truth database sampling: objects of other training frames pasted into a frame.

OpenPCDet's ``gt_sampling`` (its Astyx radar configs train with it), here an opt-in augmentation
(``augment.gt_sampling``, off in every built-in config: the paper trains with flip and scaling only).

The database holds, for every labelled object of the sampled classes in the training split, its
box, the points inside it (every column as measured) and the id of its frame. Per frame,
:class:`GtSampling` draws objects from the database, excluding the frame's own, until each class
would have ``num_per_scene`` objects, and pastes them **where they were recorded**: no translation,
no rotation. Radar Doppler is a radial velocity relative to the ego car; a point kept at its
recorded position keeps its line of sight, so its ``v_r`` (and ``v_r_comp``, ``rcs``, ``mag``)
stays what the sensor measured there. What pasting cannot keep is the context: the pasted car's
ego motion, occlusion and multipath came from another frame.

A candidate is refused when its BEV box overlaps (rotated BEV IoU > 0) any box of the frame, of
any class, or a candidate accepted before it. The frame's points inside accepted boxes are removed
and the objects' points appended.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, List, Sequence, Tuple

import numpy as np
import torch
from tqdm import tqdm

from mvfan.data.dataset import RadarDataset, labels_for
from mvfan.data.transforms import range_crop
from mvfan.ops.iou import bev_iou
from mvfan.structures import BOX_DIM, Boxes3D, Frame

_BEV = [0, 1, 3, 4, 6]  # (x, y, l, w, yaw) of a box (x, y, z, l, w, h, yaw)


@dataclass(frozen=True, eq=False)
class GtDatabase:
    """Objects cut out of training frames, held as numpy arrays (cheap to pickle to DataLoader workers).

    Attributes:
        classes: the sampled class names (dataset class names, e.g. ``("Car",)``).
        feature_names: the C point columns of the frames it was built from.
        boxes: (K, 7) float32 boxes ``(x, y, z, l, w, h, yaw)`` as recorded (radar frame).
        class_index: (K,) int64 index of each object's class in ``classes``.
        occlusion: (K,) int64 occlusion level as annotated.
        frame_ids: (K,) str ids of the frames the objects come from.
        points: (P, C) float32 the points inside the boxes, object after object, columns untouched.
        offsets: (K+1,) int64; object k owns ``points[offsets[k]:offsets[k + 1]]``.
    """

    classes: Tuple[str, ...]
    feature_names: Tuple[str, ...]
    boxes: np.ndarray
    class_index: np.ndarray
    occlusion: np.ndarray
    frame_ids: np.ndarray
    points: np.ndarray
    offsets: np.ndarray

    def __post_init__(self) -> None:
        k = self.boxes.shape[0]
        if self.boxes.shape != (k, BOX_DIM):
            raise ValueError(f"GtDatabase: boxes must be (K, {BOX_DIM}), got {self.boxes.shape}")
        for name in ("class_index", "occlusion", "frame_ids"):
            if getattr(self, name).shape != (k,):
                raise ValueError(f"GtDatabase: {name} must hold one value per box ({k}), got shape {getattr(self, name).shape}")
        if self.offsets.shape != (k + 1,) or self.offsets[0] != 0 or self.offsets[-1] != self.points.shape[0]:
            raise ValueError(f"GtDatabase: offsets must be (K+1,) from 0 to the {self.points.shape[0]} point rows")
        if self.points.ndim != 2 or (k and self.points.shape[1] != len(self.feature_names)):
            raise ValueError(f"GtDatabase: points must be (P, {len(self.feature_names)}), got {self.points.shape}")

    def __len__(self) -> int:
        return self.boxes.shape[0]

    def __repr__(self) -> str:
        return f"GtDatabase({self.summary()})"

    def class_names(self, index: np.ndarray) -> Tuple[str, ...]:
        """The class names of objects ``index``."""
        return tuple(self.classes[int(c)] for c in self.class_index[index])

    def points_of(self, k: int) -> np.ndarray:
        """(n_k, C) float32 the points of object ``k`` (a view: do not write into it)."""
        return self.points[self.offsets[k] : self.offsets[k + 1]]

    def summary(self) -> str:
        """One line: objects per class, points, frames."""
        counts = ", ".join(f"{int((self.class_index == i).sum())} {c}" for i, c in enumerate(self.classes))
        return f"{counts} objects with {self.points.shape[0]} points from {len(set(self.frame_ids.tolist()))} frames"


def build_gt_database(frames: Iterable[Frame], *, classes: Sequence[str], min_points: int) -> GtDatabase:
    """The database of the objects of ``classes`` in ``frames`` with at least ``min_points`` points inside.

    Points inside a box: :meth:`Boxes3D.points_in_boxes` (surface included). A point inside two
    overlapping boxes is stored with both objects. Raises ValueError when the frames' point columns differ.
    """
    classes = tuple(classes)
    feature_names: Tuple[str, ...] = ()
    boxes: List[np.ndarray] = []
    class_index: List[int] = []
    occlusion: List[int] = []
    frame_ids: List[str] = []
    points: List[np.ndarray] = []
    for frame in frames:
        if not feature_names:
            feature_names = frame.feature_names
        elif frame.feature_names != feature_names:
            raise ValueError(f"frame {frame.frame_id}: point columns {frame.feature_names} differ from {feature_names} of earlier frames")
        wanted = [i for i, name in enumerate(frame.class_names) if name in classes]
        if not wanted:
            continue
        inside = frame.boxes[torch.tensor(wanted)].points_in_boxes(frame.points[:, 0:3])  # (N, m) bool
        for j, i in enumerate(wanted):
            mask = inside[:, j]
            if int(mask.sum()) < min_points:
                continue
            points.append(frame.points[mask].numpy().astype(np.float32, copy=True))
            boxes.append(frame.boxes.tensor[i].numpy().astype(np.float32, copy=True))
            class_index.append(classes.index(frame.class_names[i]))
            occlusion.append(int(frame.occlusion[i]))
            frame_ids.append(frame.frame_id)
    counts = np.array([len(p) for p in points], dtype=np.int64)
    return GtDatabase(
        classes=classes,
        feature_names=feature_names,
        boxes=np.stack(boxes) if boxes else np.zeros((0, BOX_DIM), dtype=np.float32),
        class_index=np.array(class_index, dtype=np.int64),
        occlusion=np.array(occlusion, dtype=np.int64),
        frame_ids=np.array(frame_ids, dtype=str),
        points=np.concatenate(points) if points else np.zeros((0, len(feature_names)), dtype=np.float32),
        offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
    )


def gt_database_from_dataset(dataset: RadarDataset, *, classes: Sequence[str], min_points: int,
                             point_range_m: Sequence[float], progress: bool = False) -> GtDatabase:
    """:func:`build_gt_database` of every frame of ``dataset`` as loaded, range-cropped, not augmented.

    Reads each frame once (``dataset.load_frame``, so a loader's own filter such as VoD's camera view
    applies); the crop keeps objects whose centre is in ``point_range_m`` and their points in it.
    """
    ids = tqdm(dataset.frame_ids, desc=f"gt database {getattr(dataset, 'split', '')}".rstrip(), unit="frame",
               disable=not progress, leave=False)
    frames = (range_crop(dataset.load_frame(frame_id), point_range_m) for frame_id in ids)
    return build_gt_database(frames, classes=classes, min_points=min_points)


@dataclass(frozen=True)
class GtSampling:
    """Paste objects of ``database`` into a frame until each class has ``num_per_scene`` objects.

    With probability ``prob`` (one draw from ``rng`` per call, whatever ``prob`` is), for each class of
    the database in order: ``max(0, num_per_scene - objects of the class in the frame)`` objects are drawn
    uniformly without replacement from the database's objects of that class from other frames. Candidates
    are then taken in the order drawn; one whose BEV box overlaps a box of the frame (any class) or an
    accepted candidate is dropped, so fewer may be pasted. The frame's points inside the accepted boxes are
    removed, the objects' points (bit-identical to the database) appended after the others, and the boxes
    appended with their class names, labels (from ``frame.classes``) and occlusion. Frames without labels
    (``has_labels`` False) are returned unchanged.
    """

    database: GtDatabase
    num_per_scene: int = 15
    prob: float = 1.0

    def __post_init__(self) -> None:
        if self.num_per_scene < 1:
            raise ValueError(f"GtSampling: num_per_scene must be >= 1, got {self.num_per_scene}")
        if not 0.0 <= self.prob <= 1.0:
            raise ValueError(f"GtSampling: prob must be in [0, 1], got {self.prob}")

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        return self.apply(frame, rng)[0]

    def apply(self, frame: Frame, rng: np.random.Generator) -> Tuple[Frame, np.ndarray]:
        """The sampled frame and the (k,) int64 database indices pasted into it, in the order appended."""
        db = self.database
        none = np.zeros(0, dtype=np.int64)
        if rng.random() >= self.prob or not frame.has_labels or len(db) == 0:
            return frame, none
        if frame.feature_names != db.feature_names:
            raise ValueError(f"frame {frame.frame_id}: point columns {frame.feature_names} differ from "
                             f"the gt database's {db.feature_names}")
        chosen = self._accepted(frame, self._draw(frame, rng))  # (k,) database indices
        if len(chosen) == 0:
            return frame, none
        pasted = Boxes3D(torch.from_numpy(db.boxes[chosen]).to(frame.boxes.tensor))  # (k, 7)
        covered = pasted.points_in_boxes(frame.points[:, 0:3]).any(dim=1)  # (N,) scene points inside pasted boxes
        objects = torch.from_numpy(np.concatenate([db.points_of(int(k)) for k in chosen])).to(frame.points)  # (n, C)
        names = db.class_names(chosen)
        sampled = frame.replace(
            points=torch.cat([frame.points[~covered], objects]),  # (N - removed + n, C), a new tensor
            boxes=Boxes3D.cat([frame.boxes, pasted]),
            class_names=frame.class_names + names,
            labels=torch.cat([frame.labels, labels_for(names, frame.classes)]),
            occlusion=torch.cat([frame.occlusion, torch.from_numpy(db.occlusion[chosen])]),
        )
        return sampled, chosen

    def _draw(self, frame: Frame, rng: np.random.Generator) -> np.ndarray:
        """(k,) int64 candidate database indices, class after class, in the order drawn."""
        db = self.database
        other_frame = db.frame_ids != frame.frame_id  # (K,)
        drawn = []
        for c, name in enumerate(db.classes):
            missing = self.num_per_scene - sum(1 for n in frame.class_names if n == name)
            pool = np.flatnonzero(other_frame & (db.class_index == c))
            if missing > 0 and len(pool):
                drawn.append(rng.choice(pool, size=min(missing, len(pool)), replace=False))
        return np.concatenate(drawn).astype(np.int64) if drawn else np.zeros(0, dtype=np.int64)

    def _accepted(self, frame: Frame, candidates: np.ndarray) -> np.ndarray:
        """The candidates whose BEV box overlaps neither a box of the frame nor an earlier accepted one."""
        if len(candidates) == 0:
            return candidates
        cand = torch.from_numpy(self.database.boxes[candidates][:, _BEV]).double()  # (k, 5)
        scene = frame.boxes.tensor[:, _BEV].double()  # (M, 5)
        free = ~(bev_iou(cand, scene) > 0).any(dim=1).numpy()  # (k,)
        among = (bev_iou(cand, cand) > 0).numpy()  # (k, k), the diagonal is true
        keep = np.zeros(len(candidates), dtype=bool)
        for i in range(len(candidates)):
            keep[i] = free[i] and not (among[i] & keep).any()
        return candidates[keep]
