"""build_model(cfg): the detector a config describes."""

from __future__ import annotations

from mvfan.config import Config
from mvfan.errors import ConfigError
from mvfan.model.detector import MVFAN


def build_model(cfg: Config) -> MVFAN:
    """The MVFAN (or ablation) of ``cfg.model`` on the grids and features of ``cfg``."""
    if cfg.model is None:
        raise ConfigError("the config has no model section; use a model config such as vod_mvfan or astyx_pointpillars "
                          "(`mvfan configs` lists them)")
    return MVFAN(cfg.model, cfg.data, bev_grid=cfg.bev_grid, cylinder_grid=cfg.cylinder_grid)
