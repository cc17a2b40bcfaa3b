"""Statistics of simulated frames next to those of the real Astyx release: the numbers of
docs/simulator.md. ``python -m mvfan.sim.report --format astyx --frames 200 --astyx-root PATH``."""

from __future__ import annotations

import argparse
import time
from collections import Counter
from typing import Dict, Iterable, List, NamedTuple, Optional, Sequence

import numpy as np

from mvfan.datasets.astyx.loader import AstyxDataset
from mvfan.sim.dataset import in_detection_view
from mvfan.sim.frame import simulate_frame
from mvfan.sim.profiles import PROFILES
from mvfan.sim.world import points_in_boxes

PERCENTILES = (5, 25, 50, 75, 95)


class Sample(NamedTuple):
    """One frame as a statistic sees it (simulated or real)."""

    points: np.ndarray  # (N, C) float64
    names: Sequence[str]  # feature names
    boxes: np.ndarray  # (M, 7)
    classes: Sequence[str]
    occlusion: np.ndarray


def _pct(values: np.ndarray) -> str:
    return " / ".join(f"{v:.1f}" for v in np.percentile(values, PERCENTILES)) if len(values) else "-"


def statistics(fmt: str, samples: Iterable[Sample], range_bins: Sequence[float]) -> Dict[str, str]:
    """Named, formatted statistics over frames."""
    counts, in_range, pts_all, objects = [], 0, [], []
    for s in samples:
        counts.append(len(s.points))
        in_range += int(in_detection_view(fmt, s.points[:, :3]).sum())
        pts_all.append(s.points)
        inside = points_in_boxes(s.points[:, :3], s.boxes).sum(axis=0) if len(s.boxes) else np.zeros(0)
        for k, name in enumerate(s.classes):
            objects.append((name, float(np.hypot(*s.boxes[k, :2])), int(inside[k]), int(s.occlusion[k])))
    pts = np.concatenate(pts_all)
    names = list(s.names)
    r = np.linalg.norm(pts[:, :3], axis=1)
    out = {
        "frames": str(len(counts)),
        "points per frame: mean, median (p10-p90)": f"{np.mean(counts):.0f}, {np.median(counts):.0f} ({np.percentile(counts, 10):.0f}-{np.percentile(counts, 90):.0f})",
        "points per frame in the detection range": f"{in_range / len(counts):.0f}",
        "range m, percentiles 5/25/50/75/95": _pct(r),
        "elevation deg, percentiles": _pct(np.degrees(np.arcsin(pts[:, 2] / np.maximum(r, 1e-9)))),
        "azimuth deg, percentiles": _pct(np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))),
    }
    doppler = "v_r_comp" if "v_r_comp" in names else "v_r"
    out[f"share |{doppler}| > 0.5 m/s"] = f"{np.mean(np.abs(pts[:, names.index(doppler)]) > 0.5):.3f}"
    if "rcs" in names:
        out["rcs dBsm: mean, std"] = f"{pts[:, names.index('rcs')].mean():.1f}, {pts[:, names.index('rcs')].std():.1f}"
    if "mag" in names:
        out["Mag percentiles"] = _pct(pts[:, names.index("mag")])
        out["V_r percentiles"] = _pct(pts[:, names.index("v_r")])
    out.update(_object_statistics(objects, len(counts), range_bins))
    return out


def _object_statistics(objects: List, frames: int, range_bins: Sequence[float]) -> Dict[str, str]:
    cls = np.array([o[0] for o in objects])
    rng = np.array([o[1] for o in objects])
    hits = np.array([o[2] for o in objects])
    occ = np.array([o[3] for o in objects])
    out = {
        "objects per frame": f"{len(objects) / frames:.1f}",
        "objects with >= 1 point": f"{np.mean(hits > 0):.3f}",
        "occlusion 0/1/2 shares": " / ".join(f"{np.mean(occ == k):.2f}" for k in range(3)),
    }
    cells = []
    for lo, hi in zip(range_bins[:-1], range_bins[1:]):
        m = (rng >= lo) & (rng < hi)
        if m.any():
            cells.append(f"{lo:.0f}-{hi:.0f} m: {np.mean(hits[m] > 0):.2f} ({hits[m].mean():.1f})")
    out["hit share (mean points) by object range"] = "; ".join(cells)
    for name, n in Counter(cls.tolist()).most_common():
        m = cls == name
        out[f"class {name}"] = f"{n / frames:.2f}/frame, {np.mean(hits[m] > 0):.2f} with a point, {hits[m].mean():.1f} points"
    return out


def simulated(fmt: str, frames: int, scans: int, seed: int) -> Iterable[Sample]:
    for i in range(frames):
        f = simulate_frame(fmt, i, seed, scans)
        yield Sample(f.points.astype(np.float64), f.feature_names, f.boxes, f.class_names, f.occlusion)


def real_astyx(root: str, split: str = "train") -> Iterable[Sample]:
    ds = AstyxDataset(root, split, classes=("Car",))
    for fid in ds.frame_ids:
        objects = ds.load_objects(fid)
        boxes = np.array([(*o.center, *o.dims, o.yaw) for o in objects]).reshape(-1, 7)
        yield Sample(ds.load_points(fid).astype(np.float64), ("x", "y", "z", "v_r", "mag"), boxes,
                     [o.classname for o in objects], np.array([o.occlusion for o in objects]))


def main(argv: Optional[Sequence[str]] = None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--format", choices=("vod", "astyx"), required=True)
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--scans", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--astyx-root", help="also report the real release's statistics (Astyx only)")
    args = p.parse_args(argv)
    bins = PROFILES[args.format].report_range_bins
    start = time.perf_counter()
    columns = {"simulated": statistics(args.format, simulated(args.format, args.frames, args.scans, args.seed), bins)}
    elapsed = time.perf_counter() - start
    if args.astyx_root and args.format == "astyx":
        columns["real (Astyx train)"] = statistics("astyx", real_astyx(args.astyx_root), bins)
    keys = list(dict.fromkeys(k for c in columns.values() for k in c))
    print("| statistic | " + " | ".join(columns) + " |")
    print("|---|" + "---|" * len(columns))
    for k in keys:
        print(f"| {k} | " + " | ".join(c.get(k, "-") for c in columns.values()) + " |")
    print(f"\n(simulation of {args.frames} frames: {elapsed:.1f} s, no file writing)")


if __name__ == "__main__":
    main()
