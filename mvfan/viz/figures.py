"""Figures of a split: which frames to draw, and drawing them with the detections they are handed."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, List, Tuple

from mvfan.errors import MvfanError
from mvfan.eval.detection_files import frame_file
from mvfan.structures import Detections, Frame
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


def render_figures(cfg, frames: Iterable[Tuple[Frame, Detections]], out: Path, *, score_threshold: float) -> List[Path]:
    """One BEV PNG per (frame, its detections), ``out/<frame_id>.png``, each written as its pair arrives.

    ``frames`` may be a generator that predicts each frame when it is asked for (``mvfan visualize``):
    an interruption then leaves the figures drawn so far, each complete.
    """
    paths = []
    for frame, det in frames:
        path = frame_file(out, frame.frame_id, ".png", "figures")  # never a path outside ``out``
        paths.append(render_frame(path, frame, det, point_range_m=cfg.data.point_range_m,
                                  score_threshold=score_threshold,
                                  title=f"{cfg.data.dataset} frame {frame.frame_id}: ground truth and predictions (score >= {score_threshold:g})"))
    return paths
