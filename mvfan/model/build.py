"""build_model(cfg): the detector a config describes."""

from __future__ import annotations

from mvfan.config import Config
from mvfan.errors import ConfigError
from mvfan.model.detector import MVFAN
from mvfan.model.losses import HeadLossConfig


def build_model(cfg: Config) -> MVFAN:
    """The MVFAN (or ablation) of ``cfg.model`` on the grids and features of ``cfg``."""
    m = cfg.model
    if m is None:
        raise ConfigError("the config has no model section; use a model config such as vod_mvfan or astyx_pointpillars "
                          "(`mvfan configs` lists them)")
    return MVFAN(
        point_features=cfg.data.point_features, radar_features=cfg.data.radar_features, classes=cfg.data.classes,
        bev_grid=cfg.bev_grid, cylinder_grid=cfg.cylinder_grid, feature_norm=dict(cfg.data.feature_norm),
        multi_view=m.multi_view, positional_map=m.positional_map, radar_assisted=m.radar_assisted,
        anchor_sizes=m.anchor_sizes_m, anchor_z=m.anchor_z_m, anchor_rotations=m.anchor_rotations,
        matched_iou=m.matched_iou, unmatched_iou=m.unmatched_iou,
        max_points_per_pillar=m.max_points_per_pillar, pfn_channels=m.pfn_channels, view_channels=m.view_channels,
        pfn_norm=m.pfn_norm, pfn_z_centre=m.pfn_z_centre,
        view_strides=m.view_strides, knn_k=m.knn_k, pm_channels=m.pm_channels, fa_blocks=m.fa_blocks,
        fa_sample_ratio=m.fa_sample_ratio,
        backbone=dict(layer_nums=m.backbone_layer_nums, layer_strides=m.backbone_layer_strides, num_filters=m.backbone_filters,
                      upsample_strides=m.backbone_upsample_strides, num_upsample_filters=m.backbone_upsample_filters),
        head_loss=HeadLossConfig(cls_weight=m.weight_cls, loc_weight=m.weight_loc, dir_weight=m.weight_dir,
                                 dir_cls_weight=m.weight_dir_cls, yaw_in_loc=m.yaw_in_loc, normalize=m.loss_normalize),
        weight_ax=m.weight_ax, attention_logits=m.attention_logits, pm_residual=m.pm_residual,
        decode=dict(score_threshold=m.score_threshold, nms_iou_threshold=m.nms_iou_threshold,
                    max_detections=m.max_detections, nms_pre_max=m.nms_pre_max),
    )
