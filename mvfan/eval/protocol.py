"""What both protocols share: selecting one class's boxes, and the result container."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Optional

import numpy as np

from mvfan.errors import MvfanError, PathLike
from mvfan.eval.boxes import EvalBoxes
from mvfan.eval.kitti_ap import MatchInput
from mvfan.io import write_atomic


def match_input(gt: EvalBoxes, dt: EvalBoxes, overlaps: np.ndarray, gt_flags: np.ndarray, dt_flags: np.ndarray,
                dontcare_overlaps: Optional[np.ndarray] = None) -> MatchInput:
    """One frame's MatchInput, leaving out the boxes flagged -1 (they never take part)."""
    g = np.nonzero(gt_flags != -1)[0]
    d = np.nonzero(dt_flags != -1)[0]
    return MatchInput(
        overlaps=overlaps[np.ix_(d, g)], gt_flags=gt_flags[g], dt_flags=dt_flags[d], dt_scores=dt.scores[d],
        gt_alpha=gt.alpha[g], dt_alpha=dt.alpha[d],
        dontcare_overlaps=None if dontcare_overlaps is None else dontcare_overlaps[d],
    )


@dataclass(frozen=True)
class ProtocolResult:
    """An evaluation's figures.

    ``metrics`` is the stable JSON layout of docs/evaluation.md (percentages, as printed);
    ``num_valid_gt[region_or_level][class]`` counts the ground truth that is not ignored.
    """

    protocol: str
    metrics: Dict[str, Dict[str, Dict[str, Dict[str, float]]]]
    num_valid_gt: Dict[str, Dict[str, int]]
    num_frames: int
    notes: tuple = field(default_factory=tuple)

    def to_json(self) -> Dict:
        """The JSON document of ``--json``: ``{"protocol": name, **metrics}`` (docs/evaluation.md)."""
        return {"protocol": self.protocol, **self.metrics}

    def write_json(self, path: PathLike) -> None:
        """Write the figures as JSON, atomically: a failed or interrupted write leaves an older file as it was."""
        try:
            write_atomic(Path(path), json.dumps(self.to_json(), indent=2) + "\n")
        except OSError as exc:
            raise MvfanError(f"cannot write {path}: {exc.strerror or exc}") from exc


def metric_at(metrics: Dict, path: str) -> float:
    """The value at a dotted path of an evaluation JSON (``"entire_area.mAP.3d.r11"``)."""
    node = metrics
    for depth, key in enumerate(path.split(".")):
        if not isinstance(node, dict) or key not in node:
            options = ", ".join(map(str, node)) if isinstance(node, dict) else "none (a number)"
            raise MvfanError(f"metric {path!r}: no key {key!r} after {'.'.join(path.split('.')[:depth]) or 'the top'}; "
                             f"keys there: {options}")
        node = node[key]
    if not isinstance(node, (int, float)):
        what = f"it has keys {', '.join(map(str, node))}" if isinstance(node, dict) else f"it is {node!r:.60}"
        raise MvfanError(f"metric {path!r} is not a number ({what})")
    return float(node)
