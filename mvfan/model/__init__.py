"""MVFAN, the PointPillars baseline and the paper's ablations (docs/design.md)."""

from mvfan.model.build import build_model
from mvfan.model.detector import MVFAN, LossOutput, ModelOutput

__all__ = ["MVFAN", "LossOutput", "ModelOutput", "build_model"]
