"""Per-column statistics of a split's points: the normalisation of ``data.feature_norm_from_train``."""

from __future__ import annotations

from typing import Dict, Sequence, Tuple

import numpy as np
from tqdm import tqdm

from mvfan.data.dataset import RadarDataset
from mvfan.data.transforms import RangeCrop
from mvfan.errors import MvfanError


def feature_statistics(ds: RadarDataset, names: Sequence[str], point_range_m: Sequence[float], *,
                       progress: bool = False) -> Dict[str, Tuple[float, float]]:
    """``name -> (mean, std)`` over every point in range of ``ds``'s frames, as loaded (no augmentation).

    Sums are taken in float64 over all frames, so the figures do not depend on the frame order; the
    std is the population std. The values are rounded to 6 significant digits (they go into a YAML
    config and must read back as they were written).

    Raises MvfanError when the split holds no point in range, or a column is constant on it.
    """
    crop = RangeCrop(point_range_m=tuple(point_range_m))
    count = 0
    total = np.zeros(len(names))
    squares = np.zeros(len(names))
    rng = np.random.default_rng(0)  # the range crop draws nothing; Transform's signature asks for one
    columns = None
    for frame_id in tqdm(ds.frame_ids, desc="feature statistics", unit="frame", disable=not progress, leave=False):
        frame = crop(ds.load_frame(frame_id), rng)
        if columns is None:
            missing = [n for n in names if n not in frame.feature_names]
            if missing:
                raise MvfanError(f"data.feature_norm_from_train: {missing} not among the split's point columns {list(frame.feature_names)}")
            columns = [frame.feature_names.index(n) for n in names]
        values = frame.points[:, columns].double().numpy()  # (n, K)
        count += values.shape[0]
        total += values.sum(axis=0)
        squares += np.square(values).sum(axis=0)
    if count == 0:
        raise MvfanError("data.feature_norm_from_train: the training split has no point in range to measure")
    mean = total / count
    var = np.maximum(squares / count - np.square(mean), 0.0)
    out: Dict[str, Tuple[float, float]] = {}
    for name, m, v in zip(names, mean, var):
        std = float(np.sqrt(v))
        if not std > 0:
            raise MvfanError(f"data.feature_norm_from_train: column {name!r} is constant ({m}) on the training split; "
                             "it cannot be normalised")
        out[name] = (float(f"{m:.6g}"), float(f"{std:.6g}"))
    return out
