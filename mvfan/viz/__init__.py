"""Figures of radar frames: bird's-eye views with points, ground truth and predictions."""

from mvfan.viz.bev import (
    DOPPLER_LABEL,
    FIGURE_SIZE_IN,
    GT_COLOURS,
    MAX_SCORE_LABELS,
    PRED_COLOUR,
    class_colour,
    render_bev,
    render_frame,
)

__all__ = [
    "DOPPLER_LABEL",
    "FIGURE_SIZE_IN",
    "GT_COLOURS",
    "MAX_SCORE_LABELS",
    "PRED_COLOUR",
    "class_colour",
    "render_bev",
    "render_frame",
]
