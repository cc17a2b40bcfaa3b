"""Multi-view encoders, Positional Map and the Radar Feature Assisted backbone (small sizes, CPU)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from mvfan.model.multiview import MultiScaleResNet, ViewEncoder, ViewFeatures
from mvfan.model.pfn import PillarFeatureNet, cylinder_coords, decorate_bev, decorate_cylinder, decorated_channels
from mvfan.model.positional_map import PositionalMap, PositionalMapOutput, frame_sigmoid_attention, local_geometry
from mvfan.model.radar_backbone import RadarAssistedBlock, RadarFeatureBackbone
from mvfan.ops.pillarize import pillarize
from mvfan.structures import GridSpec
from support.pillars import gather_from_canvas

# Odd canvas sizes on purpose: 9 x 7 (BEV) and 15 x 9 (cylinder phi x z).
BEV = GridSpec(lower=(0.0, -2.8, -3.0), upper=(7.2, 2.8, 2.0), cell_size=(0.8, 0.8, 5.0))
CYL = GridSpec(lower=(0.0, 0.0, -3.0), upper=(10.0, math.pi, 1.5), cell_size=(10.0, math.pi / 15, 0.5), axis_names=("rho", "phi", "z"))
C = 5  # raw point features: x y z + 2 radar columns


def _points(counts, seed=0):
    """Packed random points inside both grids: xyz (N, 3), features (N, C), offsets (B+1,)."""
    g = torch.Generator().manual_seed(seed)
    n = sum(counts)
    xyz = torch.rand(n, 3, generator=g) * torch.tensor([6.9, 5.4, 4.3]) + torch.tensor([0.1, -2.7, -2.9])
    features = torch.cat([xyz, torch.randn(n, C - 3, generator=g)], dim=1)
    offsets = torch.tensor([0] + list(counts)).cumsum(0)
    return xyz, features, offsets


def _view(view, use_resnet=True):
    return ViewEncoder(
        grid=BEV if view == "bev" else CYL,
        view=view,
        num_point_features=C,
        pfn_channels=8,
        resnet_strides=(1, 2, 4),
        resnet_channels=(8, 12, 16),
        out_channels=8 if not use_resnet else 6,
        max_points_per_pillar=3,
        use_resnet=use_resnet,
    )


def _randomise_bn(module):
    """Non-trivial running statistics, so eval-mode tests exercise the affine part of BN."""
    g = torch.Generator().manual_seed(1)
    for m in module.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
    return module


def _check_grads(module):
    for name, p in module.named_parameters():
        assert p.grad is not None, f"no gradient for {name}"
        assert torch.isfinite(p.grad).all(), f"non-finite gradient for {name}"
        assert p.grad.abs().sum() > 0, f"zero gradient for {name}"


# --------------------------------------------------------------------------- decoration and PFN


def test_decorated_channels():
    assert decorated_channels(7, "bev") == 12
    assert decorated_channels(7, "cylinder") == 15
    with pytest.raises(ValueError):
        decorated_channels(7, "range")


def test_decorate_bev_hand_case():
    # Pillar of cell (1, 2): x in [0.8, 1.6), y in [-1.2, -0.4), centre (1.2, -0.8). A third point alone elsewhere.
    xyz = torch.tensor([[1.0, -1.0, 0.5], [1.5, -0.5, -0.5], [5.0, 2.0, 1.0]])
    feats = torch.tensor([[10.0, 1.0], [20.0, 2.0], [30.0, 3.0]])
    pillars = pillarize(xyz, torch.tensor([0, 3]), BEV, max_points_per_pillar=10)
    dec = decorate_bev(xyz, feats, pillars)
    expected = torch.tensor(
        [
            [10.0, 1.0, -0.25, -0.25, 0.5, -0.2, -0.2],
            [20.0, 2.0, 0.25, 0.25, -0.5, 0.3, 0.3],
            [30.0, 3.0, 0.0, 0.0, 0.0, 5.0 - 5.2, 2.0 - 2.4],
        ]
    )
    assert dec.shape == (3, decorated_channels(2, "bev"))
    torch.testing.assert_close(dec, expected, atol=1e-5, rtol=0)
    # With a cap of one point the mean is the first point's position only.
    capped = decorate_bev(xyz, feats, pillarize(xyz, torch.tensor([0, 3]), BEV, max_points_per_pillar=1))
    torch.testing.assert_close(capped[1, 2:5], xyz[1] - xyz[0], atol=1e-6, rtol=0)


def test_cylinder_coords_and_decoration_hand_case():
    # A: rho 2, phi pi/2 (straight ahead), z 0.2; B: rho 4, 0.05 rad to the left, z 0.4. Same pillar:
    # phi cell 7 (centre 7.5 * pi / 15 = pi / 2), z cell 6 (centre 0.25).
    xyz = torch.tensor([[2.0, 0.0, 0.2], [4.0 * math.cos(0.05), 4.0 * math.sin(0.05), 0.4]])
    cyl = cylinder_coords(xyz)
    torch.testing.assert_close(cyl, torch.tensor([[2.0, math.pi / 2, 0.2], [4.0, math.pi / 2 + 0.05, 0.4]]), atol=1e-6, rtol=0)
    torch.testing.assert_close(cylinder_coords(torch.tensor([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]))[:, 1], torch.tensor([math.pi, 0.0]))
    feats = torch.tensor([[7.0], [8.0]])
    pillars = pillarize(cyl, torch.tensor([0, 2]), CYL)
    assert pillars.num_pillars == 1
    dec = decorate_cylinder(xyz, cyl, feats, pillars)
    expected = torch.tensor(
        [
            [7.0, 2.0, math.pi / 2, 0.2, -1.0, -0.025, -0.1, 0.0, -0.05],
            [8.0, 4.0, math.pi / 2 + 0.05, 0.4, 1.0, 0.025, 0.1, 0.05, 0.15],
        ]
    )
    assert dec.shape == (2, decorated_channels(1, "cylinder"))
    torch.testing.assert_close(dec, expected, atol=1e-5, rtol=0)


def test_pfn_max_over_kept_points():
    xyz = torch.tensor([[1.0, -1.0, 0.5], [1.5, -0.5, -0.5], [1.1, -0.9, 0.0], [5.0, 2.0, 1.0]])
    feats = torch.randn(4, 2, generator=torch.Generator().manual_seed(0))
    pillars = pillarize(xyz, torch.tensor([0, 4]), BEV, max_points_per_pillar=2)
    dec = decorate_bev(xyz, feats, pillars)
    pfn = _randomise_bn(PillarFeatureNet(in_channels=dec.shape[1], out_channels=4)).eval()
    out = pfn(dec, pillars)
    point = torch.relu(pfn.layer.norm(pfn.layer.linear(dec)))  # (4, 4)
    assert out.shape == (2, 4)
    torch.testing.assert_close(out[0], torch.maximum(point[0], point[1]))  # point 2 is beyond the cap
    torch.testing.assert_close(out[1], point[3])


# --------------------------------------------------------------------------- view encoders


@pytest.mark.parametrize("view", ["bev", "cylinder"])
@pytest.mark.parametrize("use_resnet", [True, False])
def test_view_encoder_shapes_with_empty_and_single_point_frames(view, use_resnet):
    counts = [20, 0, 1, 13]
    xyz, feats, offsets = _points(counts)
    enc = _view(view, use_resnet)
    for train in (True, False):
        enc.train(train)
        out = enc(xyz, feats, offsets)
        assert isinstance(out, ViewFeatures)
        assert out.point_features.shape == (sum(counts), enc.out_channels)
        assert out.pillar_features.shape == (out.pillars.num_pillars, 8)
        hw = (9, 7) if view == "bev" else (15, 9)
        assert out.canvas.shape == (4, 8) + hw
        assert out.canvas.dense()[1].abs().sum() == 0  # the empty frame
        assert torch.isfinite(out.point_features).all()


def test_resnet_output_matches_odd_canvas_sizes():
    net = MultiScaleResNet(in_channels=3, stage_channels=(4, 4, 4), strides=(1, 2, 4), out_channels=5)
    for hw in [(9, 7), (1280 // 64, 101 // 4), (5, 3), (1, 1)]:
        assert net.dense(torch.randn(2, 3, *hw)).shape == (2, 5) + hw
    with pytest.raises(ValueError):
        MultiScaleResNet(in_channels=3, stage_channels=(4, 4, 4), strides=(1, 2, 3), out_channels=5)


@pytest.mark.parametrize("view", ["bev", "cylinder"])
def test_resnet_at_pillars_equals_dense_then_gather(view):
    xyz, feats, offsets = _points([30, 0, 1, 17])
    enc = _randomise_bn(_view(view)).eval()
    out = enc(xyz, feats, offsets)
    dense = gather_from_canvas(enc.resnet.dense(out.canvas.dense()), out.pillars)  # (P, out)
    torch.testing.assert_close(enc.resnet.at_pillars(out.canvas.dense(), out.pillars), dense, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out.point_features, dense[out.pillars.point_pillar], atol=1e-5, rtol=1e-5)


def test_view_encoder_whole_batch_empty_and_single_point_training():
    enc = _view("cylinder")
    out = enc(torch.zeros(0, 3), torch.zeros(0, C), torch.tensor([0, 0, 0]))
    assert out.point_features.shape == (0, 6) and out.canvas.shape == (2, 8, 15, 9)
    xyz, feats, offsets = _points([1])
    assert enc.train()(xyz, feats, offsets).point_features.shape == (1, 6)


@pytest.mark.parametrize("view", ["bev", "cylinder"])
def test_view_encoder_frames_never_mix(view):
    xyz, feats, offsets = _points([15, 9])
    enc = _randomise_bn(_view(view)).eval()
    base = enc(xyz, feats, offsets).point_features
    xyz2, feats2 = xyz.clone(), feats.clone()
    xyz2[:15] = xyz2[:15].flip(0) * 0.9 + 0.05
    feats2[:15] = torch.randn(15, C)
    moved = enc(xyz2, feats2, offsets).point_features
    torch.testing.assert_close(moved[15:], base[15:], atol=1e-6, rtol=0)
    assert not torch.allclose(moved[:15], base[:15])


@pytest.mark.parametrize("view", ["bev", "cylinder"])
def test_view_encoder_gradients_and_inputs_unchanged(view):
    xyz, feats, offsets = _points([25, 1, 0, 12])
    copies = (xyz.clone(), feats.clone(), offsets.clone())
    enc = _view(view).train()
    out = enc(xyz, feats, offsets)
    (out.point_features * torch.randn_like(out.point_features)).sum().backward()
    _check_grads(enc)
    for a, b in zip((xyz, feats, offsets), copies):
        assert torch.equal(a, b)


# --------------------------------------------------------------------------- positional map


def test_local_geometry_hand_case():
    xyz = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [9.0, 9.0, 9.0]])
    geo = local_geometry(xyz, torch.tensor([0, 2, 3]), k=16)  # frame 0: 2 points, frame 1: 1 point
    expected = torch.tensor(
        [[1.0, 0.0, 0.0, -1.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0], [9.0, 9.0, 9.0, 0.0, 0.0, 0.0, 0.0]]
    )
    torch.testing.assert_close(geo, expected)


def _dense_reference(query, key, value, offsets):
    """The whole N x N matrix at once, frames kept apart by a block-diagonal mask."""
    batch = torch.repeat_interleave(torch.arange(offsets.numel() - 1), offsets[1:] - offsets[:-1])
    w = torch.sigmoid(query @ key.T / math.sqrt(query.shape[1])) * (batch[:, None] == batch[None, :])
    return (w / w.sum(dim=1, keepdim=True)) @ value


def _attention_error_bound(q, k, v, scale):
    """(n, 1) bound on |a - b| for two float32 evaluations a, b of softmax(logsigmoid(q k^T scale)) @ v.

    Each logit is a dot product of length d: its float32 value is within gamma_d * sum_i |q_i k_i|
    * scale of the exact one (gamma_d = d u / (1 - d u), u = 2^-24), in either evaluation, whatever
    the order of the sum (which differs between AVX2 and AVX-512 kernels). With logits near -1e4
    that is about 1e-3, the float32 spacing there. logsigmoid(x) = x - log1p(exp(x)) moves it by
    rounding only. A weight exp(s_j - max s) then carries two such errors per evaluation, so the two
    evaluations' weights differ by a factor within exp(+-4 delta), delta the row's largest logit
    error; a weighted mean of v moves by at most twice that relative change times max |v|. The
    final sums add n rounding errors of u max |v| each.
    """
    u = 2.0 ** -24
    d = q.shape[1]
    gamma = d * u / (1 - d * u)
    delta = (gamma * (q.abs() @ k.abs().T) * scale).amax(dim=1, keepdim=True)  # (n, 1)
    vmax = v.abs().max()
    return 2 * (torch.exp(4 * delta) - 1) * vmax + 4 * k.shape[0] * u * vmax


def test_frame_attention_is_finite_where_every_sigmoid_underflows():
    """Rows whose logits all lie below about -104 made sigmoid / sum 0 / 0 (NaN) and killed training
    steps on real Astyx frames. The normalised weights are a softmax of logsigmoid: well defined there
    (about softmax(x) for x << 0), finite in backward, and equal to the literal formula elsewhere."""
    g = torch.Generator().manual_seed(5)
    offsets = torch.tensor([0, 6, 10])
    q = torch.rand(10, 4, generator=g) + 0.1  # positive rows
    k = torch.randn(10, 4, generator=g)
    v = torch.randn(10, 3, generator=g)
    for shift in (300.0, 1e4):
        kk = k - shift  # every logit of every row far below zero
        leaves = [t.clone().requires_grad_(True) for t in (q, kk, v)]
        out = frame_sigmoid_attention(*leaves, offsets)
        assert bool(torch.isfinite(out).all())
        out.sum().backward()
        assert all(bool(torch.isfinite(t.grad).all()) for t in leaves)
        logits = (q @ kk.T) / 2.0
        assert float(logits.max()) < -104
        assert bool(torch.isnan(_dense_reference(q, kk, v, offsets)).all())  # the literal formula: 0 / 0
        for lo, hi in ((0, 6), (6, 10)):  # the limit: softmax of the logits within the frame
            expected = torch.softmax(F.logsigmoid(logits[lo:hi, lo:hi]), dim=1) @ v[lo:hi]
            bound = _attention_error_bound(q[lo:hi], kk[lo:hi], v[lo:hi], scale=0.5)
            assert bool(((out[lo:hi].detach() - expected).abs() <= bound).all()), (out[lo:hi] - expected, bound)
    # The literal formula, where it is finite, agrees to rounding (its sigmoid weights carry the
    # logits' errors at most as exp(logsigmoid) does: d/dx log sigmoid(x) = 1 - sigmoid(x) <= 1).
    diff = (frame_sigmoid_attention(q * 3, k * 3, v, offsets) - _dense_reference(q * 3, k * 3, v, offsets)).abs()
    for lo, hi in ((0, 6), (6, 10)):
        assert bool((diff[lo:hi] <= _attention_error_bound(3 * q[lo:hi], 3 * k[lo:hi], v[lo:hi], scale=0.5)).all())


def test_frame_attention_blocked_equals_unblocked():
    g = torch.Generator().manual_seed(3)
    offsets = torch.tensor([0, 37, 37, 38, 100])
    q, k, v = torch.randn(100, 8, generator=g), torch.randn(100, 8, generator=g), torch.randn(100, 5, generator=g)
    ref = _dense_reference(q, k, v, offsets)
    for rows in (1, 7, 1024):
        torch.testing.assert_close(frame_sigmoid_attention(q, k, v, offsets, block_rows=rows), ref, atol=1e-6, rtol=0)
    # Checkpointed blocks give the same gradients as the whole matrix.
    weights = torch.randn(100, 5, generator=g)
    grads = []
    for fn in (lambda *t: _dense_reference(*t, offsets), lambda *t: frame_sigmoid_attention(*t, offsets, 7, True)):
        leaves = [t.clone().requires_grad_(True) for t in (q, k, v)]
        (fn(*leaves) * weights).sum().backward()
        grads.append([t.grad for t in leaves])
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_positional_map_blocked_shapes_and_gradients():
    xyz, _, offsets = _points([30, 0, 1, 21])
    feats = torch.randn(52, 16)
    copies = (xyz.clone(), feats.clone(), offsets.clone())
    pm = PositionalMap(feature_channels=16, d=8, k=4, block_rows=1024).train()
    out = pm(xyz, feats, offsets)
    assert isinstance(out, PositionalMapOutput)
    assert out.features.shape == (52, 16) and out.aux_logits.shape == (52, 2)
    assert torch.allclose(out.features[30], feats[30])  # a one-point frame attends to itself only
    (out.features * torch.randn_like(out.features)).sum().backward(retain_graph=True)
    (out.aux_logits * torch.randn_like(out.aux_logits)).sum().backward()
    _check_grads(pm)
    for a, b in zip((xyz, feats, offsets), copies):
        assert torch.equal(a, b)
    pm.eval()
    with torch.no_grad():
        full = pm(xyz, feats, offsets)
        pm.block_rows = 5
        blocked = pm(xyz, feats, offsets)
    torch.testing.assert_close(blocked.features, full.features, atol=1e-6, rtol=0)
    torch.testing.assert_close(blocked.aux_logits, full.aux_logits, atol=1e-6, rtol=0)


def test_positional_map_frames_never_mix():
    xyz, _, offsets = _points([18, 11])
    feats = torch.randn(29, 16)
    pm = _randomise_bn(PositionalMap(feature_channels=16, d=8, k=4)).eval()
    base = pm(xyz, feats, offsets)
    xyz2, feats2 = xyz.clone(), feats.clone()
    xyz2[:18] += 0.3
    feats2[:18] = torch.randn(18, 16)
    moved = pm(xyz2, feats2, offsets)
    torch.testing.assert_close(moved.features[18:], base.features[18:], atol=1e-6, rtol=0)
    torch.testing.assert_close(moved.aux_logits[18:], base.aux_logits[18:], atol=1e-6, rtol=0)


# --------------------------------------------------------------------------- radar backbone


def _radar(n, seed=5):
    return torch.randn(n, 3, generator=torch.Generator().manual_seed(seed))


def test_radar_block_blocked_equals_unblocked():
    xyz, _, offsets = _points([40, 1, 25])
    m, r = torch.randn(66, 8), _radar(66)
    block = _randomise_bn(RadarAssistedBlock(in_channels=8, radar_channels=3, out_channels=16, k=4, block_rows=1024)).eval()
    with torch.no_grad():
        full = block(m, xyz, r, offsets)
        block.block_rows = 3
        blocked = block(m, xyz, r, offsets)
    assert full.shape == (66, 16)
    torch.testing.assert_close(blocked, full, atol=1e-6, rtol=0)


def test_radar_backbone_shapes_gradients_inputs_unchanged():
    counts = [33, 0, 1, 2, 20]
    xyz, _, offsets = _points(counts)
    n = sum(counts)
    m, r = torch.randn(n, 8), _radar(n)
    copies = (m.clone(), xyz.clone(), r.clone(), offsets.clone())
    net = RadarFeatureBackbone(in_channels=8, radar_channels=3, num_blocks=3, k=4, sample_ratio=0.5).train()
    assert net.widths == (8, 16, 32, 64)
    out = net(m, xyz, r, offsets)
    assert out.shape == (n, 8) and torch.isfinite(out).all()
    (out * torch.randn_like(out)).sum().backward()
    _check_grads(net)
    for a, b in zip((m, xyz, r, offsets), copies):
        assert torch.equal(a, b)
    # Whole batch empty, and a batch of a single point while training.
    assert net(torch.zeros(0, 8), torch.zeros(0, 3), torch.zeros(0, 3), torch.tensor([0, 0])).shape == (0, 8)
    assert net(m[:1], xyz[:1], r[:1], torch.tensor([0, 1])).shape == (1, 8)


def test_radar_backbone_frames_never_mix():
    xyz, _, offsets = _points([24, 17])
    m, r = torch.randn(41, 8), _radar(41)
    net = _randomise_bn(RadarFeatureBackbone(in_channels=8, radar_channels=3, k=4)).eval()
    base = net(m, xyz, r, offsets)
    xyz2, m2, r2 = xyz.clone(), m.clone(), r.clone()
    xyz2[:24] = xyz2[:24].flip(0) + 0.2
    m2[:24], r2[:24] = torch.randn(24, 8), torch.randn(24, 3)
    moved = net(m2, xyz2, r2, offsets)
    torch.testing.assert_close(moved[24:], base[24:], atol=1e-6, rtol=0)


# --------------------------------------------------------------------------- the chain under bf16 autocast


def test_chain_runs_under_bf16_autocast():
    counts = [40, 0, 1, 15]
    xyz, feats, offsets = _points(counts)
    n = sum(counts)
    bev, cyl = _view("bev"), _view("cylinder")
    pm = PositionalMap(feature_channels=12, d=8, k=4)
    net = RadarFeatureBackbone(in_channels=12, radar_channels=2, k=4)
    for train in (True, False):
        for module in (bev, cyl, pm, net):
            module.train(train)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            f_bev, f_cyl = bev(xyz, feats, offsets), cyl(xyz, feats, offsets)
            mapped = pm(xyz, torch.cat([f_cyl.point_features, f_bev.point_features], dim=1), offsets)
            out = net(mapped.features, xyz, feats[:, 3:], offsets)
        assert out.shape == (n, 12)
        for t in (f_bev.point_features, f_cyl.point_features, mapped.features, mapped.aux_logits, out):
            assert torch.isfinite(t.float()).all()
        if train:
            out.float().sum().backward()
            assert all(p.grad is not None for p in net.parameters())
