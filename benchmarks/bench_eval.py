"""Time the VoD evaluation of many frames (default 1296 frames, 30 detections each).

Simulates a VoD-format ground truth, writes one detection file per frame with exactly
``--detections`` boxes (jittered ground truth of the three classes plus random false positives),
then times `evaluate_prediction_dir` (reading files + both regions, 3D / BEV / 2D / AOS, R11 and R40),
split into reading and scoring. Target (evaluation issue): under 10 s for 1296 x 30.

    python benchmarks/bench_eval.py [--frames 1296] [--detections 30] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from mvfan.datasets.evaluate import evaluate_prediction_dir, load_ground_truth
from mvfan.datasets.vod.detection_files import read_kitti_dir, write_vod_detection_file
from mvfan.datasets.vod.loader import VodDataset
from mvfan.datasets.vod.protocol import evaluate_vod
from mvfan.eval.boxes import EvalBoxes
from mvfan.sim import write_dataset
from mvfan.structures import Boxes3D, Detections

SIZES = {0: (4.2, 1.8, 1.6), 1: (0.7, 0.6, 1.7), 2: (1.8, 0.7, 1.7)}


def write_detections(root: Path, out: Path, per_frame: int, seed: int) -> int:
    ds = VodDataset(root, "all")
    rng = np.random.default_rng(seed)
    out.mkdir()
    for fid in ds.frame_ids:
        frame = ds.load_frame(fid)
        keep = (frame.labels >= 0).numpy()
        boxes = frame.boxes.tensor.double().numpy()[keep][:per_frame]
        labels = frame.labels.numpy()[keep][:per_frame]
        boxes = boxes + np.c_[rng.normal(0, 0.15, (len(boxes), 3)), np.zeros((len(boxes), 3)), rng.normal(0, 0.05, len(boxes))]
        n_fp = per_frame - len(boxes)
        fp_labels = rng.integers(0, 3, n_fp)
        fp = np.array([[rng.uniform(2, 50), rng.uniform(-20, 20), 0.0, *SIZES[int(c)], rng.uniform(-3, 3)] for c in fp_labels]).reshape(-1, 7)
        all_boxes = np.concatenate([boxes, fp])
        scores = np.concatenate([rng.uniform(0.4, 1.0, len(boxes)), rng.uniform(0.0, 0.6, n_fp)])
        det = Detections(fid, Boxes3D(torch.tensor(all_boxes, dtype=torch.float32)), torch.tensor(scores, dtype=torch.float32),
                         torch.tensor(np.concatenate([labels, fp_labels]), dtype=torch.int64), frame.classes)
        write_vod_detection_file(out / f"{fid}.txt", det, ds.load_calib(fid))
    return len(ds.frame_ids)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1296)
    ap.add_argument("--detections", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root, pred = Path(tmp) / "vod", Path(tmp) / "pred"
        write_dataset("vod", root, args.frames, seed=args.seed, progress=False)
        ids = sorted(p.stem for p in (root / "training" / "label_2").glob("*.txt"))
        (root / "ImageSets" / "all.txt").write_text("".join(i + "\n" for i in ids))
        n = write_detections(root, pred, args.detections, args.seed)
        totals, reads, scores = [], [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            result = evaluate_prediction_dir("vod", root, pred, split="all", warn=lambda _: None)
            totals.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            dt = {f: EvalBoxes.from_kitti(o) for f, o in read_kitti_dir(pred).items()}
            gt = load_ground_truth("vod", root, "all", frame_ids=list(dt))
            reads.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            evaluate_vod(gt, dt)
            scores.append(time.perf_counter() - t0)
    print(f"VoD evaluation of {n} frames x {args.detections} detections ({torch.get_num_threads()} torch threads):")
    print(f"  end to end (read files + score): median {statistics.median(totals):.2f} s over {args.repeats} runs "
          f"(min {min(totals):.2f}, max {max(totals):.2f})")
    print(f"  reading ground truth and detection files: median {statistics.median(reads):.2f} s")
    print(f"  scoring (overlaps, both regions, 3 classes, 3D / BEV / 2D / AOS): median {statistics.median(scores):.2f} s")
    print(f"  entire-area 3D mAP|R11 of this synthetic set: {result.metrics['entire_area']['mAP']['3d']['r11']:.2f}")
    print(f"  target: under 10 s end to end -> {'met' if statistics.median(totals) < 10 else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
