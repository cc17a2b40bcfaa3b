"""Typed, frozen configuration: one dataclass per stage, loaded strictly from YAML (docs/config.md).

* :mod:`mvfan.config.schema`: the dataclasses, one per section, and :class:`Config`;
* :mod:`mvfan.config.files`: config files, their ``base:`` files and comments; the built-in configs;
* :mod:`mvfan.config.convert`: the generic conversion of YAML values to typed dataclasses;
* :mod:`mvfan.config.load`: loading, overriding, comparing and writing configs;
* :mod:`mvfan.config.dataset_names`: the dataset names, with the protocols and scan counts each accepts.

The names below are what the rest of the package imports from ``mvfan.config``.
"""

from mvfan.config.convert import parse_angle
from mvfan.config.files import CONFIG_DIR, builtin_config_names
from mvfan.config.load import (builtin_config_summary, commented_config, config_differences, config_from_dict, config_to_dict,
                               dump_config, load_config, save_config)
from mvfan.config.schema import AugmentConfig, Config, DataConfig, GridConfig, ModelConfig, TrainConfig

__all__ = [
    "AugmentConfig", "Config", "DataConfig", "GridConfig", "ModelConfig", "TrainConfig", "CONFIG_DIR", "builtin_config_names",
    "builtin_config_summary", "commented_config", "config_differences", "config_from_dict", "config_to_dict", "dump_config",
    "load_config", "parse_angle", "save_config",
]
