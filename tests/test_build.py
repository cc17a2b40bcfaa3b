"""Datasets built from configs: features, filters and transforms as configured."""

from __future__ import annotations

import pytest
import torch

from mvfan.config import load_config
from mvfan.data.collate import collate
from mvfan.datasets.build import build_dataset
from mvfan.errors import ConfigError


def test_vod_eval_dataset_crops_and_filters(vod_root):
    cfg = load_config("vod")
    ds = build_dataset(cfg, "train", train=False, root=str(vod_root))
    frame = ds[0]
    xyz = frame.points[:, :3]
    lo, hi = torch.tensor(cfg.data.point_range_m[:3]), torch.tensor(cfg.data.point_range_m[3:])
    assert bool(((xyz >= lo) & (xyz < hi)).all())
    assert frame.feature_names == cfg.data.point_features
    batch = collate([ds[0], ds[1]])
    assert batch.batch_size == 2 and batch.points.num_points_per_frame.tolist()[1] == 0


def test_training_dataset_is_reproducible_per_epoch(vod_root):
    cfg = load_config("vod", ["data.camera_view_filter=false"])
    ds = build_dataset(cfg, "train", train=True, root=str(vod_root), seed=3)
    a, b = ds[0], ds[0]
    assert torch.equal(a.points, b.points)
    ds.set_epoch(1)
    assert not torch.equal(ds[0].points, a.points)


def test_astyx_dataset_from_config(astyx_root):
    ds = build_dataset(load_config("astyx"), "dev_val", train=False, root=str(astyx_root))
    frame = ds[0]
    assert len(ds) == 57 and frame.feature_names == ("x", "y", "z", "v_r", "mag")
    assert float(frame.points[:, 0].max()) < 99.84 and float(frame.points[:, 2].max()) < 1.0


def test_missing_root_is_a_config_error():
    with pytest.raises(ConfigError, match="data.root"):
        build_dataset(load_config("vod"), "train", train=False)
