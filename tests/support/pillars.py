"""A reference for the tests: the dense canvas read back at the pillars' pixels.

The package never needs it (its views gather at the pillars inside their own layouts); the tests
use it to check ``scatter_to_canvas`` and the pillar-sparse view ResNets against the dense path.
"""

from __future__ import annotations

from torch import Tensor

from mvfan.ops.pillarize import Pillars


def gather_from_canvas(canvas: Tensor, pillars: Pillars) -> Tensor:
    """Canvas features at the pillars' pixels (differentiable): the inverse of ``scatter_to_canvas``.

    Args:
        canvas: (B, C, H, W) with the pillars' canvas size.
        pillars: the pillars.

    Returns:
        (P, C).
    """
    height, width = pillars.canvas_hw
    if canvas.dim() != 4 or canvas.shape[0] != pillars.batch_size or tuple(canvas.shape[2:]) != (height, width):
        raise ValueError(f"canvas must be ({pillars.batch_size}, C, {height}, {width}), got shape {tuple(canvas.shape)}")
    flat = canvas.flatten(2)  # (B, C, H*W)
    return flat[pillars.pillar_batch, :, pillars.pillar_pixel()]  # (P, C)
