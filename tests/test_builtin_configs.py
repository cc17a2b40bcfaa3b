"""The shipped configs resolve to exactly what they resolved to when they were complete flat files.

tests/data/resolved_configs/NAME.yaml is the resolved config of each built-in and of each benchmark
config, written by tests/regen_resolved_configs.py (see its docstring for regenerating one field
after a meant change).
"""

from __future__ import annotations

import pytest
import yaml

from mvfan.config import builtin_config_names, config_to_dict, load_config
from regen_resolved_configs import FIXTURES, field_differences, shipped_configs

SHIPPED = shipped_configs()


def test_every_shipped_config_has_a_fixture_and_every_fixture_a_config():
    assert sorted(p.stem for p in FIXTURES.glob("*.yaml")) == sorted(SHIPPED)
    assert set(builtin_config_names()) < set(SHIPPED) and len(SHIPPED) == len(builtin_config_names()) + 4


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
