"""The logits of the sigmoid attention maps (Positional Map and radar assisted blocks), and a probe of them.

Two forms, chosen by ``model.attention_logits`` (docs/design.md, "Attention"):

* ``dot`` (the paper read literally): ``x_ij = q_i . k_j / sqrt(d)``. Unbounded: in a trained model the
  logits reach 1e4 and every map saturates into a hard mask (docs/results.md).
* ``cosine``: ``x_ij = tau * (q_i / |q_i|) . (k_j / |k_j|)`` with a learnable temperature
  ``tau = exp(s)``, clamped to ``[TAU_MIN, TAU_MAX]``, so ``|x_ij| <= TAU_MAX``.

:class:`AttentionLogits` prepares ``(query, key, scale)`` for
:func:`mvfan.model.positional_map.frame_sigmoid_attention`; while its ``probe`` list is set (by
:mod:`mvfan.engine.diagnostics`), every forward also appends what the map saw, detached, so that
the diagnostics can rebuild the logits and weights of each frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

ATTENTION_LOGITS = ("dot", "cosine")
# Bounds of the cosine form's temperature: at TAU_MAX a sigmoid weight spans [4.5e-5, 0.99995].
TAU_MIN, TAU_MAX = 0.1, 10.0
TAU_INIT = 1.0


@dataclass(frozen=True)
class AttentionRecord:
    """What one attention map saw in one forward (detached): ``x = scale * query @ key^T`` per frame."""

    query: Tensor  # (N, d)
    key: Tensor  # (N, d)
    scale: float
    offsets: Tensor  # (B+1,)


class AttentionLogits(nn.Module):
    """The logit form of one sigmoid attention map.

    Args:
        d: width of the query and key vectors.
        mode: ``"dot"`` (literal, no parameters) or ``"cosine"`` (a learnable temperature).
    """

    def __init__(self, d: int, mode: str = "dot") -> None:
        super().__init__()
        if mode not in ATTENTION_LOGITS:
            raise ValueError(f"attention logits must be one of {list(ATTENTION_LOGITS)}, got {mode!r}")
        self.d, self.mode = d, mode
        if mode == "cosine":
            self.log_temperature = nn.Parameter(torch.tensor(math.log(TAU_INIT)))
        self.probe: Optional[List[AttentionRecord]] = None

    def temperature(self) -> Tensor:
        """The cosine form's ``tau`` (a 0-d tensor, in its bounds)."""
        return self.log_temperature.clamp(math.log(TAU_MIN), math.log(TAU_MAX)).exp()

    def forward(self, query: Tensor, key: Tensor, offsets: Tensor) -> Tuple[Tensor, Tensor, Union[float, Tensor]]:
        """(N, d) query and key -> the query, key and scale whose ``scale * q @ k^T`` are the logits."""
        if self.mode == "cosine":
            query, key = F.normalize(query, dim=1), F.normalize(key, dim=1)
            scale: Union[float, Tensor] = self.temperature()
        else:
            scale = 1.0 / math.sqrt(query.shape[1])
        if self.probe is not None:
            self.probe.append(AttentionRecord(query.detach().float(), key.detach().float(), float(scale.detach()) if isinstance(scale, Tensor) else scale,
                                              offsets.detach()))
        return query, key, scale
