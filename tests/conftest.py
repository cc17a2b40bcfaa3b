"""Shared fixtures: the real Astyx data (skipped when absent) and tiny hand-written VoD roots."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

from mvfan.data.kitti_format import format_vod_calib
from mvfan.datasets.vod.loader import VOD_REFERENCE_CALIB

PROJECT = Path(__file__).resolve().parents[1]
ASTYX_ROOT = PROJECT.parent / "shared" / "datasets" / "astyx_hires2019"

# Kernel plans measured by the tests (train.kernels: auto) go to a folder of this test session, not
# the user's ~/.cache/mvfan; every process the tests start shares it (the environment is inherited),
# so runs that are compared with each other use the same plan.
if "MVFAN_CACHE_DIR" not in os.environ:
    os.environ["MVFAN_CACHE_DIR"] = tempfile.mkdtemp(prefix="mvfan-test-cache-")


@pytest.fixture(scope="session")
def astyx_root() -> Path:
    if not (ASTYX_ROOT / "radar_6455").is_dir():
        pytest.skip(f"real Astyx data not found at {ASTYX_ROOT} (the project's shared/ folder)")
    return ASTYX_ROOT


def write_vod_frame(root: Path, frame_id: str, points: np.ndarray, labels: str, *, calib: str = None, part: str = "training") -> None:
    """One VoD frame under root/part/ (labels=None writes no label file)."""
    for sub in ("velodyne", "calib", "label_2"):
        (root / part / sub).mkdir(parents=True, exist_ok=True)
    np.asarray(points, dtype="<f4").reshape(-1, 7).tofile(root / part / "velodyne" / f"{frame_id}.bin")
    (root / part / "calib" / f"{frame_id}.txt").write_text(calib if calib is not None else format_vod_calib(VOD_REFERENCE_CALIB))
    if labels is not None:
        (root / part / "label_2" / f"{frame_id}.txt").write_text(labels)


def write_split(root: Path, split: str, ids) -> None:
    (root / "ImageSets").mkdir(parents=True, exist_ok=True)
    (root / "ImageSets" / f"{split}.txt").write_text("".join(f"{i}\n" for i in ids))


@pytest.fixture
def vod_root(tmp_path: Path) -> Path:
    """A VoD root with two labelled frames (one empty point file) and one testing frame."""
    root = tmp_path / "radar"
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform([0, -20, -2], [50, 20, 2], (40, 3)), rng.normal(size=(40, 4))], axis=1)
    label = "Car 0 1 -1.570000 100.00 500.00 300.00 700.00 1.500000 1.800000 4.200000 1.000000 1.500000 15.000000 -1.570000 1\n"
    write_vod_frame(root, "00001", pts, label)
    write_vod_frame(root, "00003", np.zeros((0, 7)), "")
    write_vod_frame(root, "00007", pts[:5], None, part="testing")
    write_split(root, "train", ["00001", "00003"])
    write_split(root, "test", ["00007"])
    return root
