"""One home per dataset, and the one table the rest of the package asks about them (docs/layout.md).

``mvfan/datasets/vod/`` and ``mvfan/datasets/astyx/`` each hold their loader, detection files,
protocols and ground truth for evaluation, and an entry (:class:`~mvfan.datasets.entry.DatasetEntry`)
in :data:`DATASETS`. Shared pieces stay shared: ``mvfan/data/`` (base dataset, KITTI format,
transforms, collate, ground-truth sampling), ``mvfan/eval/`` (the KITTI AP engine, boxes, results,
reports, the detection-folder handling). Adding a dataset is one folder and one row here (and its
name in :mod:`mvfan.config.dataset_names`, which the config checks without loading it).
"""

from __future__ import annotations

from typing import Dict

from mvfan.data.dataset import RadarDataset
from mvfan.datasets.astyx.entry import ASTYX
from mvfan.datasets.entry import DatasetEntry
from mvfan.datasets.vod.entry import VOD
from mvfan.errors import MvfanError, PathLike

__all__ = ["DATASETS", "DatasetEntry", "entry_of", "open_dataset"]

DATASETS: Dict[str, DatasetEntry] = {"vod": VOD, "astyx": ASTYX}


def entry_of(ds: RadarDataset) -> DatasetEntry:
    """The entry of the dataset a loader reads (its class's ``dataset_name``)."""
    return DATASETS[ds.dataset_name]


def open_dataset(dataset: str, root: PathLike, split: str, num_scans: int = 1) -> RadarDataset:
    """The raw loader (no filter, no crop) of a split; ``dataset`` and ``num_scans`` as `mvfan inspect` takes them."""
    if dataset not in DATASETS:
        raise MvfanError(f"--dataset: expected {' or '.join(repr(name) for name in DATASETS)}, got {dataset!r}")
    return DATASETS[dataset].open(root, split, num_scans)
