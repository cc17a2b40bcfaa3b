"""Summaries of a dataset split or of one frame, for `mvfan inspect`, and the start-up check of `mvfan train`."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
import torch
from tqdm import tqdm

from mvfan.data.dataset import RadarDataset, SplitIndexProblems
from mvfan.data.transforms import points_in_range
from mvfan.errors import MvfanError
from mvfan.structures import Frame

EXAMPLES = 5


def detection_mask(ds: RadarDataset, frame: Frame, point_range_m: Sequence[float], camera_view: bool = True) -> np.ndarray:
    """Points the detector sees: inside the range and inside the dataset's view (:meth:`RadarDataset.view_mask`;
    VoD: the camera image, which its configs filter to).

    ``camera_view``: False leaves the view out, for frames a loader has filtered already.
    """
    mask = points_in_range(frame.points[:, :3], point_range_m).numpy()
    view = ds.view_mask(frame) if camera_view else None
    if view is not None:
        mask &= view
    return mask


class FrameCounts(NamedTuple):
    num_points: int
    points_in_range: int
    num_boxes: int


def frame_counts(ds: RadarDataset, frame: Frame, point_range_m: Sequence[float], camera_view: bool = True) -> FrameCounts:
    """Points, points the detector sees (:func:`detection_mask`) and labelled objects of a frame."""
    return FrameCounts(frame.num_points, int(detection_mask(ds, frame, point_range_m, camera_view).sum()), len(frame.boxes))


def _stats(values: Sequence[float]) -> Dict[str, float]:
    if not values:
        return {"mean": 0.0, "min": 0.0, "median": 0.0, "max": 0.0}
    a = np.asarray(values, dtype=np.float64)
    return {"mean": round(float(a.mean()), 2), "min": float(a.min()), "median": float(np.median(a)), "max": float(a.max())}


class _FeatureStats:
    """Min, max and mean of every point column over a split (float64 sums)."""

    def __init__(self) -> None:
        self.names: Sequence[str] = ()
        self.n = 0
        self.total = self.low = self.high = None

    def add(self, frame: Frame) -> None:
        if frame.num_points == 0:
            return
        pts = frame.points.double()
        if self.total is None:
            self.names, self.total = frame.feature_names, pts.sum(0)
            self.low, self.high = pts.min(0).values, pts.max(0).values
        else:
            self.total += pts.sum(0)
            self.low = torch.minimum(self.low, pts.min(0).values)
            self.high = torch.maximum(self.high, pts.max(0).values)
        self.n += frame.num_points

    def summary(self) -> Dict[str, Dict[str, float]]:
        if self.total is None:
            return {}
        mean = self.total / self.n
        return {
            name: {"min": round(float(lo), 4), "max": round(float(hi), 4), "mean": round(float(m), 4)}
            for name, lo, hi, m in zip(self.names, self.low, self.high, mean)
        }


def summarize_split(ds: RadarDataset, point_range_m: Sequence[float], progress: bool = True) -> Dict[str, Any]:
    """Frames, points per frame (all and in the detection range), objects per class, empty frames."""
    counts: List[int] = []
    in_range: List[int] = []
    per_class: Counter = Counter()
    occlusion: Counter = Counter()
    no_points: List[str] = []
    no_labels: List[str] = []
    objects = objects_with_points = 0
    features = _FeatureStats()
    for i in tqdm(range(len(ds)), desc=f"inspect {ds.split}", unit="frame", disable=not progress, leave=False):
        frame = ds[i]
        n = frame_counts(ds, frame, point_range_m)
        counts.append(n.num_points)
        features.add(frame)
        in_range.append(n.points_in_range)
        per_class.update(frame.class_names)
        occlusion.update(frame.occlusion.tolist())
        if n.num_points == 0:
            no_points.append(frame.frame_id)
        if n.num_boxes == 0:
            no_labels.append(frame.frame_id)
        if len(frame.boxes):
            inside = frame.boxes.points_in_boxes(frame.points[:, :3]).any(dim=0)
            objects += len(frame.boxes)
            objects_with_points += int(inside.sum())
    return {
        "root": str(ds.root),
        "split": ds.split,
        "frames": len(ds),
        "feature_names": list(ds[0].feature_names) if len(ds) else [],
        "points_per_frame": _stats(counts),
        "points_in_range_per_frame": _stats(in_range),
        "point_range_m": list(point_range_m),
        "point_features": features.summary(),
        "objects_per_class": dict(sorted(per_class.items(), key=lambda kv: (-kv[1], kv[0]))),
        "objects_by_occlusion": {str(k): v for k, v in sorted(occlusion.items())},
        "objects_with_points_share": round(objects_with_points / objects, 4) if objects else 0.0,
        "frames_without_points": {"count": len(no_points), "examples": no_points[:EXAMPLES]},
        "frames_without_labels": {"count": len(no_labels), "examples": no_labels[:EXAMPLES]},
    }


def describe_frame(ds: RadarDataset, frame_id: str, point_range_m: Sequence[float]) -> Dict[str, Any]:
    """One frame's points and boxes in the radar frame."""
    if frame_id not in ds.frame_ids:
        raise MvfanError(f"--frame: {frame_id!r} is not in split {ds.split!r} of {ds.root} ({len(ds)} frames, e.g. {', '.join(ds.frame_ids[:3])})")
    frame = ds[ds.frame_ids.index(frame_id)]
    inside = frame.boxes.points_in_boxes(frame.points[:, :3]).sum(dim=0).tolist() if len(frame.boxes) else []
    boxes = [
        {"class": name, "label": int(label), "occlusion": int(occ), "box": [round(float(v), 4) for v in box], "points_inside": int(n)}
        for name, label, occ, box, n in zip(frame.class_names, frame.labels, frame.occlusion, frame.boxes.tensor.tolist(), inside)
    ]
    return {
        "frame_id": frame.frame_id,
        "split": ds.split,
        "feature_names": list(frame.feature_names),
        "num_points": frame.num_points,
        "points_in_range": int(detection_mask(ds, frame, point_range_m).sum()),
        "box_fields": ["x", "y", "z", "l", "w", "h", "yaw"],
        "boxes": boxes,
        "points": [[round(float(v), 5) for v in row] for row in frame.points.tolist()],
    }


def format_summary(s: Dict[str, Any]) -> str:
    ppf, pir = s["points_per_frame"], s["points_in_range_per_frame"]
    lines = [
        f"{s['root']}  split {s['split']}: {s['frames']} frames, features {' '.join(s['feature_names'])}",
        f"points per frame      mean {ppf['mean']:.1f}  min {ppf['min']:.0f}  median {ppf['median']:.0f}  max {ppf['max']:.0f}",
        f"  in detection range  mean {pir['mean']:.1f}  min {pir['min']:.0f}  median {pir['median']:.0f}  max {pir['max']:.0f}  (range {s['point_range_m']})",
        "point features        " + ("no points" if not s["point_features"] else "min / mean / max"),
        *(f"  {k:<19} {v['min']:9.2f} / {v['mean']:9.2f} / {v['max']:9.2f}" for k, v in s["point_features"].items()),
        "objects per class     " + ("  ".join(f"{k} {v}" for k, v in s["objects_per_class"].items()) or "none"),
        "objects by occlusion  " + ("  ".join(f"{k}: {v}" for k, v in s["objects_by_occlusion"].items()) or "none"),
        f"objects with >= 1 point inside: {100 * s['objects_with_points_share']:.1f}%",
    ]
    for key, text in (("frames_without_points", "frames without points"), ("frames_without_labels", "frames without labels")):
        entry = s[key]
        examples = f" (e.g. {', '.join(entry['examples'])})" if entry["examples"] else ""
        lines.append(f"{text}: {entry['count']}{examples}")
    return "\n".join(lines)


def format_frame(d: Dict[str, Any], max_points: int = 20) -> str:
    lines = [
        f"frame {d['frame_id']} (split {d['split']}): {d['num_points']} points, {d['points_in_range']} in detection range; features {' '.join(d['feature_names'])}",
        f"{len(d['boxes'])} boxes (radar frame: x y z l w h yaw):",
    ]
    for b in d["boxes"]:
        box = " ".join(f"{v:8.3f}" for v in b["box"])
        lines.append(f"  {b['class']:<14} {box}  occlusion {b['occlusion']}  points {b['points_inside']}")
    shown = d["points"][:max_points]
    lines.append(f"points ({len(shown)} of {d['num_points']} shown; --json prints all):")
    lines += ["  " + " ".join(f"{v:9.3f}" for v in row) for row in shown]
    return "\n".join(lines)


# --------------------------------------------------------------------------- the start-up check of `mvfan train`


class SplitCheckError(MvfanError):
    """The start-up check found frames of a split that training cannot use (the message lists them)."""


@dataclass
class SplitCheck:
    """What the start-up check found in one split.

    Errors (the frames cannot be used; ``train.skip_bad_frames`` leaves them out): ids listed twice,
    frames with missing files, frames whose files do not read. Warnings (legitimate in radar data;
    the frames take part): frames without any point in the detection range, frames without labels.
    Each list holds ``(frame id, detail)`` pairs.
    """

    split: str
    split_file: str
    listed: int
    point_range_m: Tuple[float, ...]
    duplicates: List[Tuple[str, str]] = field(default_factory=list)
    missing: List[Tuple[str, str]] = field(default_factory=list)
    unreadable: List[Tuple[str, str]] = field(default_factory=list)
    without_points: List[str] = field(default_factory=list)
    without_points_in_range: List[str] = field(default_factory=list)
    without_labels: List[str] = field(default_factory=list)

    @property
    def bad_frames(self) -> List[str]:
        """Frames to leave out (a repeated listing is left out already; its first listing is used)."""
        return [f for f, _ in self.missing + self.unreadable]

    @property
    def has_errors(self) -> bool:
        return bool(self.duplicates or self.missing or self.unreadable)

    def _errors(self) -> List[Tuple[str, List[Tuple[str, str]]]]:
        return [(what, items) for what, items in (("listed twice", self.duplicates), ("with missing files", self.missing),
                                                  ("unreadable", self.unreadable)) if items]

    def format_errors(self) -> str:
        """The error the run stops with: count and first examples of each kind."""
        bad = len(self.duplicates) + len(self.bad_frames)
        lines = [f"split {self.split!r} ({self.split_file}): {bad} of {self.listed} listed frames cannot be used:"]
        for what, items in self._errors():
            examples = "; ".join(f"{f} ({detail})" for f, detail in items[:EXAMPLES])
            lines.append(f"  {len(items)} {what}: {examples}{'; ...' if len(items) > EXAMPLES else ''}")
        lines.append(f"fix the split list or the files, or set train.skip_bad_frames=true (mvfan train --skip-bad-frames) "
                     f"to train on the {self.listed - bad} others")
        return "\n".join(lines)

    def format_skipped(self) -> str:
        parts = [f"{len(items)} {what} ({_examples([f for f, _ in items])})" for what, items in self._errors()]
        bad = len(self.duplicates) + len(self.bad_frames)
        return (f"split {self.split!r}: left out {bad} of {self.listed} listed frames (train.skip_bad_frames): "
                f"{', '.join(parts)}; {self.listed - bad} frames remain")

    def format_warnings(self) -> Optional[str]:
        """One line about frames without points in range or without labels; None when there are none."""
        parts = []
        if self.without_points_in_range:
            empty = f"; {len(self.without_points)} of them without any point" if self.without_points else ""
            parts.append(f"{len(self.without_points_in_range)} without points in the range {list(self.point_range_m)} "
                         f"({_examples(self.without_points_in_range)}{empty})")
        if self.without_labels:
            parts.append(f"{len(self.without_labels)} without labels ({_examples(self.without_labels)})")
        if not parts:
            return None
        return f"split {self.split!r}: {'; '.join(parts)}; they take part as they are (radar frames may hold no object or no return)"


def _examples(ids: Sequence[str]) -> str:
    return "e.g. " + ", ".join(ids[:EXAMPLES]) + (", ..." if len(ids) > EXAMPLES else "")


def check_split(ds: RadarDataset, index: SplitIndexProblems, point_range_m: Sequence[float], progress: bool = False) -> SplitCheck:
    """Read every frame of ``ds`` once and sort out what cannot be used from what is merely empty.

    ``index`` holds what the constructor recorded (built inside
    :func:`mvfan.data.dataset.collect_split_problems`). Frames are loaded without transforms; a
    loader's own filter (VoD's camera view) applies, as in training.
    """
    check = SplitCheck(ds.split, index.split_file, index.listed, tuple(point_range_m),
                       duplicates=[(f, f"line {line}, first on line {first}") for f, line, first in index.duplicates],
                       missing=[(f, problem) for f, _, problem in index.missing])
    missing = {f for f, _ in check.missing}
    for frame_id in tqdm(ds.frame_ids, desc=f"check {ds.split}", unit="frame", disable=not progress, leave=False):
        if frame_id in missing:
            continue
        try:
            frame = ds.load_frame(frame_id)
        except MvfanError as err:
            check.unreadable.append((frame_id, str(err)))
            continue
        n = frame_counts(ds, frame, point_range_m, camera_view=False)
        if n.num_points == 0:
            check.without_points.append(frame_id)
        if n.points_in_range == 0:
            check.without_points_in_range.append(frame_id)
        if n.num_boxes == 0:
            check.without_labels.append(frame_id)
    return check
