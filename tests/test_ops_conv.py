"""mvfan.ops.conv and pillar_conv: the GEMM weight gradients and the convolution from pillars
compute what torch's kernels compute.

Float32 comparisons use the error bound of a sum of products: a float32 dot product of length K is
within gamma_K * sum_i |a_i b_i| of the exact value (gamma_K = K u / (1 - K u), u = 2^-24) in any
summation order, so a result is checked against the float64 one with that bound, computed from the
absolute values. float64 runs must agree to float64 rounding: two float64 sums of the same K terms
differ by at most 2 gamma_K(2^-53) * sum_i |a_i b_i|; where K <= 45 and the terms are O(1) (the
pillar convolution and head tests) that is below 2e-13, so 1e-12 is used there.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from mvfan.ops.conv import Conv2d, ConvTranspose2d, conv2d_weight_grad, conv_transpose2d_weight_grad
from mvfan.ops.pillar_conv import PillarCanvas, conv2d_from_pillars
from mvfan.ops.pillarize import pillarize, scatter_to_canvas
from mvfan.structures import GridSpec

U32 = 2.0 ** -24
U16 = 2.0 ** -8  # bf16 unit roundoff (8 significand bits): rounding to nearest moves a value by at most U16 of it


def _gamma(k: int, u: float = U32) -> float:
    return k * u / (1 - k * u)


def _bf16_bound(exact, absolute, k: int):
    """Bound on a float32 sum of K exact products of bf16 values, rounded once to bf16: the sum is within
    gamma_K * sum |a_i b_i| of the exact value s, and rounding adds at most U16 * (|s| + that)."""
    err32 = _gamma(k) * absolute
    return U16 * (exact.abs() + err32) + err32


def _conv_wgrad64(x, g, shape, stride, padding):
    w = torch.zeros(shape, dtype=torch.float64, requires_grad=True)
    out = F.conv2d(x.double(), w, None, stride, padding)
    return torch.autograd.grad(out, w, g.double())[0]


CASES = [  # (C_in, C_out, kernel, stride, padding, H, W)
    (5, 7, 3, 1, 1, 13, 11),
    (6, 4, 3, 2, 1, 17, 10),
    (3, 5, 3, 2, 1, 16, 16),
    (4, 6, 1, 2, 0, 9, 12),
    (4, 3, 3, 1, 0, 8, 9),
    (2, 3, 5, 3, 2, 14, 11),
]


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("channels_last", [False, True])
def test_conv_weight_grad_within_the_float32_bound_and_exact_in_float64(case, channels_last):
    c_in, c_out, k, s, p, h, w = case
    g = torch.Generator().manual_seed(hash(case) % 1000)
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    x = torch.randn(2, c_in, h, w, generator=g).contiguous(memory_format=fmt)
    ho, wo = (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1
    grad = torch.randn(2, c_out, ho, wo, generator=g).contiguous(memory_format=fmt)
    shape = (c_out, c_in, k, k)
    exact = _conv_wgrad64(x, grad, shape, s, p)
    ours = conv2d_weight_grad(x, grad, shape, s, p)
    assert ours.shape == shape and ours.dtype == torch.float32
    absolute = _conv_wgrad64(x.abs(), grad.abs(), shape, s, p)
    assert bool(((ours.double() - exact).abs() <= _gamma(2 * ho * wo) * absolute).all())
    ours64 = conv2d_weight_grad(x.double(), grad.double(), shape, s, p)
    assert bool(((ours64 - exact).abs() <= 2 * _gamma(2 * ho * wo, 2.0 ** -53) * absolute).all())


def test_conv_transpose_weight_grad_within_the_float32_bound():
    g = torch.Generator().manual_seed(1)
    for c_in, c_out, s in ((6, 5, 2), (4, 3, 4), (3, 7, 1)):
        x = torch.randn(2, c_in, 7, 5, generator=g).contiguous(memory_format=torch.channels_last)
        grad = torch.randn(2, c_out, 7 * s, 5 * s, generator=g)
        w = torch.zeros(c_in, c_out, s, s, dtype=torch.float64, requires_grad=True)

        def exact(a, b):
            return torch.autograd.grad(F.conv_transpose2d(a.double(), w, None, s), w, b.double())[0]

        ours = conv_transpose2d_weight_grad(x, grad, w.shape)
        bound = _gamma(2 * 7 * 5) * exact(x.abs(), grad.abs())
        assert bool(((ours.double() - exact(x, grad)).abs() <= bound).all())


@pytest.mark.parametrize("module", ["conv", "conv_stride2", "transpose"])
def test_gemm_modules_match_torch_forward_and_backward(module):
    torch.manual_seed(0)
    if module == "transpose":
        m = ConvTranspose2d(6, 5, kernel_size=2, stride=2, bias=True)
        x = torch.randn(2, 6, 9, 7)
        f = lambda a, w, b: F.conv_transpose2d(a, w, b, 2)  # noqa: E731
    else:
        stride = 2 if module == "conv_stride2" else 1
        m = Conv2d(6, 5, kernel_size=3, stride=stride, padding=1, bias=True)
        x = torch.randn(2, 6, 12, 9)
        f = lambda a, w, b: F.conv2d(a, w, b, stride, 1)  # noqa: E731
    m = m.to(memory_format=torch.channels_last)
    x = x.contiguous(memory_format=torch.channels_last)
    grads = {}
    for mode in ("native", "gemm"):
        m.weight_grad = mode
        m.zero_grad()
        xx = x.clone().requires_grad_()
        y = m(xx)
        g = torch.linspace(-1, 1, y.numel()).view_as(y)
        y.backward(g)
        grads[mode] = (y.detach(), xx.grad, m.weight.grad.clone(), m.bias.grad.clone())
    assert torch.equal(grads["native"][0], grads["gemm"][0]) and torch.equal(grads["native"][1], grads["gemm"][1])

    def exact(a, gg):  # float64 weight and bias gradients for inputs a and output gradient gg
        w = m.weight.detach().double().requires_grad_()
        b = m.bias.detach().double().requires_grad_()
        return torch.autograd.grad(f(a.double(), w, b), (w, b), gg.double())

    (w64, b64), (w_abs, b_abs) = exact(x, g), exact(x.abs(), g.abs())
    k = g.numel() // g.shape[1]  # terms of each sum: 2 * H_out * W_out (x the taps' share for the weights)
    for mode in ("native", "gemm"):  # torch's kernels and the GEMMs both stay within the bound
        _, _, gw, gb = grads[mode]
        assert bool(((gw.double() - w64).abs() <= _gamma(k) * w_abs).all()), mode
        assert bool(((gb.double() - b64).abs() <= _gamma(k) * b_abs).all()), mode


def test_gemm_weight_grad_under_bf16_autocast():
    torch.manual_seed(0)
    m = Conv2d(16, 16, kernel_size=3, padding=1, bias=False).to(memory_format=torch.channels_last)
    x = torch.randn(2, 16, 20, 14).contiguous(memory_format=torch.channels_last)
    m.weight_grad = "gemm"
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = m(x)
    assert y.dtype == torch.bfloat16
    y.float().square().sum().backward()
    assert m.weight.grad.dtype == torch.float32
    # The output gradient 2y is exact in bf16, and x is rounded to bf16 as autocast does: the weight
    # gradient is a sum of K = 2 * 20 * 14 exact products in float32, rounded once to bf16.
    xb, g = x.bfloat16().double(), 2 * y.double()
    exact = _conv_wgrad64(xb, g, m.weight.shape, 1, 1)
    bound = _bf16_bound(exact, _conv_wgrad64(xb.abs(), g.abs(), m.weight.shape, 1, 1), 2 * 20 * 14)
    assert bool(((m.weight.grad.double() - exact).abs() <= bound).all())
    assert m.weight.grad.stride() == m.weight.stride()  # in the weight's layout


@pytest.mark.parametrize("channels_last", [False, True])
def test_gemm_weight_gradients_come_in_the_weights_layout(channels_last):
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    for m in (Conv2d(4, 6, kernel_size=3, padding=1, bias=True), ConvTranspose2d(4, 6, kernel_size=2, stride=2, bias=True)):
        m = m.double().to(memory_format=fmt)
        m.weight_grad = "gemm"
        x = torch.randn(2, 4, 7, 5, dtype=torch.float64).contiguous(memory_format=fmt)
        y = m(x)
        y.square().sum().backward()
        assert m.weight.grad.stride() == m.weight.stride() and m.bias.grad.dtype == torch.float64
        ref = (torch.nn.Conv2d if isinstance(m, Conv2d) else torch.nn.ConvTranspose2d)(4, 6, m.kernel_size, m.stride, m.padding).double()
        ref.load_state_dict(m.state_dict())
        ref(x).square().sum().backward()
        # Each weight gradient sums at most x.numel() products of distinct x values with |g| <= max |2y|,
        # each bias gradient the output gradients: two float64 orders differ by 2 gamma_K of that.
        g = 2 * y.detach().abs()
        tol_w = 2 * _gamma(x.numel(), 2.0 ** -53) * float(g.max() * x.abs().sum())
        assert float((m.weight.grad - ref.weight.grad).abs().max()) <= tol_w
        assert float((m.bias.grad - ref.bias.grad).abs().max()) <= 2 * _gamma(g[:, 0].numel(), 2.0 ** -53) * float(g.sum())


def test_grouped_and_dilated_convs_keep_torch_backward():
    m = Conv2d(4, 4, kernel_size=3, padding=2, dilation=2, groups=2)
    m.weight_grad = "gemm"
    x = torch.randn(1, 4, 8, 8, requires_grad=True)
    m(x).sum().backward()
    ref = torch.nn.Conv2d(4, 4, kernel_size=3, padding=2, dilation=2, groups=2)
    ref.load_state_dict(m.state_dict())
    xr = x.detach().clone().requires_grad_()
    ref(xr).sum().backward()
    torch.testing.assert_close(m.weight.grad, ref.weight.grad)


# --------------------------------------------------------------------------- convolution from pillars


def _pillars(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    grid = GridSpec((0.0, -6.4, -3.0), (12.8, 6.4, 1.0), (0.4, 0.4, 4.0))
    xyz = torch.rand(300, 3, generator=g) * torch.tensor([12.8, 12.8, 4.0]) + torch.tensor([0.0, -6.4, -3.0])
    return pillarize(xyz, torch.tensor([0, 120, 120, 300]), grid)  # three frames, the second empty


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("kernel,stride,padding,bias", [(3, 1, 1, False), (3, 2, 1, True), (1, 2, 0, False), (3, 1, 0, True)])
def test_conv_from_pillars_equals_the_dense_conv(channels_last, kernel, stride, padding, bias):
    pillars = _pillars()
    g = torch.Generator().manual_seed(kernel * 10 + stride)
    values = torch.randn(pillars.num_pillars, 5, dtype=torch.float64, generator=g, requires_grad=True)
    weight = torch.randn(7, 5, kernel, kernel, dtype=torch.float64, generator=g, requires_grad=True)
    b = torch.randn(7, dtype=torch.float64, generator=g, requires_grad=True) if bias else None
    leaves = [values, weight] + ([b] if bias else [])
    ref = F.conv2d(scatter_to_canvas(values, pillars, channels_last), weight, b, stride, padding)
    out = conv2d_from_pillars(PillarCanvas(values, pillars, channels_last), weight, b, stride, padding)
    assert out.shape == ref.shape and out.is_contiguous(memory_format=torch.channels_last) == channels_last
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    grad = torch.randn(ref.shape, dtype=torch.float64, generator=g)
    for a, c in zip(torch.autograd.grad(out, leaves, grad), torch.autograd.grad(ref, leaves, grad)):
        torch.testing.assert_close(a, c, rtol=1e-12, atol=1e-12)


def test_pillar_canvas_crop_dense_and_cat():
    pillars = _pillars(1)
    values = torch.randn(pillars.num_pillars, 4, dtype=torch.float64)
    canvas = PillarCanvas(values, pillars, True)
    torch.testing.assert_close(canvas.dense(), scatter_to_canvas(values, pillars, True))
    crop = canvas.crop(2, 4, 20, 6, 30)
    assert crop.shape == (1, 4, 16, 24)
    assert torch.equal(crop.dense(), scatter_to_canvas(values, pillars, True)[2:3, :, 4:20, 6:30])
    w = torch.randn(3, 4, 3, 3, dtype=torch.float64)
    torch.testing.assert_close(conv2d_from_pillars(crop, w, None, 1, 1), F.conv2d(crop.dense(), w, None, 1, 1))
    both = canvas.cat(PillarCanvas(values[:, :2], pillars, True))
    assert both.shape[1] == 6 and torch.equal(both.dense()[:, 4:], canvas.dense()[:, :2])
    with pytest.raises(ValueError, match="share"):
        canvas.cat(PillarCanvas(values, _pillars(2), True))


def test_conv_from_pillars_under_bf16_autocast_rounds_like_the_conv():
    pillars = _pillars()
    values, weight = torch.randn(pillars.num_pillars, 8), torch.randn(6, 8, 3, 3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = conv2d_from_pillars(PillarCanvas(values, pillars, True), weight, None, 1, 1)
        ref = F.conv2d(scatter_to_canvas(values, pillars, True), weight, None, 1, 1)
    assert out.dtype == ref.dtype == torch.bfloat16
    # Products of the bf16-rounded inputs, exact in float32, summed in float32 (K = 8 * 9 terms) and
    # rounded once to bf16, as the convolution does: within the bound at every pixel.
    vb, wb = values.bfloat16().double(), weight.bfloat16().double()
    exact = F.conv2d(scatter_to_canvas(vb, pillars, True), wb, None, 1, 1)
    absolute = F.conv2d(scatter_to_canvas(vb.abs(), pillars, True), wb.abs(), None, 1, 1)
    assert bool(((out.double() - exact).abs() <= _bf16_bound(exact, absolute, 8 * 9)).all())
