"""Config files with a base: merging, the error cases, the commented resolved dump and --diff."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from mvfan.cli import main
from mvfan.config import (
    CONFIG_DIR, builtin_config_names, commented_config, config_differences, config_to_dict, dump_config, load_config,
)
from mvfan.errors import ConfigError

PROJECT = Path(__file__).resolve().parents[1]


def write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


# --------------------------------------------------------------------------- merging


def test_a_derived_file_changes_only_what_it_writes(tmp_path):
    path = write(tmp_path, "my.yaml", "base: vod_mvfan\ndata:\n  num_scans: 5\ntrain:\n  epochs: 40\n  lr: 1e-3\n")
    assert load_config(path) == load_config("vod_mvfan", ["data.num_scans=5", "train.epochs=40", "train.lr=0.001"])


def test_a_field_is_replaced_whole(tmp_path):
    path = write(tmp_path, "my.yaml", "base: vod\ndata:\n  feature_norm:\n    rcs: [0, 1]\n")
    assert load_config(path).data.feature_norm == {"rcs": (0.0, 1.0)}  # not merged with vod's v_r and v_r_comp


def test_bases_are_merged_and_relative_paths_are_relative_to_the_file(tmp_path, monkeypatch):
    write(tmp_path, "parts/schedule.yaml", "train:\n  epochs: 3\n  batch_size: 2\n")
    write(tmp_path, "parts/switches.yaml", "model:\n  multi_view: false\n  positional_map: false\n  radar_assisted: true\n")
    path = write(tmp_path, "cfgs/my.yaml", "base: [vod, ../parts/schedule.yaml, ../parts/switches.yaml, "
                 f"{CONFIG_DIR}/parts/vod_anchors.yaml]\ntrain:\n  batch_size: 4\n")
    monkeypatch.chdir(PROJECT / "docs")  # paths in base: do not depend on the working folder
    cfg = load_config(path)
    assert (cfg.train.epochs, cfg.train.batch_size, cfg.model.radar_assisted, cfg.model.knn_k) == (3, 4, True, 16)
    assert cfg.model.anchor_z_m == load_config("vod_mvfan").model.anchor_z_m
    assert cfg.train.lr == 0.003  # the default: no base writes the recipe here


def test_every_builtin_can_be_derived_from(tmp_path):
    for name in builtin_config_names():
        assert load_config(write(tmp_path, f"from_{name}.yaml", f"base: {name}\n")) == load_config(name)


def test_set_overrides_apply_after_the_bases(tmp_path):
    path = write(tmp_path, "my.yaml", "base: vod_mvfan\ntrain:\n  epochs: 40\n")
    assert load_config(path, ["train.epochs=7"]).train.epochs == 7
    with pytest.raises(ConfigError, match=r"my.yaml \(with its bases and --set overrides\): model.positional_map: needs multi_view"):
        load_config(path, ["model.multi_view=false"])


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize("text,message", [
    ("base: vod_mvfa\n", r"my.yaml: base: unknown built-in config 'vod_mvfa'; built-in configs: astyx, .*vod_mvfan"),
    ("base: nothere.yaml\n", r"my.yaml: base: 'nothere.yaml': no such file .*nothere.yaml"),
    ("base: 3\n", r"my.yaml: base: expected a config name or a .yaml path, or a list of them, got 3"),
    ("base: []\n", r"my.yaml: base: expected a config name"),
    ("base: null\n", r"my.yaml: base: expected a config name"),
    ("base: [vod, [astyx]]\n", r"my.yaml: base: expected a config name"),
    ("base: [vod, vod]\n", r"my.yaml: base: 'vod' names the same file as 'vod'"),
    ("base: my.yaml\n", r"my.yaml: base: 'my.yaml' leads back to a file that derives from it: my.yaml -> my.yaml"),
    ("base: [vod, astyx]\n", r"my.yaml: base: data.dataset is set by both .*vod.yaml and .*astyx.yaml; bases must not set the same field"),
    ("base: vod_mvfan\nbse: 1\n", r"my.yaml: unknown key 'bse' \(did you mean 'base'\?\); valid keys at the top level: data, grid, augment, model, train, base"),
    ("base: vod_mvfan\nmodel:\n  knn: 3\n", r"my.yaml: model: unknown key 'knn' \(did you mean 'knn_k'\?\)"),
    ("base: vod_mvfan\nmodel:\n  knn_k: three\n", r"my.yaml: model.knn_k: expected an integer, got 'three'"),
    ("base: vod_mvfan\ndata:\n  base: vod\n", r"my.yaml: data: unknown key 'base'"),
    ("base: vod_mvfan\nmodel: null\n", r"my.yaml: model: expected a mapping of ModelConfig fields, got None"),
    ("base: vod_mvfan\nmodel:\n  knn_k: 0\n", r"my.yaml \(with its bases\): model.knn_k: must be >= 1, got 0"),
    ("base: [vod, parts/none.yaml]\n", r"my.yaml: base: 'parts/none.yaml': no such file"),
])
def test_errors_name_the_file_and_the_key(tmp_path, text, message):
    with pytest.raises(ConfigError, match=message):
        load_config(write(tmp_path, "my.yaml", text))


def test_an_error_in_a_base_names_the_base(tmp_path):
    write(tmp_path, "part.yaml", "train:\n  epochs: 3\n  lr: fast\n")
    with pytest.raises(ConfigError, match=r"part.yaml: train.lr: expected a number or an angle such as pi/1280, got 'fast'"):
        load_config(write(tmp_path, "my.yaml", "base: [vod_mvfan, part.yaml]\n"))
    write(tmp_path, "part.yaml", "trian:\n  epochs: 3\n")
    with pytest.raises(ConfigError, match=r"part.yaml: unknown key 'trian' \(did you mean 'train'\?\)"):
        load_config(write(tmp_path, "my.yaml", "base: [vod_mvfan, part.yaml]\n"))
    write(tmp_path, "part.yaml", "train:\n  epochs: 3\n")
    with pytest.raises(ConfigError, match=r"my.yaml: base: train.epochs is set by both .*recipe.yaml and .*part.yaml"):
        load_config(write(tmp_path, "my.yaml", "base: [vod_mvfan, part.yaml]\n"))


def test_a_merged_config_must_be_complete(tmp_path):
    path = write(tmp_path, "my.yaml", f"base: [vod, {CONFIG_DIR}/parts/model.yaml]\n")
    with pytest.raises(ConfigError, match=r"my.yaml \(with its bases\): model: missing required key\(s\): multi_view, positional_map, "
                                          r"radar_assisted, anchor_sizes_m"):
        load_config(path)


def test_two_levels_of_bases_at_most(tmp_path):
    write(tmp_path, "one.yaml", "base: vod_mvfan\ntrain:\n  epochs: 40\n")  # one -> vod_mvfan -> vod, parts
    assert load_config(tmp_path / "one.yaml").train.epochs == 40
    write(tmp_path, "two.yaml", "base: one.yaml\ntrain:\n  epochs: 20\n")
    with pytest.raises(ConfigError, match=r"two.yaml: base: too deep: two.yaml -> one.yaml -> vod_mvfan.yaml -> vod, parts/vod_anchors.yaml, "
                                          r".*; a base may have a base, but that one may not"):
        load_config(tmp_path / "two.yaml")
    write(tmp_path, "a.yaml", "base: b.yaml\n")
    write(tmp_path, "b.yaml", "base: a.yaml\n")
    with pytest.raises(ConfigError, match=r"b.yaml: base: 'a.yaml' leads back to a file that derives from it: a.yaml -> b.yaml -> a.yaml"):
        load_config(tmp_path / "a.yaml")


def test_a_derived_file_through_the_command_line_is_one_line_with_status_2(tmp_path, capsys):
    path = write(tmp_path, "my.yaml", "base: vod_mvfa\n")
    assert main(["config", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "my.yaml: base: unknown built-in config 'vod_mvfa'" in err


# --------------------------------------------------------------------------- the resolved dump


def test_the_resolved_dump_of_a_derived_file_is_flat_and_loads_back(tmp_path):
    path = write(tmp_path, "my.yaml", "# My MVFAN.\nbase: vod_mvfan\ndata:\n  # Five scans.\n  num_scans: 5\n")
    for text in (dump_config(load_config(path)), commented_config(path)):
        again = write(tmp_path, "again.yaml", text)
        assert "base" not in yaml.safe_load(text) and load_config(again) == load_config(path)
        assert set(yaml.safe_load(text)) == {"data", "grid", "augment", "model", "train"}


def _without_comments(text: str) -> str:
    return "".join(line + "\n" for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#"))


@pytest.mark.parametrize("name", builtin_config_names())
def test_commented_config_is_dump_config_with_comments(name):
    assert _without_comments(commented_config(name)) == dump_config(load_config(name))


def test_every_comment_of_the_builtin_files_reaches_a_resolved_config():
    printed = {line.strip() for name in builtin_config_names() for line in commented_config(name).splitlines()}
    for path in sorted(CONFIG_DIR.rglob("*.yaml")):
        lines = path.read_text(encoding="utf-8").splitlines()
        body = lines[next(i for i, line in enumerate(lines) if not line.startswith("#")):]  # the file's own header aside
        lost = [line.strip() for line in body if line.lstrip().startswith("#") and line.strip() not in printed]
        assert not lost, (path.name, lost)


def test_each_field_keeps_the_comment_of_the_file_it_stands_in(tmp_path):
    text = commented_config("vod_pp_mv")
    assert text.startswith("# Ablation PP + MV") and "# Resolved from vod_pp_mv.yaml (base: vod, parts/vod_anchors.yaml" in text
    assert "  # Ablation switches (paper Tables 4 and 5; docs/design.md). positional_map needs multi_view.\n  multi_view: true\n" in text
    assert "  # Target assignment on BEV IoU: positive at or above matched_iou, background below unmatched_iou.\n  matched_iou:" in text
    assert "  # Peak learning rate, AdamW weight decay, global gradient-norm clip (0: none).\n  lr: 0.003\n" in text
    path = write(tmp_path, "my.yaml", "base: vod_mvfan\ntrain:\n  # Smaller steps.\n  lr: 0.001\n  weight_decay: 0.0\n")
    text = commented_config(path)
    assert "  # Smaller steps.\n  lr: 0.001\n  weight_decay: 0.0\n" in text  # the file's comment replaces the base's
    assert "global gradient-norm clip" not in text
    assert "  # Stop after this many optimizer steps" in text  # a field the file does not set keeps its comment
    vod = commented_config("vod")
    assert "# Not written in the file or its bases: the defaults (docs/config.md).\ntrain:\n" in vod and "model:" not in vod


# --------------------------------------------------------------------------- --diff


def test_config_differences_lists_the_fields_that_differ():
    assert config_differences(load_config("vod_mvfan"), load_config("vod_pp_mv")) == [("model.radar_assisted", True, False)]
    assert config_differences(load_config("vod_mvfan"), load_config("vod_mvfan")) == []
    to_vod = config_differences(load_config("vod_mvfan"), load_config("vod"))
    assert [key for key, _, _ in to_vod] == [f"model.{k}" for k in config_to_dict(load_config("vod_mvfan"))["model"]]
    assert all(b is None for _, _, b in to_vod)
    keys = [key for key, _, _ in config_differences(load_config("vod_mvfan"), load_config("demo"))]
    assert "train.max_steps" in keys and "grid.bev_cell_m" not in keys and not any(k.startswith("augment") for k in keys)


def test_config_diff_on_the_command_line(capsys, tmp_path):
    assert main(["config", "vod_mvfan", "--diff", "vod_pointpillars"]) == 0
    assert capsys.readouterr().out == ("# vod_mvfan -> vod_pointpillars: 3 fields differ\nmodel.multi_view: true -> false\n"
                                       "model.positional_map: true -> false\nmodel.radar_assisted: true -> false\n")
    assert main(["config", "vod_mvfan", "--set", "train.lr=0.001", "--diff", "vod_mvfan"]) == 0
    assert capsys.readouterr().out == "# vod_mvfan -> vod_mvfan: 1 field differs\ntrain.lr: 0.001 -> 0.003\n"
    assert main(["config", "astyx", "--diff", "vod"]) == 0
    out = capsys.readouterr().out
    assert "data.feature_norm: {} -> {rcs: [-13.0, 14.0], v_r: [-3.0, 8.0], v_r_comp: [-0.1, 6.0]}\n" in out
    assert "data.classes: [Car] -> [Car, Pedestrian, Cyclist]\n" in out
    assert main(["config", "vod", "--diff", "vod_mvfan"]) == 0
    assert "model.knn_k: (absent) -> 16\n" in capsys.readouterr().out
    assert main(["config", "vod", "--diff", "nope"]) == 2
    assert "unknown built-in config 'nope'" in capsys.readouterr().err


# --------------------------------------------------------------------------- the documented example


def test_the_example_in_docs_config_md_loads(tmp_path):
    doc = (PROJECT / "docs" / "config.md").read_text(encoding="utf-8")
    section = doc[doc.index("## Deriving a config"):]
    example = re.search(r"```yaml\n(.*?)```", section, re.S).group(1)
    cfg = load_config(write(tmp_path, "my_vod.yaml", example))
    raw = yaml.safe_load(example)
    assert raw["base"] == "vod_mvfan" and cfg.data.num_scans == raw["data"]["num_scans"] != 1
    assert config_differences(load_config("vod_mvfan"), cfg) == [
        (f"{section}.{key}", config_to_dict(load_config("vod_mvfan"))[section][key], value)
        for section in ("data", "train") for key, value in raw.get(section, {}).items()
    ]
