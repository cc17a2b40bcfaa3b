"""What a trained Astyx (or VoD) checkpoint does on a split, for finding out why a variant wins or loses.

Runs the checkpoint (the optimised inference path, in its training precision) over ``--split`` and prints:

* **points**: in-range points per frame, the share inside a ground-truth box of a detection class
  (foreground), and each radar feature's mean and spread on foreground and background points;
* **Positional Map** (models with one): ``A = sigmoid(foreground logit)`` against the foreground
  mask: mean A on foreground / background points, recall and precision at A >= 0.5, ROC AUC;
* **detections**: detections per frame, and the share of ground-truth objects that some detection
  (score above the model's threshold) overlaps at BEV IoU >= 0.5 and at 3D IoU >= 0.5;
* **attention** (models with attention maps): for the Positional Map (``pm``) and each radar assisted
  block (``fa0``, ...) the statistics of :mod:`mvfan.engine.diagnostics` over the first ``--frames``
  frames, in evaluation mode: logit quantiles, the share of sigmoid weights above 0.99 and below
  0.01 (saturation), the median effective number of points per row as a share of the frame;
* **boxes**: each ground-truth object is matched to the highest-scoring unused detection of its
  class with BEV IoU >= 0.5; over the matches the median ``|dz|`` (m), the median yaw error
  (degrees, in [0, 180]) and the share of matches whose 3D IoU reaches 0.5;
* **radar features at test time**: the headline AP (and, for Astyx, moderate 3D R40 and BEV R11 /
  R40), then again with each radar feature replaced by
  its split mean (the information removed, the scale kept): how much the trained model uses it.

    python benchmarks/astyx_diagnose.py --checkpoint runs/astyx/mvfan/seed_0/checkpoints/last.pt \\
        --data-root ../shared/datasets/astyx_hires2019 --split dev_val [--json diag.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch

from mvfan.data.collate import collate
from mvfan.datasets import DATASETS
from mvfan.datasets.build import build_dataset
from mvfan.datasets.evaluate import evaluate_detections
from mvfan.engine.checkpoint import load_model
from mvfan.engine.diagnostics import attention_statistics, recording
from mvfan.engine.fast_inference import optimize_for_inference
from mvfan.engine.precision import autocast
from mvfan.errors import MvfanError
from mvfan.eval.protocol import metric_at
from mvfan.model.detector import foreground_mask
from mvfan.ops.iou import bev_iou, boxes3d_iou, boxes3d_iou_pairwise
from mvfan.structures import PointBatch


def _loader(ds, batch_size: int):
    return torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=False, collate_fn=collate, num_workers=0)


def _with_column(batch, name: str, value: float):
    """The batch with point column ``name`` set to ``value`` everywhere."""
    pts = batch.points
    column = pts.feature_names.index(name)
    data = pts.points.clone()
    data[:, column] = value
    return dataclasses.replace(batch, points=PointBatch(data, pts.offsets, pts.feature_names))


def roc_auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U with mid-ranks for ties); NaN without both classes."""
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(scores, kind="stable")
    ranks = np.empty(len(scores), dtype=np.float64)
    sorted_scores = scores[order]
    # mid-ranks of tied runs
    _, first, counts = np.unique(sorted_scores, return_index=True, return_counts=True)
    mid = first + (counts - 1) / 2.0 + 1.0
    ranks[order] = np.repeat(mid, counts)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


@torch.no_grad()
def attention_report(model: torch.nn.Module, frames: List, precision: str, device: torch.device) -> Dict:
    """The attention statistics of ``model`` (evaluation mode) over ``frames``, one forward of them all."""
    if not frames:
        return {}
    batch = collate(frames).to(device)
    with recording(model) as records, autocast(precision, device):
        model(batch.points)
    return {name: attention_statistics(recs)[0] for name, recs in records.items() if recs}


def box_errors(ds, detections) -> Dict:
    """|dz|, yaw error and 3D IoU of the matches at BEV IoU >= 0.5 (module docstring), every class together."""
    dz, dyaw, iou3d, gt_count = [], [], [], 0
    for i, det in enumerate(detections):
        frame = ds[i]
        keep = frame.labels >= 0
        gt, gt_labels = frame.boxes.tensor[keep].float(), frame.labels[keep]
        gt_count += len(gt)
        if len(gt) == 0 or len(det.boxes) == 0:
            continue
        order = torch.argsort(det.scores, descending=True, stable=True)
        boxes, labels = det.boxes.tensor[order].float(), det.labels[order]
        bev = bev_iou(boxes[:, [0, 1, 3, 4, 6]], gt[:, [0, 1, 3, 4, 6]])  # (D, M)
        used = torch.zeros(len(boxes), dtype=torch.bool)
        for j in range(len(gt)):
            free = torch.nonzero((bev[:, j] >= 0.5) & (labels == gt_labels[j]) & ~used).flatten()
            if free.numel() == 0:
                continue
            d = int(free[0])  # the highest-scoring one
            used[d] = True
            dz.append(abs(float(boxes[d, 2] - gt[j, 2])))
            diff = float(boxes[d, 6] - gt[j, 6])
            dyaw.append(abs(math.degrees(math.atan2(math.sin(diff), math.cos(diff)))))
            iou3d.append(float(boxes3d_iou_pairwise(boxes[d:d + 1], gt[j:j + 1])[0]))
    out: Dict = {"gt_objects": gt_count, "bev_matches": len(dz)}
    if dz:
        out.update({"median_abs_dz_m": float(np.median(dz)), "median_yaw_error_deg": float(np.median(dyaw)),
                    "share_3d_iou_0.5": float(np.mean(np.asarray(iou3d) >= 0.5))})
    return out


@torch.no_grad()
def run_pass(net, ds, precision: str, device, batch_size: int, column: Optional[str] = None, value: float = 0.0,
             collect: bool = False) -> Dict:
    dets, feats, fg, pm_scores = [], [], [], []
    recall = {"gt": 0, "bev": 0, "3d": 0}
    for batch in _loader(ds, batch_size):
        if column is not None:
            batch = _with_column(batch, column, value)
        points = batch.points.to(device)
        with autocast(precision, device):
            out = net(points)
        frame_dets = [d.to("cpu") for d in net.decode(out, batch.frame_ids)]
        dets.extend(frame_dets)
        if not collect:
            continue
        mask = foreground_mask(out.points_xyz, out.point_offsets, batch).cpu()
        fg.append(mask.numpy())
        # the in-range points' features, in the order of the model's kept points
        kept = getattr(net, "model", net)._kept_points(batch.points)
        feats.append(kept.points.float().numpy())
        if out.aux_logits is not None:
            pm_scores.append(torch.sigmoid(out.aux_logits.float()[:, 1]).cpu().numpy())
        for b, det in enumerate(frame_dets):
            keep = batch.labels_of(b) >= 0
            gt = batch.boxes_of(b).tensor[keep].float()
            recall["gt"] += len(gt)
            if len(gt) and len(det.boxes):
                boxes = det.boxes.tensor.float()
                bev = bev_iou(boxes[:, [0, 1, 3, 4, 6]], gt[:, [0, 1, 3, 4, 6]])
                iou3d = boxes3d_iou(boxes, gt)
                recall["bev"] += int((bev.max(dim=0).values >= 0.5).sum())
                recall["3d"] += int((iou3d.max(dim=0).values >= 0.5).sum())
    result = {"detections": dets}
    if collect:
        result.update(fg=np.concatenate(fg) if fg else np.zeros(0, bool), feats=np.concatenate(feats) if feats else None,
                      pm=np.concatenate(pm_scores) if pm_scores else None, recall=recall)
    return result


def diagnose(checkpoint: str, data_root: Optional[str], split: str, batch_size: int = 4, device: str = "cpu",
             frames: int = 8, precision: str = "train") -> Dict:
    """The report of one checkpoint; ``precision`` ``train``: its training precision where that is fp32 or bf16, else fp32."""
    dev = torch.device(device)
    model, cfg, _ = load_model(checkpoint, dev)
    if precision == "train":
        precision = cfg.train.precision if cfg.train.precision in ("fp32", "bf16") else "fp32"
    ds = build_dataset(cfg, split, train=False, root=data_root)
    net = optimize_for_inference(model, precision, device=dev)
    headline = DATASETS[cfg.data.dataset].headline_metric
    base = run_pass(net, ds, precision, dev, batch_size, collect=True)
    names = list(cfg.data.point_features)
    fg = base["fg"]
    n_frames = len(ds)
    report: Dict = {"checkpoint": checkpoint, "split": split, "frames": n_frames, "precision": precision,
                    "switches": {"multi_view": cfg.model.multi_view, "positional_map": cfg.model.positional_map,
                                 "radar_assisted": cfg.model.radar_assisted}}
    report["points"] = {"per_frame": round(len(fg) / max(n_frames, 1), 1), "foreground_share": float(fg.mean()) if len(fg) else 0.0,
                        "features": {}}
    feats = base["feats"]
    for i, name in enumerate(names[3:], start=3):
        col = feats[:, i]
        report["points"]["features"][name] = {
            part: {"mean": float(col[m].mean()), "std": float(col[m].std())} if m.any() else None
            for part, m in (("foreground", fg), ("background", ~fg))}
    if base["pm"] is not None:
        a = base["pm"]
        hit = a >= 0.5
        report["positional_map"] = {
            "mean_A_foreground": float(a[fg].mean()) if fg.any() else None,
            "mean_A_background": float(a[~fg].mean()) if (~fg).any() else None,
            "recall_at_0.5": float(hit[fg].mean()) if fg.any() else None,
            "precision_at_0.5": float(fg[hit].mean()) if hit.any() else None,
            "roc_auc": roc_auc(a, fg)}
    rec = base["recall"]
    report["boxes"] = box_errors(ds, base["detections"])
    attention = attention_report(model, [ds[i] for i in range(min(frames, n_frames))], precision, dev)
    if attention:
        report["attention"] = attention
    report["detections"] = {"per_frame": round(sum(len(d.boxes) for d in base["detections"]) / max(n_frames, 1), 1),
                            "gt_objects": rec["gt"],
                            "gt_found_bev_0.5": rec["bev"] / rec["gt"] if rec["gt"] else None,
                            "gt_found_3d_0.5": rec["3d"] / rec["gt"] if rec["gt"] else None}
    # The headline and its neighbours: AP|R11 at low AP is dominated by the top few detections, so R40 and BEV too.
    figures = [headline] + [headline.replace(".3d.r11", tail) for tail in (".3d.r40", ".bev.r11", ".bev.r40")
                            if headline.endswith(".3d.r11")]
    pick = lambda dets: {f: round(metric_at(evaluate_detections(ds, dets).metrics, f), 4) for f in figures}  # noqa: E731
    scores = {"as_is": pick(base["detections"])}
    for name in cfg.data.radar_features:
        mean = float(feats[:, names.index(name)].mean()) if len(feats) else 0.0
        dets = run_pass(net, ds, precision, dev, batch_size, column=name, value=mean)["detections"]
        scores[f"{name}_replaced_by_mean"] = pick(dets)
    report["test_time_feature_removal"] = scores
    return report


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, nargs="+", help="checkpoint file(s), e.g. RUN/checkpoints/last.pt")
    parser.add_argument("--data-root", default=None, help="dataset root (default: the checkpoint's data.root)")
    parser.add_argument("--split", default="val")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--frames", type=int, default=8, help="frames of the attention statistics (default 8)")
    parser.add_argument("--precision", choices=("train", "fp32", "bf16"), default="train",
                        help="inference precision (default train: the checkpoint's train.precision if fp32 or bf16, else fp32)")
    parser.add_argument("--json", default=None, help="also write the reports (a list) to this file")
    args = parser.parse_args(argv)
    reports: List[Dict] = []
    try:
        for ckpt in args.checkpoint:
            report = diagnose(ckpt, args.data_root, args.split, args.batch_size, args.device, args.frames, args.precision)
            reports.append(report)
            print(json.dumps(report, indent=2))
    except MvfanError as err:
        print(f"astyx_diagnose: error: {err}", file=sys.stderr)
        return 2
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(reports, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
