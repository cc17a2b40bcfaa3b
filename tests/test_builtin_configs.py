"""The shipped configs resolve to exactly what they resolved to when they were complete flat files.

tests/data/resolved_configs/NAME.yaml is the resolved config of each built-in and of each benchmark
config, written by tests/support/regen_resolved_configs.py (see its docstring for regenerating one field
after a meant change).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from mvfan.config import CONFIG_DIR, Config, builtin_config_names, config_from_dict, config_to_dict, load_config
from mvfan.config.files import read_config_source
from mvfan.errors import ConfigError
from support.regen_resolved_configs import FIXTURES, field_differences, shipped_configs

SHIPPED = shipped_configs()


def test_every_shipped_config_has_a_fixture_and_every_fixture_a_config():
    assert sorted(p.stem for p in FIXTURES.glob("*.yaml")) == sorted(SHIPPED)
    assert set(builtin_config_names()) < set(SHIPPED) and len(SHIPPED) == len(builtin_config_names()) + 15


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_config_resolves_to_its_fixture_field_by_field(name):
    expected = yaml.safe_load((FIXTURES / f"{name}.yaml").read_text(encoding="utf-8"))
    differences = field_differences(expected, config_to_dict(load_config(SHIPPED[name])))
    assert not differences, f"{SHIPPED[name]} no longer resolves to {FIXTURES.name}/{name}.yaml:\n  " + "\n  ".join(differences)
    assert load_config(FIXTURES / f"{name}.yaml") == load_config(SHIPPED[name])


def test_field_differences_names_the_key_path():
    a = {"model": {"anchor_z_m": [0.08, 0.165], "knn_k": 16}, "train": {"lr": 0.003}}
    b = {"model": {"anchor_z_m": [0.08, 0.17], "knn_k": 16.0}, "train": {}, "grid": {"x": 1}}
    assert field_differences(a, b) == [
        "model.anchor_z_m[1]: 0.165 != 0.17", "model.knn_k: 16 != 16.0", "train.lr: 0.003 is gone", "train: new, {}",
        "grid.x: new, 1",
    ]
    assert field_differences(a, a) == []


# --------------------------------------------------------------------------- each fact once

MODEL_CONFIGS = [name for name in builtin_config_names() if name not in ("vod", "astyx")]


def test_only_the_dataset_files_stand_alone():
    """Every model config derives from its dataset file; the dataset files and the parts derive from nothing."""
    for name in builtin_config_names():
        src = read_config_source(CONFIG_DIR / f"{name}.yaml", Config)
        dataset = "vod" if name == "demo" else name.split("_")[0]
        assert (src.bases[:1] == (dataset,)) if name in MODEL_CONFIGS else src.bases == (), name
    for part in (CONFIG_DIR / "parts").glob("*.yaml"):
        assert "base" not in yaml.safe_load(part.read_text(encoding="utf-8")), part


@pytest.mark.parametrize("name", MODEL_CONFIGS)
def test_model_configs_leave_no_field_to_the_code_defaults(name):
    """Every value `mvfan config NAME` prints stands, with its comment, in one of the YAML files."""
    src = read_config_source(CONFIG_DIR / f"{name}.yaml", Config)
    for section, fields in config_to_dict(load_config(name)).items():
        missing = [key for key in fields if (section, key) not in src.origin]
        assert not missing, f"{name}: {section}.{missing} not written in any of its files"


@pytest.mark.parametrize("name", ["vod", "astyx"])
def test_dataset_files_write_every_data_grid_and_augment_field(name):
    raw = yaml.safe_load((CONFIG_DIR / f"{name}.yaml").read_text(encoding="utf-8"))
    plain = config_to_dict(load_config(name))
    assert {s: sorted(raw[s]) for s in ("data", "grid", "augment")} == {s: sorted(plain[s]) for s in ("data", "grid", "augment")}
    assert set(raw) == {"data", "grid", "augment"}


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_a_derived_file_writes_no_value_its_bases_give(name, tmp_path):
    """A field a file writes over its bases differs from theirs: no value stands in two files."""
    path = Path(SHIPPED[name]) if "/" in SHIPPED[name] else CONFIG_DIR / f"{name}.yaml"
    src = read_config_source(path, Config)
    if not src.bases:
        return
    own = {k for k, where in src.origin.items() if where == path}
    # the bases alone: the same entries, built-in names kept and paths made absolute
    entries = [e if "/" not in e and not e.endswith(".yaml") else str(path.parent / e) for e in src.bases]
    bases = read_config_source(write_yaml(tmp_path / "bases.yaml", {"base": entries}), Config).raw
    resolved = load_config(path)
    for section, key in sorted(own):
        if key not in bases.get(section, {}):
            continue  # a fact of this file: the switches, or what no base writes
        raw = {s: dict(fields) for s, fields in src.raw.items()}
        raw[section][key] = bases[section][key]
        try:
            assert config_from_dict(raw) != resolved, f"{path.name} restates {section}.{key} of its bases"
        except ConfigError:
            pass  # the bases' value does not even fit with the file's other fields (demo's cylinder grid)


def write_yaml(path: Path, data) -> Path:
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def test_the_package_ships_every_config_file():
    """pyproject's package-data covers mvfan/configs/parts/ too: an installed mvfan finds the bases."""
    import fnmatch
    import re

    pyproject = (CONFIG_DIR.parents[1] / "pyproject.toml").read_text(encoding="utf-8")
    globs = re.findall(r'"([^"]+)"', re.search(r"\[tool.setuptools.package-data\]\nmvfan = \[(.*)\]", pyproject).group(1))
    for path in CONFIG_DIR.rglob("*.yaml"):
        relative = path.relative_to(CONFIG_DIR.parent).as_posix()
        assert any(fnmatch.fnmatch(relative, g) and relative.count("/") == g.count("/") for g in globs), relative
