"""Bird's-eye-view (BEV) figures of radar frames, like the qualitative figures of the MVFAN paper.

A figure shows one frame seen from above, in the radar frame and in metres: x (forward) points up
the page and y (left) points left, with equal aspect over the configured point range. It shows

* the radar points as small dots coloured by compensated Doppler on a diverging colormap centred
  on 0 m/s, with a colorbar (grey dots and no colorbar when no Doppler is given);
* the ground-truth boxes as solid polygons in their class colour (:data:`GT_COLOURS`; boxes of
  other classes, label -1, are not drawn);
* the predicted boxes as red dashed polygons, with class and score written next to each box when
  there are at most :data:`MAX_SCORE_LABELS` of them;
* on every box a short line from its centre to the middle of its front edge (the heading), and a
  black triangle at the sensor origin;
* a legend naming the ground-truth classes drawn and "prediction".

Figures are drawn on a :class:`matplotlib.figure.Figure` with an Agg canvas, never through pyplot,
so no display is needed, the global backend is left alone and no figure outlives the call.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from mvfan.errors import MvfanError
from mvfan.io import write_output
from mvfan.structures import Boxes3D, Detections, Frame

ArrayLike = Union[torch.Tensor, np.ndarray, Sequence]

GT_COLOURS = ("green", "blue", "gold")  # class index 0, 1, 2 (Car, Pedestrian, Cyclist)
EXTRA_GT_COLOURS = ("darkorange", "purple", "deepskyblue", "magenta", "saddlebrown")  # class 3, 4, ... cycle
PRED_COLOUR = "red"
POINT_COLOUR = "grey"
DOPPLER_CMAP = "coolwarm"
DOPPLER_LABEL = "compensated Doppler (m/s)"
FIGURE_SIZE_IN = (8.0, 8.0)  # (width, height) in inches: the PNG is FIGURE_SIZE_IN * dpi pixels
MAX_SCORE_LABELS = 30  # more predictions than this are drawn without score text (it would be unreadable)

_WHERE = "render_bev"


def class_colour(label: int) -> str:
    """Ground-truth colour of detection-class index ``label`` (>= 0)."""
    if label < 0:
        raise ValueError(f"class_colour: class index must be >= 0, got {label}")
    if label < len(GT_COLOURS):
        return GT_COLOURS[label]
    return EXTRA_GT_COLOURS[(label - len(GT_COLOURS)) % len(EXTRA_GT_COLOURS)]


# --------------------------------------------------------------------------- input checks


def _array(value: Optional[ArrayLike], name: str, rows: str, width: Optional[int] = None) -> np.ndarray:
    """``value`` as a float64 array of shape (n, width), or (n,) when ``width`` is None; None gives n = 0.

    Torch tensors of any dtype and device are detached and copied to the CPU first.
    """
    if value is None:
        return np.zeros((0,) if width is None else (0, width))
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().to(torch.float64).numpy()
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{_WHERE}: {name} must be numeric, got {type(value).__name__}") from exc
    if width is not None and arr.ndim == 1 and arr.size == 0:
        arr = arr.reshape(0, width)
    expected = f"({rows},)" if width is None else f"({rows}, {width})"
    if arr.ndim != (1 if width is None else 2) or (width is not None and arr.shape[1] != width):
        raise ValueError(f"{_WHERE}: {name} must be {expected}, got {tuple(arr.shape)}")
    return arr


def _same_length(arr: np.ndarray, n: int, name: str, other: str) -> None:
    if arr.shape[0] != n:
        raise ValueError(f"{_WHERE}: {name} has {arr.shape[0]} rows but {other} has {n}")


def _labels(
    value: Optional[ArrayLike], n: int, name: str, rows: str, other: str, lowest: int, num_classes: int
) -> Optional[np.ndarray]:
    """(n,) int64 class indices in [lowest, num_classes), or None when ``value`` is None."""
    if value is None:
        return None
    arr = _array(value, name, rows)
    _same_length(arr, n, name, other)
    if not (np.isfinite(arr).all() and (arr == np.round(arr)).all()):
        raise ValueError(f"{_WHERE}: {name} must hold integer class indices, got {arr.tolist()}")
    bad = (arr < lowest) | (arr >= num_classes)
    if bad.any():
        raise ValueError(
            f"{_WHERE}: {name} must lie in [{lowest}, {num_classes}) for classes of length {num_classes}, "
            f"got {arr[bad].astype(np.int64).tolist()}"
        )
    return arr.astype(np.int64)


def _plot_range(point_range_m: Sequence[float]) -> Tuple[float, float, float, float]:
    """``(x_min, x_max, y_min, y_max)`` from a 6-value point range, checked."""
    values = [float(v) for v in point_range_m]
    if len(values) != 6 or not np.isfinite(values).all():
        raise ValueError(f"{_WHERE}: point_range_m must be 6 finite values (x_min, y_min, z_min, x_max, y_max, z_max), got {values}")
    x_min, y_min, _, x_max, y_max, _ = values
    if not (x_max > x_min and y_max > y_min):
        raise ValueError(f"{_WHERE}: point_range_m has an empty x or y range: x [{x_min}, {x_max}], y [{y_min}, {y_max}]")
    return x_min, x_max, y_min, y_max


def _box_outlines(boxes: np.ndarray, name: str) -> Tuple[np.ndarray, np.ndarray]:
    """Closed outlines (N, 5, 2) and heading segments (N, 2, 2) of (N, 7) boxes, as (x, y) pairs.

    The corners come from :meth:`Boxes3D.bev_corners` so that the figure uses mvfan's one box
    convention; corners 0 and 3 are the front ones (+l/2).
    """
    try:
        corners = Boxes3D(torch.from_numpy(boxes)).bev_corners().numpy()  # (N, 4, 2)
    except ValueError as exc:
        raise ValueError(f"{_WHERE}: {name}: {exc}") from None
    outlines = np.concatenate([corners, corners[:, :1]], axis=1)  # (N, 5, 2)
    front_mid = (corners[:, 0] + corners[:, 3]) / 2  # (N, 2)
    heading = np.stack([boxes[:, 0:2], front_mid], axis=1)  # (N, 2, 2)
    return outlines, heading


def _to_page(xy: np.ndarray) -> np.ndarray:
    """(..., 2) radar (x, y) -> plot (horizontal, vertical) = (y, x); the y axis is inverted on the page."""
    return xy[..., ::-1]


# --------------------------------------------------------------------------- drawing


def _doppler_norm(doppler: np.ndarray) -> Normalize:
    """Symmetric colour range +-max(1 m/s, 95th percentile of |doppler|) so that 0 m/s is the neutral colour."""
    finite = np.abs(doppler[np.isfinite(doppler)])  # (N',)
    v = max(1.0, float(np.percentile(finite, 95))) if finite.size else 1.0
    return Normalize(vmin=-v, vmax=v)


def _draw_points(fig: Figure, ax, xyz: np.ndarray, doppler: Optional[np.ndarray], doppler_label: str) -> None:
    """Scatter (N, 3) points; coloured by (N,) Doppler with a colorbar, grey when ``doppler`` is None."""
    y, x = xyz[:, 1], xyz[:, 0]  # (N,), (N,)
    if doppler is None:
        ax.scatter(y, x, s=10, c=POINT_COLOUR, marker="o", linewidths=0, zorder=2)
        return
    norm = _doppler_norm(doppler)
    ax.scatter(y, x, s=10, c=doppler, cmap=DOPPLER_CMAP, norm=norm, marker="o", edgecolors="black", linewidths=0.3, zorder=2)
    colour_scale = ScalarMappable(norm=norm, cmap=DOPPLER_CMAP)  # valid even with zero points
    fig.colorbar(colour_scale, ax=ax, shrink=0.8, label=doppler_label)


def _draw_boxes(ax, boxes: np.ndarray, colours: List[str], linestyle: str, zorder: int, name: str) -> None:
    """Outline and heading line of every (N, 7) box, box i in ``colours[i]``."""
    outlines, heading = _box_outlines(boxes, name)  # (N, 5, 2), (N, 2, 2)
    for segments in (outlines, heading):
        lines = LineCollection(list(_to_page(segments)), colors=colours, linewidths=1.5, linestyles=linestyle, zorder=zorder)
        ax.add_collection(lines, autolim=False)


def _draw_gt(ax, boxes: np.ndarray, labels: Optional[np.ndarray], classes: Sequence[str]) -> List[Line2D]:
    """Draw ground truth (label -1 skipped); returns the legend handles of the classes drawn."""
    if labels is None:  # classes unknown: one colour, one legend entry
        if len(boxes):
            _draw_boxes(ax, boxes, [GT_COLOURS[0]] * len(boxes), "solid", 3, "gt_boxes")
            return [Line2D([], [], color=GT_COLOURS[0], lw=1.5, label="ground truth")]
        return []
    keep = labels >= 0
    boxes, labels = boxes[keep], labels[keep]
    if len(boxes):
        _draw_boxes(ax, boxes, [class_colour(int(c)) for c in labels], "solid", 3, "gt_boxes")
    return [Line2D([], [], color=class_colour(int(c)), lw=1.5, label=classes[c]) for c in np.unique(labels)]


def _draw_predictions(ax, boxes: np.ndarray, scores: Optional[np.ndarray], labels: Optional[np.ndarray],
                      classes: Sequence[str], score_threshold: float) -> List[Line2D]:
    """Draw the predictions scoring at least ``score_threshold``; returns the legend handle if any was drawn."""
    keep = np.ones(len(boxes), dtype=bool) if scores is None else scores >= score_threshold  # (K,)
    boxes = boxes[keep]  # (K', 7)
    if not len(boxes):
        return []
    _draw_boxes(ax, boxes, [PRED_COLOUR] * len(boxes), "dashed", 4, "pred_boxes")
    texts = [[] for _ in range(len(boxes))]
    if labels is not None:
        texts = [t + [classes[c]] for t, c in zip(texts, labels[keep])]
    if scores is not None:
        texts = [t + [f"{s:.2f}"] for t, s in zip(texts, scores[keep])]
    if len(boxes) <= MAX_SCORE_LABELS and (labels is not None or scores is not None):
        outlines, _ = _box_outlines(boxes, "pred_boxes")  # (K', 5, 2)
        for outline, text in zip(outlines, texts):
            top = outline[np.argmax(outline[:, 0])]  # the corner furthest forward: text just above it
            ax.text(top[1], top[0] + 0.3, " ".join(text), color=PRED_COLOUR, fontsize=6,
                    ha="center", va="bottom", zorder=5, clip_on=True)
    return [Line2D([], [], color=PRED_COLOUR, lw=1.5, linestyle="dashed", label="prediction")]


def _finish_axes(ax, extent: Tuple[float, float, float, float], title: str, handles: List[Line2D]) -> None:
    """Sensor marker, limits (x up, +y left), labels, grid, title and legend."""
    x_min, x_max, y_min, y_max = extent
    ax.plot([0.0], [0.0], marker="^", color="black", markersize=6, linestyle="none", zorder=6)  # the radar
    ax.set_xlim(y_max, y_min)  # inverted: +y (left) is on the left of the page
    ax.set_ylim(x_min, x_max)
    ax.set_aspect("equal")
    ax.set_xlabel("y (m, left)")
    ax.set_ylabel("x (m, forward)")
    ax.grid(True, linewidth=0.3, alpha=0.5)
    if title:
        ax.set_title(title)
    if handles:
        ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.8)


# --------------------------------------------------------------------------- public API


def render_bev(
    path: Union[str, Path],
    points_xyz: Optional[ArrayLike],
    doppler: Optional[ArrayLike],
    gt_boxes: Optional[ArrayLike],
    gt_labels: Optional[ArrayLike],
    pred_boxes: Optional[ArrayLike],
    pred_scores: Optional[ArrayLike],
    pred_labels: Optional[ArrayLike],
    classes: Sequence[str],
    *,
    point_range_m: Sequence[float],
    title: str = "",
    score_threshold: float = 0.0,
    dpi: int = 100,
    doppler_label: str = DOPPLER_LABEL,
) -> Path:
    """Write a BEV PNG of one frame (see the module docstring for what it shows) and return its path.

    Every array may be a torch tensor (any dtype or device) or a numpy array; None means empty.

    Args:
        path: the PNG to write; missing parent folders are created.
        points_xyz: (N, 3) point coordinates in the radar frame.
        doppler: (N,) compensated Doppler (m/s) colouring the points, or None for grey points.
        gt_boxes: (M, 7) ground-truth boxes ``(x, y, z, l, w, h, yaw)`` in the radar frame.
        gt_labels: (M,) class index into ``classes``, -1 for other classes (not drawn); None draws
            every box in the colour of class 0, labelled "ground truth".
        pred_boxes: (K, 7) predicted boxes.
        pred_scores: (K,) scores; predictions below ``score_threshold`` are not drawn.
        pred_labels: (K,) class index into ``classes``, written next to the score.
        classes: the detection class names.
        point_range_m: ``(x_min, y_min, z_min, x_max, y_max, z_max)``; x and y give the plotted extent.
        title: figure title.
        score_threshold: the lowest score drawn.
        dpi: resolution; the PNG is ``FIGURE_SIZE_IN * dpi`` pixels.
        doppler_label: the colorbar label.

    Raises:
        ValueError: naming the argument when a shape, length, class index or range is wrong.
    """
    extent = _plot_range(point_range_m)
    if int(dpi) != dpi or dpi <= 0:
        raise ValueError(f"{_WHERE}: dpi must be a positive integer, got {dpi}")
    if not np.isfinite(score_threshold):
        raise ValueError(f"{_WHERE}: score_threshold must be finite, got {score_threshold}")
    xyz = _array(points_xyz, "points_xyz", "N", 3)  # (N, 3)
    dop = None if doppler is None else _array(doppler, "doppler", "N")  # (N,)
    if dop is not None:
        _same_length(dop, len(xyz), "doppler", "points_xyz")
    gt = _array(gt_boxes, "gt_boxes", "M", 7)  # (M, 7)
    gt_cls = _labels(gt_labels, len(gt), "gt_labels", "M", "gt_boxes", -1, len(classes))  # (M,)
    pred = _array(pred_boxes, "pred_boxes", "K", 7)  # (K, 7)
    scores = None if pred_scores is None else _array(pred_scores, "pred_scores", "K")  # (K,)
    if scores is not None:
        _same_length(scores, len(pred), "pred_scores", "pred_boxes")
    pred_cls = _labels(pred_labels, len(pred), "pred_labels", "K", "pred_boxes", 0, len(classes))  # (K,)

    fig = Figure(figsize=FIGURE_SIZE_IN, dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    try:
        ax = fig.add_subplot()
        _draw_points(fig, ax, xyz, dop, doppler_label)
        handles = _draw_gt(ax, gt, gt_cls, classes)
        handles += _draw_predictions(ax, pred, scores, pred_cls, classes, float(score_threshold))
        _finish_axes(ax, extent, title, handles)
        out = Path(path)
        png = io.BytesIO()
        fig.savefig(png, format="png", dpi=dpi)
    finally:
        fig.clear()
    # Written whole or not at all: an interrupted or failed write leaves no truncated PNG.
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise MvfanError(f"cannot create the figure folder {out.parent}: {err.strerror or err}") from None
    write_output(out, png.getvalue(), "figure")
    return out


def render_frame(
    path: Union[str, Path],
    frame: Frame,
    detections: Optional[Detections],
    *,
    point_range_m: Sequence[float],
    doppler_feature: str = "v_r_comp",
    title: Optional[str] = None,
    score_threshold: float = 0.0,
    dpi: int = 100,
) -> Path:
    """Write the BEV PNG of a :class:`Frame` with its ground truth and optional detections.

    The points are ``frame.points[:, :3]``, coloured by the column ``doppler_feature``, else by
    ``"v_r"`` (uncompensated, and the colorbar says so), else grey. The title defaults to
    ``"frame <frame_id>"``. Other arguments as in :func:`render_bev`.

    Raises:
        ValueError: when the detections use other classes than the frame (their labels would be misread).
    """
    names = frame.feature_names
    doppler, doppler_label = None, DOPPLER_LABEL
    if doppler_feature in names:
        doppler = frame.points[:, names.index(doppler_feature)]  # (N,)
    elif "v_r" in names:
        doppler, doppler_label = frame.points[:, names.index("v_r")], "radial velocity v_r (m/s)"
    pred_boxes = pred_scores = pred_labels = None
    if detections is not None:
        if tuple(detections.classes) != tuple(frame.classes):
            raise ValueError(
                f"render_frame: frame {frame.frame_id}: detections classes {detections.classes} "
                f"differ from the frame's classes {frame.classes}"
            )
        pred_boxes, pred_scores, pred_labels = detections.boxes.tensor, detections.scores, detections.labels
    return render_bev(
        path,
        frame.points[:, :3],
        doppler,
        frame.boxes.tensor,
        frame.labels,
        pred_boxes,
        pred_scores,
        pred_labels,
        frame.classes,
        point_range_m=point_range_m,
        title=f"frame {frame.frame_id}" if title is None else title,
        score_threshold=score_threshold,
        dpi=dpi,
        doppler_label=doppler_label,
    )
