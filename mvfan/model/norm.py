"""Precise BatchNorm statistics: recompute the running mean / variance from given batches.

BatchNorm's running statistics follow the training batches with a small momentum (0.01 as in
PointPillars), so after a short run they lag the weights; evaluation then sees different
activations than training did. Recomputing them as the exact average over a few batches (with the
weights fixed) removes the lag. Used after short runs and in tests that overfit a few frames.
"""

from __future__ import annotations

from typing import Callable, Iterable

import torch
from torch import nn


@torch.no_grad()
def recompute_batchnorm_stats(model: nn.Module, batches: Iterable, forward: Callable[[nn.Module, object], object]) -> int:
    """Reset every BatchNorm's running statistics and re-estimate them over ``batches``.

    Args:
        model: the model; its training flag is restored afterwards.
        batches: the inputs to run (each passed to ``forward``).
        forward: ``forward(model, batch)`` runs the model on one batch.

    Returns:
        The number of batches used (0 leaves the statistics reset to mean 0, variance 1).
    """
    norms = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    saved = [(m, m.momentum) for m in norms]
    was_training = model.training
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over the batches below
    model.train()
    count = 0
    try:
        for batch in batches:
            forward(model, batch)
            count += 1
    finally:
        for m, momentum in saved:
            m.momentum = momentum
        model.train(was_training)
    return count
