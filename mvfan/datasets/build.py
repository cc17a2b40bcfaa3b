"""Datasets from a config: the one place that turns ``cfg.data`` and ``cfg.augment`` into loaders."""

from __future__ import annotations

from typing import Optional, Tuple

from mvfan.config import Config
from mvfan.data.dataset import RadarDataset, collect_split_problems
from mvfan.data.gt_sampling import GtDatabase, GtSampling, gt_database_from_dataset
from mvfan.data.inspect import SplitCheck, SplitCheckError, check_split
from mvfan.data.transforms import Compose, build_eval_transforms, build_train_transforms
from mvfan.datasets import DATASETS
from mvfan.errors import ConfigError


def build_dataset(cfg: Config, split: str, *, train: bool, root: Optional[str] = None, seed: int = 0,
                  progress: bool = False) -> RadarDataset:
    """The split's frames with the config's features and filters.

    Training datasets apply the augmentations of ``cfg.augment`` and then the range crop;
    evaluation datasets apply the range crop only. With ``augment.gt_sampling`` a training
    dataset first builds its ground-truth database from its own frames (each read once, here,
    in the calling process, so DataLoader workers inherit it; ``progress`` shows a bar).

    Args:
        cfg: the resolved config.
        split: split list name (``cfg.data.train_split`` / ``cfg.data.val_split`` usually).
        train: whether to augment.
        root: dataset root; defaults to ``cfg.data.root``.
        seed: seed of the per-frame augmentation generators.
        progress: a progress bar while the ground-truth database is built.
    """
    ds = _open_dataset(cfg, split, train=train, root=root, seed=seed)
    if train and cfg.augment.gt_sampling:
        add_gt_sampling(ds, cfg, progress=progress)
    return ds


def _open_dataset(cfg: Config, split: str, *, train: bool, root: Optional[str], seed: int) -> RadarDataset:
    """The dataset with its transforms, but without ground-truth sampling (which needs its frames first)."""
    data = cfg.data
    root = root or data.root
    if not root:
        raise ConfigError("data.root: no dataset root given (set data.root in the config, or pass --data-root)")
    transforms = _train_transforms(cfg) if train else build_eval_transforms(point_range_m=data.point_range_m)
    return DATASETS[data.dataset].from_config(data, root, split, transforms, seed)


def _train_transforms(cfg: Config, gt_sampling: Optional[GtSampling] = None) -> Compose:
    a = cfg.augment
    return build_train_transforms(
        point_range_m=cfg.data.point_range_m, flip_y_prob=a.flip_y_prob, scale_range=a.scale_range,
        shuffle_points=a.shuffle_points, gt_sampling=gt_sampling,
    )


def add_gt_sampling(ds: RadarDataset, cfg: Config, *, progress: bool = False) -> GtDatabase:
    """Build the ground-truth database of ``ds``'s frames and put :class:`GtSampling` first in its training transforms.

    The database holds the objects of ``augment.gt_sampling_classes`` of the frames ``ds`` lists now
    (range-cropped, not augmented) with at least ``augment.gt_sampling_min_points`` points. Returns it.
    """
    a = cfg.augment
    database = gt_database_from_dataset(ds, classes=a.gt_sampling_classes, min_points=a.gt_sampling_min_points,
                                        point_range_m=cfg.data.point_range_m, progress=progress)
    ds.transforms = _train_transforms(cfg, GtSampling(database, num_per_scene=a.gt_sampling_num, prob=a.gt_sampling_prob))
    return database


def build_checked_dataset(cfg: Config, split: str, *, train: bool, root: Optional[str] = None, seed: int = 0,
                          skip_bad_frames: bool = False, progress: bool = False) -> Tuple[RadarDataset, SplitCheck]:
    """:func:`build_dataset` after the start-up check of the split (every frame is read once).

    A ground-truth database (``augment.gt_sampling``, training only) is built after the check, from
    the frames it kept (a second read of each).

    Ids listed twice, frames with missing files and frames whose files do not read are all
    reported at once: as a :class:`~mvfan.data.inspect.SplitCheckError`, or, with
    ``skip_bad_frames``, by leaving them out of the returned dataset. Frames without points in
    range or without labels stay in; the returned check lists them for a warning.
    """
    with collect_split_problems() as index:
        ds = _open_dataset(cfg, split, train=train, root=root, seed=seed)
    check = check_split(ds, index, cfg.data.point_range_m, progress=progress)
    if check.has_errors:
        if not skip_bad_frames:
            raise SplitCheckError(check.format_errors())
        ds.drop_frames(check.bad_frames)
    if train and cfg.augment.gt_sampling:  # from the frames that passed the check only
        add_gt_sampling(ds, cfg, progress=progress)
    return ds, check
