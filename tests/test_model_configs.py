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
