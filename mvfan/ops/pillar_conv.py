"""The first convolution over a pillar canvas, computed from the pillars alone.

A radar pseudo-image is zero except at its pillars' pixels: 1-2% of an Astyx BEV canvas. A dense
convolution over it spends nearly all its work on zeros, and its backward computes an input
gradient at every pixel where only the pillars' are used. For the first convolution of each 2D
network (the view ResNets' first block, the BEV backbone's first layer) that was 10-20% of a
training step. Here each pillar's values are multiplied by the whole kernel once,
``T = values @ W`` ((P, C_in) x (C_in, k * k * C_out)), and tap (i, j) of that product is added to
the output pixel the tap reaches; the backward gathers the output gradient at those pixels. The
result is the dense convolution's (to float rounding: the sums run in float32 in another order)
at a few percent of its cost. Products and sums are float32 even under bf16 autocast (the inputs
are rounded to bf16 first, as autocast would), and each output value is rounded once, as oneDNN does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import torch
from torch import Tensor

from mvfan.ops.common import autocast_dtype, pair
from mvfan.ops.pillarize import Pillars, scatter_to_canvas

__all__ = ["PillarCanvas", "conv2d_from_pillars"]


@dataclass(frozen=True)
class PillarCanvas:
    """A (B, C, H, W) canvas that is zero except at its pillars' pixels, kept as those values.

    Attributes:
        values: (P, C) the values at the pillars' pixels (pixels never repeat within a frame).
        pillars: where they lie (``pillar_batch``, ``pillar_rc``, ``canvas_hw``).
        channels_last: the memory layout of the dense maps computed from it.
        offset_rc: (row, column) of this canvas's origin in the pillars' canvas (a crop's corner).
        hw: its (H, W); default the pillars' canvas size.
        frame: keep only the pillars of this frame (a one-frame crop), or all frames.
    """

    values: Tensor
    pillars: Pillars
    channels_last: bool = False
    offset_rc: Tuple[int, int] = (0, 0)
    hw: Optional[Tuple[int, int]] = None
    frame: Optional[int] = None

    @property
    def shape(self) -> Tuple[int, int, int, int]:
        h, w = self.hw if self.hw is not None else self.pillars.canvas_hw
        return (1 if self.frame is not None else self.pillars.batch_size, self.values.shape[1], h, w)

    @property
    def device(self) -> torch.device:
        return self.values.device

    def dense(self) -> Tensor:
        """The canvas as a (B, C, H, W) tensor (differentiable)."""
        if self.frame is None and self.offset_rc == (0, 0) and self.hw is None:
            return scatter_to_canvas(self.values, self.pillars, self.channels_last)
        batch, rows, cols, keep = self.pixels()
        b, c, h, w = self.shape
        out = self.values.new_zeros(b * h * w, c)
        out = out.index_put((((batch * h + rows) * w + cols),), self.values[keep])
        out = out.view(b, h, w, c).permute(0, 3, 1, 2)
        return out if self.channels_last else out.contiguous()

    def pixels(self) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """(frame, row, column) in this canvas of the pillars inside it, and which pillars those are."""
        rc = self.pillars.pillar_rc  # (P, 2)
        batch = self.pillars.pillar_batch
        rows, cols = rc[:, 0] - self.offset_rc[0], rc[:, 1] - self.offset_rc[1]
        _, _, h, w = self.shape
        keep = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        if self.frame is not None:
            keep &= batch == self.frame
            batch = torch.zeros_like(batch)
        return batch[keep], rows[keep], cols[keep], keep

    def crop(self, frame: int, r0: int, r1: int, c0: int, c1: int) -> "PillarCanvas":
        """Frame ``frame``, rows [r0, r1) and columns [c0, c1), as a one-frame canvas."""
        return PillarCanvas(self.values, self.pillars, self.channels_last, (r0, c0), (r1 - r0, c1 - c0), frame)

    def cat(self, other: "PillarCanvas") -> "PillarCanvas":
        """Channels of ``other`` (a canvas of the same pillars) appended."""
        if other.pillars is not self.pillars or (other.offset_rc, other.hw, other.frame) != (self.offset_rc, self.hw, self.frame):
            raise ValueError("PillarCanvas.cat: the canvases must share their pillars and crop")
        values = torch.cat([self.values, other.values.to(self.values.dtype)], dim=1)
        return PillarCanvas(values, self.pillars, self.channels_last, self.offset_rc, self.hw, self.frame)


def _taps(canvas: PillarCanvas, kernel: Tuple[int, int], stride: Tuple[int, int], padding: Tuple[int, int]):
    """The pillars inside the canvas, and for each (pillar, tap) term its kept pillar, tap and flat
    output row (the pixel it reaches), and (Ho, Wo)."""
    batch, rows, cols, keep = canvas.pixels()
    _, _, h, w = canvas.shape
    (kh, kw), (sh, sw), (ph, pw) = kernel, stride, padding
    ho, wo = (h + 2 * ph - kh) // sh + 1, (w + 2 * pw - kw) // sw + 1
    ti = torch.arange(kh, device=rows.device).repeat_interleave(kw)  # (k*k,) tap row
    tj = torch.arange(kw, device=rows.device).repeat(kh)  # (k*k,) tap column
    r = rows[None, :] + ph - ti[:, None]  # (k*k, P'): output row * stride
    c = cols[None, :] + pw - tj[:, None]
    valid = (r >= 0) & (c >= 0) & (r % sh == 0) & (c % sw == 0) & (r // sh < ho) & (c // sw < wo)
    tap, which = torch.nonzero(valid, as_tuple=True)  # (n,), (n,): which indexes the kept pillars
    out = (batch[which] * ho + r[tap, which] // sh) * wo + c[tap, which] // sw  # (n,)
    return torch.nonzero(keep).reshape(-1), which, tap, out, (ho, wo)


class _PillarConv(torch.autograd.Function):
    @staticmethod
    def forward(ctx, values: Tensor, weight: Tensor, bias: Optional[Tensor], canvas: PillarCanvas, stride, padding,
                out_dtype: torch.dtype) -> Tensor:
        with torch.autocast(values.device.type, enabled=False):  # autocast would run the products and sums in bf16
            return _PillarConv._forward(ctx, values, weight, bias, canvas, stride, padding, out_dtype)

    @staticmethod
    def _forward(ctx, values, weight, bias, canvas, stride, padding, out_dtype):
        c_out, c_in, kh, kw = weight.shape
        kept, which, tap, out_rows, (ho, wo) = _taps(canvas, (kh, kw), stride, padding)
        work = torch.promote_types(out_dtype, torch.float32)  # float32 sums (float64 for float64 inputs)
        w2 = weight.to(work).permute(1, 2, 3, 0).reshape(c_in, kh * kw * c_out)  # (C_in, k*k*C_out), columns (tap, out)
        mine = values[kept].to(work)  # (P', C_in)
        products = (mine @ w2).view(mine.shape[0], kh * kw, c_out)  # (P', k*k, C_out)
        touched, slot = torch.unique(out_rows, return_inverse=True)  # output pixels reached, and each term's
        sums = products.new_zeros(touched.shape[0], c_out).index_add_(0, slot, products[which, tap])  # (U, C_out)
        b = canvas.shape[0]
        if bias is None:
            out = values.new_zeros(b * ho * wo, c_out, dtype=out_dtype)
        else:
            out = bias.to(out_dtype).expand(b * ho * wo, c_out).clone()
            sums += bias.to(work)
        out[touched] = sums.to(out_dtype)
        ctx.save_for_backward(mine, w2, kept, which, tap, out_rows)
        ctx.conf = (values.shape, values.dtype, weight.dtype, None if bias is None else bias.dtype, (kh, kw, c_in, c_out))
        out = out.view(b, ho, wo, c_out).permute(0, 3, 1, 2)  # channels_last (B, C_out, Ho, Wo)
        return out if canvas.channels_last else out.contiguous()

    @staticmethod
    def backward(ctx, grad: Tensor):
        with torch.autocast(grad.device.type, enabled=False):
            return _PillarConv._backward(ctx, grad)

    @staticmethod
    def _backward(ctx, grad):
        mine, w2, kept, which, tap, out_rows = ctx.saved_tensors
        shape, values_dtype, weight_dtype, bias_dtype, (kh, kw, c_in, c_out) = ctx.conf
        g_rows = grad.permute(0, 2, 3, 1).reshape(-1, c_out)  # (B*Ho*Wo, C_out), a view for channels_last
        g = mine.new_zeros(mine.shape[0], kh * kw, c_out)  # (P', k*k, C_out) in the working dtype
        g[which, tap] = g_rows[out_rows].to(mine.dtype)
        g = g.view(mine.shape[0], kh * kw * c_out)  # (P', k*k*C_out)
        grad_values = grad_weight = grad_bias = None
        if ctx.needs_input_grad[0]:
            grad_values = mine.new_zeros(shape).index_copy_(0, kept, g @ w2.t()).to(values_dtype)  # (P, C_in)
        if ctx.needs_input_grad[1]:
            grad_weight = (mine.t() @ g).view(c_in, kh, kw, c_out).permute(3, 0, 1, 2).to(weight_dtype)
        if bias_dtype is not None and ctx.needs_input_grad[2]:
            grad_bias = grad.sum(dim=(0, 2, 3), dtype=mine.dtype).to(bias_dtype)
        return grad_values, grad_weight, grad_bias, None, None, None, None


def conv2d_from_pillars(canvas: PillarCanvas, weight: Tensor, bias: Optional[Tensor] = None, stride=1, padding=0) -> Tensor:
    """``F.conv2d(canvas.dense(), weight, bias, stride, padding)`` from the pillars (dilation 1, groups 1).

    Under autocast the inputs are rounded to its dtype and the output is in it, as for a conv.

    Returns:
        (B, C_out, H_out, W_out) in the canvas's layout.
    """
    values = canvas.values
    low = autocast_dtype(values.device)
    out_dtype = low or torch.promote_types(values.dtype, weight.dtype)
    if low is not None:
        values, weight = values.to(low), weight.to(low)
        bias = None if bias is None else bias.to(low)
    return _PillarConv.apply(values, weight, bias, canvas, pair(stride), pair(padding), out_dtype)
