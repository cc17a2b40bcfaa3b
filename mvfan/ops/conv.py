"""Convolution weight gradients as plain matrix products (GEMMs), for CPUs where the library's are slow.

On CPUs without AVX-512, oneDNN (what torch runs convolutions with on the CPU) computes the
*weight* gradient of a channels_last convolution with a generic kernel at about a quarter of the
FMA peak (measured: 38-85 GFLOP/s against 190 for its forward and input-gradient kernels and for
MKL's matrix products on the same two cores; benchmarks/RESULTS.md). The weight gradient is itself
a sum of matrix products, which MKL runs near peak:

* **k x k convolution, stride s, padding p** (channels_last input x, output gradient g): with x
  padded and split into its s x s stride phases, each phase a (B, Hq, Wq, C_in) map, tap (i, j) of
  the kernel reads phase (i % s, j % s) shifted by (i // s, j // s). Flattened to rows, that shift
  is a constant row offset o = (i // s) * Wq + j // s, so with g zero-padded to the same
  (B, Hq, Wq, C_out) rows::

      dW[:, :, i, j] = g_rows[:L]^T @ x_phase_rows[o : o + L]     (C_out x L) @ (L x C_in)

  one GEMM per tap over contiguous rows, no im2col copy. Rows that wrap into the padding or the
  next frame meet zero rows of g and add nothing.
* **transposed convolution with kernel = stride = s, no padding** (the BEV backbone's upsampling):
  every output pixel depends on one input pixel, so ``dW = x_rows^T @ g_patches`` with g regrouped
  to one row of s x s x C_out values per input pixel.

Both give the exact weight gradient; only the order of the float additions differs from oneDNN's
(so results agree to float32 rounding, see tests/test_ops_conv.py). The forward pass and the input
gradient still run in torch's own kernels. :class:`Conv2d` and :class:`ConvTranspose2d` are
``nn.Conv2d`` / ``nn.ConvTranspose2d`` with a ``weight_grad`` attribute (``"native"`` or
``"gemm"``) that selects the backward; parameters and state dicts are those of the torch modules.
Which one a machine runs is measured at start-up (:mod:`mvfan.engine.kernels`).
"""

from __future__ import annotations

from typing import Iterable, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mvfan.ops.common import autocast_dtype
from mvfan.ops.common import pair as _pair
from mvfan.ops.pillar_conv import PillarCanvas, conv2d_from_pillars

__all__ = [
    "MIN_CHANNELS_LAST_CPU", "WEIGHT_GRADS", "Conv2d", "ConvTranspose2d", "channels_last_allowed", "conv2d_weight_grad",
    "conv_transpose2d_weight_grad",
]

WEIGHT_GRADS = ("native", "gemm")
# torch 2.13's CPU (oneDNN) backward of a strided 1x1 convolution on a channels_last input with
# fewer than 16 channels corrupts memory (a segfault or "double free" a few steps later; 2, 4, 8 and
# 12 channels reproduce it, 16 and up do not). Narrower CPU networks therefore keep the default layout.
MIN_CHANNELS_LAST_CPU = 16
# Rows of one float32 GEMM: about 1 M values of x and g together, so that a chunk of g stays in
# the L2 cache while the k x k taps reuse it (measured 1.3x faster than whole-map GEMMs for 64
# channels; no difference for 256).
_CHUNK_VALUES = 1 << 20


def channels_last_allowed(widths: Iterable[int], device: torch.device) -> bool:
    """Whether convolutions of these channel widths may run in the channels_last layout on ``device``.

    Everywhere but on the CPU; there only when no width is below :data:`MIN_CHANNELS_LAST_CPU`
    (no widths at all: allowed). Which widths count is the caller's: the kernel plan passes every
    convolution's input and output widths (:mod:`mvfan.engine.kernels`), a view ResNet without a
    plan its stage widths (:meth:`mvfan.model.multiview.MultiScaleResNet.uses_channels_last`).
    """
    if torch.device(device).type != "cpu":
        return True
    return min(widths, default=MIN_CHANNELS_LAST_CPU) >= MIN_CHANNELS_LAST_CPU


def _rows_nhwc(t: Tensor, pad_bottom: int, pad_right: int, pad_top: int = 0, pad_left: int = 0) -> Tensor:
    """(B, C, H, W) any layout -> (B, H', W', C) contiguous, zero-padded (negative pads crop)."""
    return F.pad(t.permute(0, 2, 3, 1), (0, 0, pad_left, pad_right, pad_top, pad_bottom)).contiguous()


def _accumulate(out: Tensor, g_rows: Tensor, x_rows: Tensor, offsets: Sequence[int], length: int) -> None:
    """``out[t] = g_rows[:length]^T @ x_rows[o_t : o_t + length]`` for every tap t.

    float32 and float64 inputs are summed in row chunks (cache reuse of the g chunk over the taps);
    lower precisions in one GEMM per tap, so that each result is rounded once.
    """
    if x_rows.dtype not in (torch.float32, torch.float64):
        gt = g_rows[:length].t()
        for t, o in enumerate(offsets):
            out[t] = torch.mm(gt, x_rows[o : o + length]).float()
        return
    chunk = max(256, _CHUNK_VALUES // (g_rows.shape[1] + x_rows.shape[1]))
    out.zero_()
    for start in range(0, length, chunk):
        stop = min(length, start + chunk)
        gt = g_rows[start:stop].t()  # (C_out, n)
        for t, o in enumerate(offsets):
            out[t].addmm_(gt, x_rows[start + o : stop + o])  # (C_out, n) @ (n, C_in)


def conv2d_weight_grad(x: Tensor, grad: Tensor, weight_shape: Sequence[int], stride, padding) -> Tensor:
    """The weight gradient of ``F.conv2d(x, w, stride=stride, padding=padding)`` (dilation 1, groups 1).

    Args:
        x: (B, C_in, H, W) the convolution's input, any memory layout (channels_last is free).
        grad: (B, C_out, H_out, W_out) gradient of its output.
        weight_shape: (C_out, C_in, kh, kw).

    Returns:
        (C_out, C_in, kh, kw) in x's dtype, stored channels_last.
    """
    c_out, c_in, kh, kw = (int(v) for v in weight_shape)
    (sh, sw), (ph, pw) = _pair(stride), _pair(padding)
    b, _, h, w = x.shape
    h_out, w_out = grad.shape[-2:]
    hq, wq = -(-(h + 2 * ph) // sh), -(-(w + 2 * pw) // sw)  # rows / columns of a stride phase
    xp = _rows_nhwc(x, hq * sh - h - ph, wq * sw - w - pw, ph, pw)  # (B, hq * sh, wq * sw, C_in)
    phases = {}
    for a in range(min(sh, kh)):
        for c in range(min(sw, kw)):
            phase = xp if sh == sw == 1 else xp[:, a::sh, c::sw].contiguous()  # (B, hq, wq, C_in)
            phases[a, c] = phase.view(-1, c_in)
    g_rows = _rows_nhwc(grad, hq - h_out, wq - w_out).view(-1, c_out)  # (B * hq * wq, C_out), zeros past the output
    taps = [(i, j) for i in range(kh) for j in range(kw)]
    offsets = {(i, j): (i // sh) * wq + j // sw for i, j in taps}
    length = g_rows.shape[0] - max(offsets.values())
    work = torch.promote_types(x.dtype, torch.float32)  # sums in float32 (float64 for float64 inputs)
    out = torch.empty((kh * kw, c_out, c_in), dtype=work, device=x.device)
    for key, rows in phases.items():  # the taps reading one phase, in one pass over it
        mine = [t for t, (i, j) in enumerate(taps) if (i % sh, j % sw) == key]
        part = torch.empty((len(mine), c_out, c_in), dtype=work, device=x.device)
        _accumulate(part, g_rows, rows, [offsets[taps[t]] for t in mine], length)
        out[mine] = part
    # (kh * kw, C_out, C_in) -> (C_out, kh, kw, C_in) = channels_last (C_out, C_in, kh, kw)
    return out.view(kh, kw, c_out, c_in).permute(2, 0, 1, 3).contiguous().permute(0, 3, 1, 2).to(x.dtype)


def conv_transpose2d_weight_grad(x: Tensor, grad: Tensor, weight_shape: Sequence[int]) -> Tensor:
    """The weight gradient of ``F.conv_transpose2d(x, w, stride=s)`` with kernel = stride = s, no padding.

    Args:
        x: (B, C_in, H, W), any memory layout.
        grad: (B, C_out, H * s, W * s).
        weight_shape: (C_in, C_out, s, s).

    Returns:
        (C_in, C_out, s, s) in x's dtype, stored channels_last.
    """
    c_in, c_out, s, _ = (int(v) for v in weight_shape)
    b, _, h, w = x.shape
    x_rows = x.permute(0, 2, 3, 1).reshape(-1, c_in)  # (B * H * W, C_in)
    patches = grad.permute(0, 2, 3, 1).reshape(b, h, s, w, s, c_out).permute(0, 1, 3, 2, 4, 5)
    g_rows = patches.reshape(-1, s * s * c_out)  # (B * H * W, s * s * C_out): the s x s patch of each input pixel
    dw = torch.mm(x_rows.t(), g_rows).to(torch.promote_types(x.dtype, torch.float32))
    # (C_in, s, s, C_out) is channels_last (C_in, C_out, s, s)
    return dw.view(c_in, s, s, c_out).permute(0, 3, 1, 2).to(x.dtype)


def _like(grad_w: Tensor, weight: Tensor) -> Tensor:
    """The weight gradient in the weight's memory layout (so that optimizers and DDP buckets need no copy)."""
    return grad_w if grad_w.stride() == weight.stride() else torch.empty_like(weight, dtype=grad_w.dtype).copy_(grad_w)


def _bias_grad(grad: Tensor) -> Tensor:
    """The bias gradient, summed in float32 (float64 for float64 gradients)."""
    return grad.sum(dim=(0, 2, 3), dtype=torch.promote_types(grad.dtype, torch.float32)).to(grad.dtype)


class _ConvGemmWeightGrad(torch.autograd.Function):
    """conv2d whose backward takes the input gradient from torch and the weight gradient from GEMMs."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Optional[Tensor], stride, padding) -> Tensor:
        ctx.save_for_backward(x, weight)
        ctx.conf = (_pair(stride), _pair(padding), bias is not None)
        return F.conv2d(x, weight, bias, stride, padding)

    @staticmethod
    def backward(ctx, grad: Tensor):
        x, weight = ctx.saved_tensors
        stride, padding, has_bias = ctx.conf
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = torch.ops.aten.convolution_backward(grad, x, weight, None, stride, padding, (1, 1), False, (0, 0), 1,
                                                         (True, False, False))[0]
        if ctx.needs_input_grad[1]:
            grad_w = _like(conv2d_weight_grad(x, grad, weight.shape, stride, padding), weight)
        if has_bias and ctx.needs_input_grad[2]:
            grad_b = _bias_grad(grad)
        return grad_x, grad_w, grad_b, None, None


class _ConvTransposeGemmWeightGrad(torch.autograd.Function):
    """conv_transpose2d (kernel = stride, no padding) with the weight gradient from one GEMM."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Optional[Tensor], stride: int) -> Tensor:
        ctx.save_for_backward(x, weight)
        ctx.conf = (stride, bias is not None)
        return F.conv_transpose2d(x, weight, bias, stride)

    @staticmethod
    def backward(ctx, grad: Tensor):
        x, weight = ctx.saved_tensors
        stride, has_bias = ctx.conf
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = torch.ops.aten.convolution_backward(grad, x, weight, None, (stride, stride), (0, 0), (1, 1), True, (0, 0), 1,
                                                         (True, False, False))[0]
        if ctx.needs_input_grad[1]:
            grad_w = _like(conv_transpose2d_weight_grad(x, grad, weight.shape), weight)
        if has_bias and ctx.needs_input_grad[2]:
            grad_b = _bias_grad(grad)
        return grad_x, grad_w, grad_b, None


def _cast_like_autocast(x: Tensor, weight: Tensor, bias: Optional[Tensor]):
    """The casts autocast would apply to a convolution's arguments (a custom Function sees none)."""
    low = autocast_dtype(x.device)
    if low is None or not x.is_floating_point():
        return x, weight, bias
    return x.to(low), weight.to(low), None if bias is None else bias.to(low)


def _uses_gemm(module: nn.Module, x: Tensor) -> bool:
    return module.weight_grad == "gemm" and torch.is_grad_enabled() and module.weight.requires_grad and x.dim() == 4


class Conv2d(nn.Conv2d):
    """``nn.Conv2d`` whose weight gradient is computed by GEMMs when ``weight_grad == "gemm"``, and
    that convolves a :class:`mvfan.ops.pillar_conv.PillarCanvas` from its pillars.

    The GEMM path covers ungrouped, undilated convolutions with numeric padding (anything else
    keeps torch's backward). Forward values are torch's in both modes.
    """

    weight_grad: str = "native"

    def forward(self, x) -> Tensor:
        plain = self.groups != 1 or self.dilation != (1, 1) or isinstance(self.padding, str) or self.padding_mode != "zeros"
        if isinstance(x, PillarCanvas):  # the first conv over a pillar canvas: from its pillars
            if plain:
                return super().forward(x.dense())
            return conv2d_from_pillars(x, self.weight, self.bias, self.stride, self.padding)
        if plain or not _uses_gemm(self, x):
            return super().forward(x)
        x, weight, bias = _cast_like_autocast(x, self.weight, self.bias)
        return _ConvGemmWeightGrad.apply(x, weight, bias, self.stride, self.padding)


class ConvTranspose2d(nn.ConvTranspose2d):
    """``nn.ConvTranspose2d`` whose weight gradient is one GEMM when ``weight_grad == "gemm"`` and
    kernel = stride with no padding (the upsampling of PointPillars' backbone); otherwise torch's."""

    weight_grad: str = "native"

    def forward(self, x: Tensor, output_size=None) -> Tensor:
        patch = (self.kernel_size == self.stride and self.kernel_size[0] == self.kernel_size[1] and self.padding == (0, 0)
                 and self.output_padding == (0, 0) and self.groups == 1 and self.dilation == (1, 1))
        if output_size is not None or not patch or not _uses_gemm(self, x):
            return super().forward(x, output_size)
        x, weight, bias = _cast_like_autocast(x, self.weight, self.bias)
        return _ConvTransposeGemmWeightGrad.apply(x, weight, bias, self.stride[0])
