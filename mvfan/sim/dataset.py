"""Write a whole simulated dataset in the on-disk layout of VoD or Astyx, with a summary."""

from __future__ import annotations

import functools
import json
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, Tuple

import numpy as np
import torch
from tqdm import tqdm

from mvfan.config import load_config
from mvfan.data.transforms import points_in_range
from mvfan.errors import MvfanError, PathLike
from mvfan.io import write_atomic
from mvfan.sim.frame import SimFrame, profile_for, simulate_frame
from mvfan.sim.profiles import PROFILES
from mvfan.sim.world import points_in_boxes

MOVING_THRESHOLD_MS = 0.5


def write_split_lists(folder: Path, splits: Dict[str, list]) -> None:
    """``ImageSets/<name>.txt``: one frame id a line."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, ids in splits.items():
        write_atomic(folder / f"{name}.txt", "".join(f"{i}\n" for i in ids))


@dataclass
class SimulationSummary:
    """Statistics of a written dataset (all per frame unless named otherwise)."""

    fmt: str
    frames: int
    scans: int
    seed: int
    out_dir: str
    seconds: float = 0.0
    mean_points_per_frame: float = 0.0
    points_per_frame_p5_p95: Tuple[float, float] = (0.0, 0.0)
    mean_points_in_range: float = 0.0
    points_in_range_definition: str = ""
    moving_share: float = 0.0
    moving_share_definition: str = ""
    objects_per_class: Dict[str, int] = field(default_factory=dict)
    objects_with_points_share: float = 0.0

    def format(self) -> str:
        """Human-readable lines, as the command line prints them."""
        classes = ", ".join(f"{k} {v}" for k, v in sorted(self.objects_per_class.items(), key=lambda kv: -kv[1]))
        lo, hi = self.points_per_frame_p5_p95
        return "\n".join([
            f"simulated {self.frames} {self.fmt} frames ({self.scans} scan{'s' if self.scans > 1 else ''}, seed {self.seed}) "
            f"in {self.seconds:.1f} s -> {self.out_dir}",
            f"points per frame: mean {self.mean_points_per_frame:.1f} (5-95%: {lo:.0f}-{hi:.0f})",
            f"points per frame in range: mean {self.mean_points_in_range:.1f} ({self.points_in_range_definition})",
            f"moving share: {100 * self.moving_share:.1f}% of points ({self.moving_share_definition})",
            f"annotated objects: {sum(self.objects_per_class.values())} ({classes})",
            f"annotated objects with >= 1 radar point: {100 * self.objects_with_points_share:.1f}%",
        ])


@functools.lru_cache(maxsize=None)
def detection_range_m(fmt: str) -> Tuple[float, ...]:
    """``data.point_range_m`` of the dataset's built-in config (read once)."""
    return load_config(fmt).data.point_range_m


def in_detection_view(fmt: str, xyz: np.ndarray) -> np.ndarray:
    """(N,) points inside the detection range of the dataset's built-in config (half-open, as the
    range crop) and inside the format's camera view where it has one (VoD: the camera image)."""
    mask = points_in_range(torch.from_numpy(np.asarray(xyz, dtype=np.float64)), detection_range_m(fmt)).numpy()
    camera_view = PROFILES[fmt].camera_view
    return mask & camera_view(xyz) if camera_view is not None else mask


class _Stats:
    """Running statistics over frames."""

    def __init__(self, fmt: str) -> None:
        self.fmt = fmt
        self.points, self.in_range, self.moving = [], 0, 0
        self.classes: Counter = Counter()
        self.objects = self.hit = 0

    def add(self, frame: SimFrame) -> None:
        pts = frame.points.astype(np.float64)
        self.points.append(len(pts))
        xyz = pts[:, :3]
        self.in_range += int(in_detection_view(self.fmt, xyz).sum())
        doppler = pts[:, frame.feature_names.index(PROFILES[self.fmt].moving_column)]
        self.moving += int((np.abs(doppler) > MOVING_THRESHOLD_MS).sum())
        self.classes.update(frame.class_names)
        self.objects += len(frame.class_names)
        if len(frame.class_names):
            self.hit += int(points_in_boxes(xyz, frame.boxes).any(axis=0).sum())

    def summary(self, summary: SimulationSummary) -> SimulationSummary:
        n = max(len(self.points), 1)
        total = max(sum(self.points), 1)
        summary.mean_points_per_frame = float(np.mean(self.points)) if self.points else 0.0
        summary.points_per_frame_p5_p95 = tuple(float(v) for v in np.percentile(self.points or [0], [5, 95]))
        summary.mean_points_in_range = self.in_range / n
        r = detection_range_m(self.fmt)
        profile = PROFILES[self.fmt]
        summary.points_in_range_definition = f"x {r[0]:g}..{r[3]:g}, y {r[1]:g}..{r[4]:g}, z {r[2]:g}..{r[5]:g} m" + (
            " and in the camera image" if profile.camera_view is not None else "")
        summary.moving_share = self.moving / total
        summary.moving_share_definition = profile.moving_definition
        summary.objects_per_class = dict(self.classes)
        summary.objects_with_points_share = self.hit / max(self.objects, 1)
        return summary


def _prepare(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise MvfanError(f"--out {out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise MvfanError(f"--out {out}: folder exists and is not empty (pass overwrite=True / --overwrite to write into it)")
    out.mkdir(parents=True, exist_ok=True)
    # The split lists and the manifest are written last: until then (an interrupted or failed run) no
    # loader takes the folder for a dataset. Those of an older dataset being overwritten go first.
    for name in ("ImageSets/train.txt", "ImageSets/val.txt", "simulation.json", "dataset.json"):
        (out / name).unlink(missing_ok=True)


def write_dataset(fmt: str, out_dir: PathLike, frames: int, scans: int = 1, seed: int = 0, progress: bool = True,
                  val_fraction: float = 0.2, overwrite: bool = False) -> SimulationSummary:
    """Simulate ``frames`` frames and write them under ``out_dir`` in the layout of ``fmt``.

    VoD: ``ImageSets/{train,val}.txt`` and ``training/{velodyne,calib,label_2}/NNNNN.*``.
    Astyx: ``{radar_6455,groundtruth_obj3d,calibration}/NNNNNN.*``, ``dataset.json`` and
    ``ImageSets/{train,val}.txt``. The last ``val_fraction`` of the frames form the val list.
    Both get ``simulation.json`` (the parameters and this summary). Frame files are written
    atomically, the split lists and manifests last: an interrupted run leaves frames without split
    lists, which no loader reads. Raises MvfanError for a bad format/scan count or a non-empty
    ``out_dir`` (unless ``overwrite``; files of the same names are then replaced, the old split lists
    and manifests removed first, others left alone).
    """
    profile_for(fmt, scans)
    if frames < 1:
        raise MvfanError(f"frames: expected a positive number, got {frames}")
    if not 0.0 <= val_fraction < 1.0:
        raise MvfanError(f"val_fraction: expected a value in [0, 1), got {val_fraction}")
    out = Path(out_dir)
    try:
        return _write(fmt, out, frames, scans, seed, progress, val_fraction, overwrite)
    except OSError as err:
        raise MvfanError(f"--out {out}: cannot write {err.filename or out}: {err.strerror or err}") from None


def _write(fmt: str, out: Path, frames: int, scans: int, seed: int, progress: bool, val_fraction: float,
           overwrite: bool) -> SimulationSummary:
    _prepare(out, overwrite)
    start = time.perf_counter()
    stats, ids = _Stats(fmt), []
    profile = PROFILES[fmt]
    profile.make_folders(out)
    for index in tqdm(range(frames), desc=f"simulate {fmt}", unit="frame", disable=not progress):
        frame = simulate_frame(fmt, index, seed, scans)
        profile.write_frame(out, frame, index)
        stats.add(frame)
        ids.append(frame.frame_id)
    n_val = int(round(frames * val_fraction))
    write_split_lists(out / "ImageSets", {"train": ids[: frames - n_val], "val": ids[frames - n_val :]})
    summary = stats.summary(SimulationSummary(fmt, frames, scans, seed, str(out)))
    summary.seconds = time.perf_counter() - start
    _write_manifest(out, summary, ids)
    return summary


def _write_manifest(out: Path, summary: SimulationSummary, ids) -> None:
    info = {"generator": "mvfan.sim", "summary": asdict(summary)}
    write_atomic(out / "simulation.json", json.dumps(info, indent=2, sort_keys=True) + "\n")
    write_manifest = PROFILES[summary.fmt].write_manifest
    if write_manifest is not None:
        write_manifest(out, list(ids))
