"""Figures of a split: which frames to draw, and drawing them with a model's detections."""

from __future__ import annotations

from pathlib import Path
from typing import List, Mapping, Optional

from mvfan.data.collate import collate
from mvfan.engine.inference import predict_batch
from mvfan.errors import MvfanError
from mvfan.eval.detection_files import frame_file
from mvfan.structures import Detections
from mvfan.viz.bev import render_frame

__all__ = ["pick_frames", "render_figures"]


def pick_frames(dataset, wanted: List[str], count: int) -> List[int]:
    """Indices of the named frames, or of the ``count`` frames with the most labelled objects."""
    index = {f: i for i, f in enumerate(dataset.frame_ids)}
    if wanted:
        unknown = [f for f in wanted if f not in index]
        if unknown:
            raise MvfanError(f"--frame {unknown[0]}: not in this split ({len(dataset)} frames, e.g. {', '.join(dataset.frame_ids[:3])})")
        return [index[f] for f in wanted]
    if count < 1:
        raise MvfanError(f"--num-frames: must be >= 1, got {count}")
    counts = [(-int((dataset[i].labels >= 0).sum()), i) for i in range(len(dataset))]
    return [i for _, i in sorted(counts)[:count]]


def render_figures(model, cfg, dataset, indices: List[int], out: Path, *, device, precision: str,
                   score_threshold: float, detections: Optional[Mapping[str, Detections]] = None) -> List[Path]:
    """One BEV PNG per frame with the model's detections (``detections`` by frame id when already predicted)."""
    model.eval()
    paths = []
    for i in indices:
        frame = dataset[i]
        path = frame_file(out, frame.frame_id, ".png", "figures")  # never a path outside ``out``
        if detections is not None and frame.frame_id in detections:
            det = detections[frame.frame_id]
        else:
            det = predict_batch(model, collate([frame]), device, precision)[0]
        paths.append(render_frame(path, frame, det, point_range_m=cfg.data.point_range_m,
                                  score_threshold=score_threshold,
                                  title=f"{cfg.data.dataset} frame {frame.frame_id}: ground truth and predictions (score >= {score_threshold:g})"))
    return paths
