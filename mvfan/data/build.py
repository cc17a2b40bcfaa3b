"""Datasets from a config: the one place that turns ``cfg.data`` and ``cfg.augment`` into loaders."""

from __future__ import annotations

from typing import Optional, Tuple

from mvfan.config import Config
from mvfan.data.astyx import AstyxDataset
from mvfan.data.dataset import RadarDataset, collect_split_problems
from mvfan.data.inspect import SplitCheck, SplitCheckError, check_split
from mvfan.data.transforms import build_eval_transforms, build_train_transforms
from mvfan.data.vod import VodDataset
from mvfan.errors import ConfigError


def build_dataset(cfg: Config, split: str, *, train: bool, root: Optional[str] = None, seed: int = 0) -> RadarDataset:
    """The split's frames with the config's features and filters.

    Training datasets apply the augmentations of ``cfg.augment`` and then the range crop;
    evaluation datasets apply the range crop only.

    Args:
        cfg: the resolved config.
        split: split list name (``cfg.data.train_split`` / ``cfg.data.val_split`` usually).
        train: whether to augment.
        root: dataset root; defaults to ``cfg.data.root``.
        seed: seed of the per-frame augmentation generators.
    """
    data = cfg.data
    root = root or data.root
    if not root:
        raise ConfigError("data.root: no dataset root given (set data.root in the config, or pass --data-root)")
    if train:
        transforms = build_train_transforms(
            point_range_m=data.point_range_m, flip_y_prob=cfg.augment.flip_y_prob,
            scale_range=cfg.augment.scale_range, shuffle_points=cfg.augment.shuffle_points,
        )
    else:
        transforms = build_eval_transforms(point_range_m=data.point_range_m)
    if data.dataset == "vod":
        return VodDataset(
            root, split, num_scans=data.num_scans, classes=data.classes, point_features=data.point_features,
            camera_view_filter=data.camera_view_filter, transforms=transforms, seed=seed,
        )
    return AstyxDataset(root, split, classes=data.classes, point_features=data.point_features, transforms=transforms, seed=seed)


def build_checked_dataset(cfg: Config, split: str, *, train: bool, root: Optional[str] = None, seed: int = 0,
                          skip_bad_frames: bool = False, progress: bool = False) -> Tuple[RadarDataset, SplitCheck]:
    """:func:`build_dataset` after the start-up check of the split (every frame is read once).

    Ids listed twice, frames with missing files and frames whose files do not read are all
    reported at once: as a :class:`~mvfan.data.inspect.SplitCheckError`, or, with
    ``skip_bad_frames``, by leaving them out of the returned dataset. Frames without points in
    range or without labels stay in; the returned check lists them for a warning.
    """
    with collect_split_problems() as index:
        ds = build_dataset(cfg, split, train=train, root=root, seed=seed)
    check = check_split(ds, index, cfg.data.point_range_m, progress=progress)
    if check.has_errors:
        if not skip_bad_frames:
            raise SplitCheckError(check.format_errors())
        ds.drop_frames(check.bad_frames)
    return ds, check
