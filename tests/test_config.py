"""Strict YAML configs: grid shapes, type checks, overrides, dump/reload round trips."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Dict

import pytest
import yaml

from mvfan.config import (
    AugmentConfig,
    Config,
    builtin_config_names,
    config_from_dict,
    config_to_dict,
    dump_config,
    load_config,
    parse_angle,
    save_config,
)
from mvfan.errors import ConfigError, MvfanError


def vod_raw() -> Dict[str, Any]:
    return yaml.safe_load(Path(__file__).resolve().parents[1].joinpath("mvfan/configs/vod.yaml").read_text())


def write(tmp_path: Path, data: Any, name: str = "cfg.yaml") -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data), encoding="utf-8")
    return path


# --------------------------------------------------------------------------- built-ins and grids


def test_builtin_names() -> None:
    assert {"vod", "astyx"} <= set(builtin_config_names())


def test_vod_grids_and_channels() -> None:
    cfg = load_config("vod")
    assert cfg.bev_grid.shape == (320, 320, 1)
    assert cfg.cylinder_grid.shape == (1, 1280, 100)
    assert cfg.cylinder_grid.axis_names == ("rho", "phi", "z")
    assert cfg.cylinder_grid.upper[1] == pytest.approx(math.pi)
    assert cfg.num_point_features == 7
    assert cfg.num_radar_features == 3
    assert cfg.data.radar_features == ("v_r_comp", "v_r", "rcs")
    assert cfg.data.classes == ("Car", "Pedestrian", "Cyclist")
    assert cfg.data.camera_view_filter is True
    assert cfg.data.feature_norm == {"rcs": (-13.0, 14.0), "v_r": (-3.0, 8.0), "v_r_comp": (-0.1, 6.0)}


def test_astyx_grids_and_channels() -> None:
    cfg = load_config("astyx")
    assert cfg.bev_grid.shape == (624, 496, 1)
    assert cfg.cylinder_grid.shape == (1, 1280, 100)
    assert cfg.num_point_features == 5
    assert cfg.num_radar_features == 2
    assert cfg.data.classes == ("Car",)
    assert cfg.data.camera_view_filter is False
    assert cfg.data.feature_norm == {}


def test_yaml_lists_become_tuples_of_floats() -> None:
    cfg = load_config("vod")
    assert cfg.data.point_range_m == (0.0, -25.6, -3.0, 51.2, 25.6, 2.0)
    assert all(type(v) is float for v in cfg.data.point_range_m)
    assert isinstance(cfg.grid.bev_cell_m, tuple)


def test_config_is_frozen() -> None:
    cfg = load_config("vod")
    with pytest.raises(AttributeError):
        cfg.data.num_scans = 3  # type: ignore[misc]


def test_unknown_builtin_name_lists_names() -> None:
    with pytest.raises(ConfigError, match=r"'kitti'.*astyx.*vod"):
        load_config("kitti")


def test_missing_file_is_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="nope.yaml"):
        load_config(tmp_path / "nope.yaml")


# --------------------------------------------------------------------------- overrides


def test_override_bev_cell() -> None:
    cfg = load_config("vod", ["grid.bev_cell_m=[0.08,0.08,5]"])
    assert cfg.bev_grid.shape == (640, 640, 1)
    assert load_config("vod").bev_grid.shape == (320, 320, 1)  # the file is unchanged


def test_override_cylinder_cell_cyl6() -> None:
    cfg = load_config("vod", ["grid.cylinder_cell=[72.4, pi/1000, 0.0625]"])
    assert cfg.cylinder_grid.shape == (1, 1000, 80)


def test_override_bool_and_dict_entry_and_section_default() -> None:
    cfg = load_config(
        "astyx",
        ["data.camera_view_filter=true", "data.feature_norm.mag=[10, 5]", "augment.flip_y_prob=0", "data.root=/d"],
    )
    assert cfg.data.camera_view_filter is True
    assert cfg.data.feature_norm == {"mag": (10.0, 5.0)}
    assert cfg.augment.flip_y_prob == 0.0
    assert cfg.data.root == "/d"


def test_override_applies_in_order() -> None:
    cfg = load_config("vod", ["data.num_scans=3", "data.num_scans=5"])
    assert cfg.data.num_scans == 5


@pytest.mark.parametrize("text", ["grid.bev_cell_m", "=3", "grid..bev_cell_m=[1,1,1]"])
def test_malformed_override(text: str) -> None:
    with pytest.raises(ConfigError, match="KEY.PATH=VALUE"):
        load_config("vod", [text])


def test_override_unknown_key_lists_valid_keys() -> None:
    with pytest.raises(ConfigError, match=r"--set: grid: unknown key 'bev_cell'.*did you mean 'bev_cell_m'.*cylinder_range"):
        load_config("vod", ["grid.bev_cell=[1,1,1]"])
    with pytest.raises(ConfigError, match=r"unknown key 'modle'.*data, grid, augment"):
        load_config("vod", ["modle.width=3"])


def test_override_into_a_value_is_refused() -> None:
    with pytest.raises(ConfigError, match="data.num_scans: is a value, not a section"):
        load_config("vod", ["data.num_scans.x=3"])


def test_override_type_error_names_set() -> None:
    with pytest.raises(ConfigError, match=r"^--set: data.num_scans: expected an integer, got 'three'"):
        load_config("vod", ["data.num_scans=three"])


def test_override_cross_field_error_names_file() -> None:
    with pytest.raises(ConfigError, match=r"vod.yaml \(with --set overrides\): data.num_scans: must be 1, 3 or 5"):
        load_config("vod", ["data.num_scans=2"])


# --------------------------------------------------------------------------- dump and reload


@pytest.mark.parametrize("name", ["vod", "astyx"])
def test_round_trip(name: str, tmp_path: Path) -> None:
    cfg = load_config(name)
    path = tmp_path / "dumped.yaml"
    save_config(cfg, path)
    assert load_config(path) == cfg
    assert config_from_dict(yaml.safe_load(dump_config(cfg))) == cfg


def test_round_trip_after_overrides(tmp_path: Path) -> None:
    cfg = load_config("vod", ["grid.cylinder_cell=[72.4, pi/1000, 0.0625]", "augment.scale_range=[0.9, 1.1]"])
    path = tmp_path / "dumped.yaml"
    save_config(cfg, path)
    again = load_config(path)
    assert again == cfg
    assert again.cylinder_grid.shape == (1, 1000, 80)
    assert dump_config(again) == dump_config(cfg)


def test_config_to_dict_is_plain() -> None:
    plain = config_to_dict(load_config("vod"))

    def check(value: Any) -> None:
        assert type(value) in (dict, list, str, int, float, bool), type(value)
        for item in value.values() if isinstance(value, dict) else value if isinstance(value, list) else ():
            check(item)

    check(plain)
    assert list(plain) == ["data", "grid", "augment", "train"]
    assert plain["grid"]["cylinder_cell"][1] == pytest.approx(math.pi / 1280)


# --------------------------------------------------------------------------- strictness


def test_unknown_key_lists_valid_keys(tmp_path: Path) -> None:
    raw = vod_raw()
    raw["data"]["pont_range_m"] = raw["data"].pop("point_range_m")
    with pytest.raises(ConfigError) as info:
        load_config(write(tmp_path, raw))
    message = str(info.value)
    assert "cfg.yaml: data: unknown key 'pont_range_m'" in message
    assert "did you mean 'point_range_m'" in message
    for key in ("dataset", "point_features", "radar_features", "classes", "feature_norm", "num_scans"):
        assert key in message


def test_unknown_top_level_key(tmp_path: Path) -> None:
    raw = vod_raw()
    raw["trian"] = {}
    with pytest.raises(ConfigError, match=r"unknown key 'trian' \(did you mean 'train'\?\); valid keys at the top level: data, grid, augment, model, train, base$"):
        load_config(write(tmp_path, raw))


def test_wrong_type_names_path_and_index(tmp_path: Path) -> None:
    raw = vod_raw()
    raw["data"]["point_range_m"][2] = "abc"
    with pytest.raises(ConfigError, match=r"cfg.yaml: data.point_range_m\[2\]: expected a number.*'abc'"):
        load_config(write(tmp_path, raw))


@pytest.mark.parametrize(
    "section, key, value, expected",
    [
        ("data", "num_scans", True, "expected an integer, got True"),
        ("data", "num_scans", 3.0, "expected an integer, got 3.0"),
        ("augment", "flip_y_prob", True, "expected a number, got True"),
        ("data", "camera_view_filter", 1, "expected true or false, got 1"),
        ("data", "root", 5, "expected a string, got 5"),
        ("data", "train_split", False, "quote it"),
        ("data", "dataset", "kitti", "expected one of 'vod', 'astyx'; got 'kitti'"),
        ("data", "classes", "Car", "expected a list, got 'Car'"),
        ("grid", "bev_cell_m", [0.16, 0.16], "expected a list of 3 values, got 2"),
        ("augment", "flip_y_prob", float("nan"), "expected a finite number"),
        ("data", "feature_norm", [1, 2], "expected a mapping"),
        ("data", "feature_norm", {"rcs": [1.0]}, r"\.rcs: expected a list of 2 values"),
        ("augment", "scale_range", [0.9, "x"], r"\[1\]: expected a number"),
    ],
)
def test_type_errors(section: str, key: str, value: Any, expected: str) -> None:
    raw = vod_raw()
    raw[section][key] = value
    with pytest.raises(ConfigError, match=rf"^src: {section}\.{key}.*{expected}"):
        config_from_dict(raw, source="src")


def test_section_must_be_mapping() -> None:
    raw = vod_raw()
    raw["augment"] = [1, 2]
    with pytest.raises(ConfigError, match="src: augment: expected a mapping"):
        config_from_dict(raw, source="src")


def test_int_accepted_for_float() -> None:
    raw = vod_raw()
    raw["augment"]["flip_y_prob"] = 1
    assert config_from_dict(raw).augment.flip_y_prob == 1.0


def test_exponent_string_accepted_for_float() -> None:
    raw = vod_raw()
    raw["augment"]["flip_y_prob"] = "1e-3"  # PyYAML reads 1e-3 as a string
    assert config_from_dict(raw).augment.flip_y_prob == pytest.approx(0.001)


def test_missing_required_key(tmp_path: Path) -> None:
    raw = vod_raw()
    del raw["data"]["classes"]
    del raw["data"]["radar_features"]
    with pytest.raises(ConfigError, match="cfg.yaml: data: missing required key\\(s\\): radar_features, classes"):
        load_config(write(tmp_path, raw))
    with pytest.raises(ConfigError, match="missing required key\\(s\\): grid"):
        config_from_dict({"data": vod_raw()["data"]})


def test_optional_sections_take_defaults() -> None:
    raw = vod_raw()
    del raw["augment"]
    raw["data"] = {k: raw["data"][k] for k in ("dataset", "point_features", "radar_features", "classes", "point_range_m")}
    cfg = config_from_dict(raw)
    assert cfg.augment == AugmentConfig()
    assert cfg.data.num_scans == 1 and cfg.data.feature_norm == {}


# --------------------------------------------------------------------------- cross-field checks


@pytest.mark.parametrize(
    "section, key, value, expected",
    [
        ("data", "radar_features", ["v_r", "doppler"], r"data.radar_features: \['doppler'\] not in point_features"),
        ("data", "num_scans", 2, "data.num_scans: must be 1, 3 or 5"),
        ("data", "point_features", ["y", "x", "z", "rcs", "v_r", "v_r_comp"], "data.point_features: the first three"),
        ("data", "classes", ["Car", "Car"], "data.classes: duplicate names"),
        ("data", "classes", [], "data.classes: needs at least one class"),
        ("data", "point_range_m", [0, 0, 0, 10, -1, 1], "data.point_range_m: y_max must exceed y_min"),
        ("data", "feature_norm", {"rcs": [0, 0]}, "data.feature_norm.rcs: std must be positive"),
        ("data", "feature_norm", {"mag": [0, 1]}, "data.feature_norm.mag: not in point_features"),
        ("augment", "flip_y_prob", 1.5, r"augment.flip_y_prob: must be in \[0, 1\]"),
        ("augment", "scale_range", [1.1, 0.9], "augment.scale_range: needs 0 < lo <= hi"),
        ("grid", "cylinder_cell", [72.4, 0, 0.05], "grid.cylinder_cell: cell sizes must be positive"),
    ],
)
def test_cross_field_errors(section: str, key: str, value: Any, expected: str) -> None:
    raw = vod_raw()
    raw[section][key] = value
    with pytest.raises(ConfigError, match=rf"^src: {expected}"):
        config_from_dict(raw, source="src")


def test_astyx_must_have_one_scan() -> None:
    with pytest.raises(ConfigError, match="data.num_scans: Astyx has single scans only"):
        load_config("astyx", ["data.num_scans=3"])


def test_non_integral_grid_is_config_error() -> None:
    with pytest.raises(ConfigError, match=r"grid.bev_cell_m: grid axis x: .*not a whole number"):
        load_config("vod", ["grid.bev_cell_m=[0.15,0.16,5]"])
    with pytest.raises(ConfigError, match=r"grid.cylinder_cell: grid axis phi: .*not a whole number"):
        load_config("vod", ["grid.cylinder_cell=[72.4, pi/1280.5, 0.05]"])


def test_direct_construction_validates() -> None:
    with pytest.raises(ConfigError, match="flip_y_prob"):
        AugmentConfig(flip_y_prob=-0.1)
    cfg = load_config("vod")
    with pytest.raises(ConfigError, match="grid.bev_cell_m"):
        Config(data=cfg.data, grid=type(cfg.grid)(cylinder_range=cfg.grid.cylinder_range,
                                                  cylinder_cell=cfg.grid.cylinder_cell, bev_cell_m=(0.3, 0.16, 5.0)))


# --------------------------------------------------------------------------- angles


@pytest.mark.parametrize(
    "text, value",
    [
        ("pi", math.pi),
        ("pi/1280", math.pi / 1280),
        ("2*pi", 2 * math.pi),
        ("3*pi/4", 3 * math.pi / 4),
        ("0.5 * pi / 2", math.pi / 4),
        ("-pi/2", -math.pi / 2),
        ("1.5e0*pi/1e1", 0.15 * math.pi),
    ],
)
def test_parse_angle(text: str, value: float) -> None:
    assert parse_angle(text) == pytest.approx(value, rel=1e-15)


@pytest.mark.parametrize(
    "text",
    ["__import__('os').system('true')", "pi**2", "pi+1", "math.pi", "PI", "2pi", "pi/0", "pi/", "tau", "1/pi", "pi pi"],
)
def test_parse_angle_refuses(text: str) -> None:
    with pytest.raises(ValueError):
        parse_angle(text)
    raw = vod_raw()
    raw["grid"]["cylinder_range"][4] = text
    with pytest.raises(ConfigError, match=r"grid.cylinder_range\[4\]: expected a number or an angle"):
        config_from_dict(raw)


# --------------------------------------------------------------------------- YAML safety


def test_python_tag_refused(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    text = Path(__file__).resolve().parents[1].joinpath("mvfan/configs/vod.yaml").read_text()
    text = text.replace("root: \"\"", f"root: !!python/object/apply:os.system ['touch {marker}']")
    path = write(tmp_path, text, "evil.yaml")
    with pytest.raises(ConfigError, match="evil.yaml: invalid YAML"):
        load_config(path)
    assert not marker.exists()


def test_yaml_syntax_error_names_file(tmp_path: Path) -> None:
    path = write(tmp_path, "data: [1, 2\ngrid: {}\n", "broken.yaml")
    with pytest.raises(ConfigError, match="broken.yaml: invalid YAML"):
        load_config(path)


def test_duplicate_key_refused(tmp_path: Path) -> None:
    path = write(tmp_path, "data:\n  dataset: vod\n  dataset: astyx\ngrid: {}\n", "dup.yaml")
    with pytest.raises(ConfigError, match="dup.yaml, line 3: duplicate key 'dataset'"):
        load_config(path)


@pytest.mark.parametrize("text", ["", "- 1\n- 2\n", "just a string\n"])
def test_top_level_must_be_mapping(tmp_path: Path, text: str) -> None:
    with pytest.raises(ConfigError, match="top level"):
        load_config(write(tmp_path, text))


def test_config_error_is_mvfan_error() -> None:
    assert issubclass(ConfigError, MvfanError)
