"""The built-in model configs: one per row of the paper's ablation tables, consistent with the data configs."""

import pytest

from mvfan.config import builtin_config_names, config_to_dict, dump_config, load_config, config_from_dict

# DESIGN.md section 6: (multi_view, positional_map, radar_assisted)
ABLATIONS = {
    "pointpillars": (False, False, False),
    "pp_mv": (True, True, False),
    "pp_mv_nopm": (True, False, False),
    "pp_fa": (False, False, True),
    "mvfan_nopm": (True, False, True),
    "mvfan": (True, True, True),
}


@pytest.mark.parametrize("variant,switches", ABLATIONS.items())
def test_each_ablation_row_has_a_vod_config(variant, switches):
    m = load_config(f"vod_{variant}").model
    assert (m.multi_view, m.positional_map, m.radar_assisted) == switches


@pytest.mark.parametrize("name", [n for n in builtin_config_names() if "_" in n])
def test_model_configs_share_their_dataset_section(name):
    cfg = config_to_dict(load_config(name))
    base = config_to_dict(load_config(name.split("_")[0]))
    for section in ("data", "grid", "augment", "train"):
        assert cfg[section] == base[section], (name, section)
    assert len(cfg["model"]["anchor_sizes_m"]) == len(cfg["data"]["classes"])
    assert config_from_dict(config_to_dict(load_config(name))) == load_config(name)
    assert "model:" in dump_config(load_config(name))


@pytest.mark.parametrize("variant", ["pointpillars", "pp_mv", "pp_fa", "mvfan"])
def test_astyx_has_the_table_2_variants_and_the_two_main_ablations(variant):
    """benchmarks/astyx.py trains these four on real Astyx data (docs/results.md)."""
    astyx, vod = load_config(f"astyx_{variant}").model, load_config(f"vod_{variant}").model
    assert (astyx.multi_view, astyx.positional_map, astyx.radar_assisted) == ABLATIONS[variant]
    same = lambda m: {k: v for k, v in config_to_dict(m).items() if k not in ("anchor_sizes_m", "anchor_z_m", "matched_iou", "unmatched_iou")}  # noqa: E731
    assert same(astyx) == same(vod)  # the architecture is the VoD one; only the class-specific fields differ


def test_paper_anchor_sizes_and_thresholds():
    vod = load_config("vod_mvfan").model
    assert vod.anchor_sizes_m == ((3.9, 1.6, 1.56), (0.8, 0.6, 1.73), (1.76, 0.6, 1.73))
    assert vod.matched_iou == (0.6, 0.5, 0.5) and vod.unmatched_iou == (0.45, 0.35, 0.35)
    assert load_config("astyx_mvfan").model.anchor_sizes_m == ((4.14, 1.78, 1.6),)
    assert (vod.weight_cls, vod.weight_ax, vod.weight_loc, vod.weight_dir) == (1.0, 1.0, 2.0, 0.2)


def test_model_section_errors_name_the_field():
    from mvfan.errors import ConfigError
    with pytest.raises(ConfigError, match="positional_map"):
        load_config("vod_mvfan", ["model.multi_view=false"])
    with pytest.raises(ConfigError, match="anchor_z_m"):
        load_config("vod_mvfan", ["model.anchor_z_m=[0.1]"])
    with pytest.raises(ConfigError, match="model.knn_k"):
        load_config("vod_mvfan", ["model.knn_k=0"])


def test_model_settings_keep_their_config_names():
    """One vocabulary (issue 27): the parts the detector builds from ``ModelConfig`` take its fields
    under the same names, so a setting is named once from the YAML to the module."""
    import dataclasses
    import inspect

    from mvfan.config.schema import ModelConfig
    from mvfan.model.bev_backbone import BevBackbone
    from mvfan.model.losses import HeadLossConfig
    from mvfan.model.postprocess import Decoding

    config_fields = {f.name for f in dataclasses.fields(ModelConfig)}
    assert {f.name for f in dataclasses.fields(Decoding)} <= config_fields
    loss_fields = {f.name for f in dataclasses.fields(HeadLossConfig)}
    assert {"weight_cls", "weight_loc", "weight_dir", "weight_dir_cls", "yaw_in_loc", "loss_normalize"} <= loss_fields & config_fields
    backbone = set(inspect.signature(BevBackbone).parameters) - {"in_channels", "extra_channels"}
    assert {"backbone_" + name for name in backbone} == {n for n in config_fields if n.startswith("backbone_")}


def test_config_settings_reach_the_model_and_decoding_is_an_argument():
    import dataclasses

    import torch

    from mvfan.model import build_model
    from mvfan.model.postprocess import Decoding

    cfg = load_config("astyx_pointpillars", overrides=["model.score_threshold=0.25", "model.max_detections=7",
                                                       "model.weight_loc=3.0", "model.backbone_upsample_filters=[32,32,32]"])
    model = build_model(cfg).eval()
    assert model.decoding == Decoding(score_threshold=0.25, nms_iou_threshold=cfg.model.nms_iou_threshold,
                                      nms_pre_max=cfg.model.nms_pre_max, max_detections=7)
    assert model.head_loss.weight_loc == 3.0 and model.backbone.out_channels == 96
    with pytest.raises(dataclasses.FrozenInstanceError):
        model.decoding.score_threshold = 0.5  # options are passed, not changed in place
    # A frame of points near the sensor; the untrained head scores every anchor near its prior.
    from mvfan.structures import PointBatch

    g = torch.Generator().manual_seed(0)
    pts = torch.cat([torch.rand(64, 3, generator=g) * torch.tensor([20.0, 10.0, 1.0]) + torch.tensor([5.0, -5.0, -1.0]),
                     torch.rand(64, len(cfg.data.point_features) - 3, generator=g)], dim=1)
    batch = PointBatch(pts, torch.tensor([0, 64]), tuple(cfg.data.point_features))
    with torch.no_grad():
        out = model(batch)
        everything = model.decode(out, ["f"], dataclasses.replace(model.decoding, score_threshold=0.0, max_detections=500))
        default = model.decode(out, ["f"])
    assert len(default[0]) <= 7 < len(everything[0])
    assert model.decoding.max_detections == 7  # the call's options did not stay on the model
