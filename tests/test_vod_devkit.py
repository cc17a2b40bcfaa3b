"""`mvfan evaluate` against the official VoD devkit itself (the `vod-tudelft` 1.0.3 package, run with numba).

As shipped, the devkit must equal `--vod-devkit-1.0.3`; with the three `+ 0.01` of its
calculate_iou_partly removed (its main branch) it must equal the default, to 1e-9, on seeded random
VoD-like cases: jittered, missed, duplicated and class-confused detections, false positives, the
other VoD classes, DontCare regions, objects outside the driving corridor and boxes under 40 px.
Skipped where numba or vod-tudelft 1.0.3 cannot be installed (``pip install numba vod-tudelft==1.0.3``).
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import math

import numpy as np
import pytest

from conftest import PROJECT, write_split, write_vod_frame
from mvfan.cli import main
from mvfan.data.kitti_format import KittiObject, camera_box_corners, project_boxes_2d, wrap_to_pi
from mvfan.datasets.vod.loader import VOD_REFERENCE_CALIB

try:
    import numba  # noqa: F401
except ImportError as exc:  # not installed, or installed against another numpy
    pytest.skip(f"the VoD devkit needs numba ({exc}); pip install numba vod-tudelft==1.0.3", allow_module_level=True)
try:
    DEVKIT_VERSION = importlib.metadata.version("vod-tudelft")
except importlib.metadata.PackageNotFoundError:
    DEVKIT_VERSION = None
if DEVKIT_VERSION != "1.0.3":
    pytest.skip(f"vod-tudelft 1.0.3 is not installed (found {DEVKIT_VERSION}); pip install numba vod-tudelft==1.0.3",
                allow_module_level=True)


def load_crosscheck():
    spec = importlib.util.spec_from_file_location("vod_devkit_crosscheck", PROJECT / "benchmarks" / "vod_devkit_crosscheck.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


CROSS = load_crosscheck()
# The devkit's own decorators (numba.jit(nopython=False)) warn under numba >= 0.59; not ours to fix.
pytestmark = pytest.mark.filterwarnings("ignore:The keyword argument 'nopython=False'")
SIZES = {"Car": (1.55, 1.8, 4.3), "Pedestrian": (1.7, 0.6, 0.6), "Cyclist": (1.7, 0.7, 1.8), "rider": (1.6, 0.6, 0.9),
         "bicycle": (1.1, 0.6, 1.8), "truck": (3.0, 2.5, 8.0), "moped_scooter": (1.3, 0.7, 1.8), "bicycle_rack": (1.0, 2.0, 4.0)}
GT_CLASSES = list(SIZES)
GT_WEIGHTS = np.array([0.35, 0.22, 0.15, 0.08, 0.07, 0.04, 0.05, 0.04])
CONFUSED = {"Car": "Cyclist", "Pedestrian": "Cyclist", "Cyclist": "Pedestrian"}
DONTCARE = "DontCare -1 -1 -10 {:.2f} {:.2f} {:.2f} {:.2f} -1 -1 -1 -1000 -1000 -1000 -10"


def kitti_object(cls, loc, hwl, ry, score=None, occluded=0, shrink_px=None):
    corners = camera_box_corners(np.array([loc]), np.array([hwl]), np.array([ry]))
    bbox = project_boxes_2d(corners, VOD_REFERENCE_CALIB)[0]
    if shrink_px is not None:  # a box under 40 px: occluded or cut by the image border
        bbox[1] = bbox[3] - shrink_px
    alpha = float(wrap_to_pi(ry - math.atan2(loc[0], loc[2])))
    return KittiObject(cls, "0" if score is None else "-1", occluded if score is None else -1, alpha, tuple(float(v) for v in bbox),
                       *hwl, tuple(loc), ry, score)


def random_case(rng, n_frames):
    """{frame_id: (label lines, detection lines)}."""
    frames = {}
    for f in range(n_frames):
        gt, dt = [], []
        for _ in range(int(rng.integers(2, 12))):
            cls = str(rng.choice(GT_CLASSES, p=GT_WEIGHTS))
            loc = (rng.uniform(-12, 12), rng.uniform(1.0, 2.0), rng.uniform(3, 48))
            hwl = tuple(s * math.exp(rng.normal(0, 0.08)) for s in SIZES[cls])
            ry = rng.uniform(-1.5 * math.pi, 0.5 * math.pi)
            shrink = rng.uniform(12, 39) if rng.random() < 0.12 else None
            obj = kitti_object(cls, loc, hwl, ry, occluded=int(rng.integers(0, 3)), shrink_px=shrink)
            gt.append(obj)
            copies = 0 if rng.random() < 0.15 else (2 if rng.random() < 0.1 else 1)  # missed, duplicated
            for k in range(copies):
                name = CONFUSED[cls] if cls in CONFUSED and rng.random() < 0.1 else cls
                if name not in CONFUSED and rng.random() < 0.5:
                    continue  # detections of the other classes are rare
                jitter = rng.normal(0, [0.12, 0.04, 0.15]) * (hwl[1] + hwl[2]) / 2 * (1 + k)  # relative to the footprint
                dloc = tuple(np.add(loc, jitter))
                dhwl = tuple(s * math.exp(rng.normal(0, 0.06)) for s in hwl)
                dt.append(kitti_object(name, dloc, dhwl, ry + rng.normal(0, 0.15), score=float(rng.uniform(0.05, 1.0)),
                                       shrink_px=shrink if shrink is None else shrink + rng.uniform(-2, 2)))
        for _ in range(int(rng.integers(0, 4))):  # false positives, inside and outside the corridor
            cls = str(rng.choice(["Car", "Pedestrian", "Cyclist", "truck"], p=[0.5, 0.25, 0.2, 0.05]))
            loc = (rng.uniform(-15, 15), rng.uniform(1.0, 2.0), rng.uniform(3, 48))
            dt.append(kitti_object(cls, loc, SIZES[cls], rng.uniform(-math.pi, math.pi), score=float(rng.uniform(0.0, 0.7))))
        lines = [o.format() for o in gt]
        for _ in range(int(rng.random() < 0.3) * int(rng.integers(1, 3))):
            x1, y1 = rng.uniform(0, 1700), rng.uniform(300, 900)
            lines.append(DONTCARE.format(x1, y1, x1 + rng.uniform(30, 200), y1 + rng.uniform(30, 200)))
        frames[f"{f:05d}"] = ("".join(line + "\n" for line in lines), "".join(o.format() + "\n" for o in dt))
    return frames


@pytest.fixture(scope="module")
def devkit(tmp_path_factory):
    return CROSS.load_devkit(CROSS.find_devkit_dir(), tmp_path_factory.mktemp("devkit"))


def score_case(devkit, root, preds, ids, capsys):
    """({variant: mvfan's JSON}, {variant: the devkit's figures}) of one case."""
    official, common = devkit
    ours, theirs = {}, {}
    for variant, flags in (("vod", []), ("vod-devkit-1.0.3", ["--vod-devkit-1.0.3"])):
        out = root.parent / f"{variant}.json"
        code = main(["evaluate", "--dataset", "vod", "--data-root", str(root), "--split", "val", "--pred-dir", str(preds),
                     "--json", str(out), *flags])
        assert code == 0, capsys.readouterr().err
        ours[variant] = json.loads(out.read_text())
        assert ours[variant].pop("protocol") == variant
        theirs[variant] = CROSS.devkit_results(official, common, root / "training" / "label_2", preds, ids, variant)
    capsys.readouterr()  # the devkit prints its progress
    return ours, theirs


def test_mvfan_evaluate_equals_the_devkit_main_branch_by_default_and_the_package_with_the_option(devkit, tmp_path, capsys):
    """Three seeded cases of 120 frames; 48 figures per case and definition (2 regions x 3 classes x
    3D / BEV / 2D / AOS x AP|R11 / AP|R40)."""
    apart = []
    for seed in (0, 1, 2):
        frames = random_case(np.random.default_rng(seed), 120)
        root, preds = tmp_path / f"case{seed}" / "radar", tmp_path / f"case{seed}" / "pred"
        preds.mkdir(parents=True)
        for frame_id, (labels, detections) in frames.items():
            write_vod_frame(root, frame_id, np.zeros((0, 7)), labels)
            (preds / f"{frame_id}.txt").write_text(detections)
        write_split(root, "val", list(frames))
        text = "".join(labels for labels, _ in frames.values())
        assert all(name in text for name in ("DontCare", "rider", "bicycle", "truck")), seed
        ours, theirs = score_case(devkit, root, preds, list(frames), capsys)
        for variant in ("vod", "vod-devkit-1.0.3"):
            for region in CROSS.REGIONS:
                for cls in CROSS.CLASSES:
                    for metric in CROSS.METRICS:
                        for recall in ("r11", "r40"):
                            mine = ours[variant][region][cls][metric][recall]
                            official_value = theirs[variant][region][cls][metric][recall]
                            assert mine == pytest.approx(official_value, abs=1e-9), (seed, variant, region, cls, metric, recall)
        values = [ours["vod"][r][c]["3d"]["r40"] for r in CROSS.REGIONS for c in CROSS.CLASSES]
        assert all(5.0 < v < 99.0 for v in values), (seed, values)  # no figure trivially 0 or capped
        apart.append(CROSS._largest(ours["vod"], ours["vod-devkit-1.0.3"]))
    # The cases tell the two definitions apart: equal to both would otherwise prove nothing.
    assert max(apart) > 0.5, apart


def test_main_branch_patch_refuses_another_devkit(devkit):
    official, _ = devkit

    class Other:
        @staticmethod
        def calculate_iou_partly(gt_annotations, dt_annotations, metric, num_parts=50):
            return gt_annotations["bbox"]

    with pytest.raises(RuntimeError, match="not vod-tudelft 1.0.3's"):
        CROSS.main_branch_iou(Other)
