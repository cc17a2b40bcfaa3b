"""The four baseline details of docs/results.md ("The baseline's details, measured"), each a config field.

* ``model.pfn_norm: slots``: the PFN equals OpenPCDet's on the padded (pillars x max_points) tensor.
* ``model.pfn_z_centre``: the BEV decoration gains ``z - centre_z``.
* ``model.loss_normalize: frame``: the batch loss is the mean of each frame's loss alone.
* ``model.yaw_in_loc``: the sine term moves into L_loc with L_loc's weight.

Float64 references are exact up to the order of sums: tolerances are a few units of 2^-52 times the
number of summed terms (at most a few thousand here), so 1e-9 leaves ample room and still fails on any
modelling difference (those are of order 1e-2 and more).
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from mvfan.config import ModelConfig, load_config
from mvfan.errors import ConfigError
from mvfan.model.anchor_head import HeadOutput
from mvfan.model.assigner import AssignResult
from mvfan.model.build import build_model
from mvfan.model.losses import HeadLossConfig, anchor_head_loss
from mvfan.model.norm import recompute_batchnorm_stats
from mvfan.model.pfn import PillarFeatureNet, decorate_bev, decorated_channels, pillar_centres
from mvfan.ops.pillarize import pillarize
from mvfan.structures import GridSpec

GRID = GridSpec(lower=(0.0, -2.0, -3.0), upper=(4.0, 2.0, 2.0), cell_size=(0.5, 0.5, 5.0))


def _points(seed: int = 0, frames=(60, 45)):
    g = torch.Generator().manual_seed(seed)
    n = sum(frames)
    # Clustered so that some pillars overflow the cap and most have empty slots.
    xyz = torch.rand(n, 3, generator=g, dtype=torch.float64) * torch.tensor([4.0, 4.0, 5.0], dtype=torch.float64)
    xyz = xyz + torch.tensor([0.0, -2.0, -3.0], dtype=torch.float64)
    xyz[:30, :2] = xyz[:30, :2] * 0.1 + torch.tensor([1.1, 0.1], dtype=torch.float64)
    offsets = torch.tensor([0, frames[0], n])
    return xyz, offsets


def _padded_reference(pfn: PillarFeatureNet, decorated: torch.Tensor, pillars, m: int) -> torch.Tensor:
    """OpenPCDet's PFNLayer on the padded tensor: Linear, BatchNorm1d over every slot, ReLU, max over slots."""
    keep = pillars.point_keep
    pid = pillars.point_pillar[keep]
    rows = decorated[keep]
    p = pillars.num_pillars
    padded = decorated.new_zeros(p, m, decorated.shape[1])
    slot = torch.zeros(p, dtype=torch.long)
    for i in range(rows.shape[0]):  # kept points fill their pillar's first slots
        padded[pid[i], slot[pid[i]]] = rows[i]
        slot[pid[i]] += 1
    x = pfn.layer.linear(padded)  # (P, M, C)
    x = pfn.layer.norm(x.reshape(p * m, -1)).reshape(p, m, -1)  # a plain BatchNorm1d over P*M rows
    return F.relu(x).max(dim=1).values  # (P, C)


@pytest.mark.parametrize("training", [True, False])
def test_slot_norm_equals_batchnorm_over_the_padded_pillars(training):
    torch.manual_seed(0)
    m = 4
    xyz, offsets = _points()
    pillars = pillarize(xyz, offsets, GRID, max_points_per_pillar=m)
    counts = torch.bincount(pillars.point_pillar[pillars.point_keep], minlength=pillars.num_pillars)
    assert (counts == m).any() and (counts < m).any() and (~pillars.point_keep).any()
    decorated = decorate_bev(xyz, xyz.clone(), pillars)  # (N, 8)
    ours = PillarFeatureNet(decorated.shape[1], 16, norm="slots", max_points_per_pillar=m).double()
    ref = PillarFeatureNet(decorated.shape[1], 16, norm="points", max_points_per_pillar=m).double()
    with torch.no_grad():
        ours.layer.norm.weight.uniform_(0.5, 1.5)
        ours.layer.norm.bias.uniform_(-0.5, 0.5)
        ours.layer.norm.running_mean.uniform_(-0.2, 0.2)
    ref.load_state_dict(ours.state_dict())
    ours.train(training), ref.train(training)
    out = ours(decorated, pillars)
    expected = _padded_reference(ref, decorated, pillars, m)
    torch.testing.assert_close(out, expected, rtol=1e-9, atol=1e-9)
    for name in ("running_mean", "running_var", "num_batches_tracked"):
        torch.testing.assert_close(getattr(ours.layer.norm, name), getattr(ref.layer.norm, name), rtol=1e-9, atol=1e-12)
    # Gradients too: the empty slots' share of the statistics reaches the weights.
    weights = torch.randn_like(out)
    (g_ours,) = torch.autograd.grad((out * weights).sum(), ours.layer.linear.weight)
    (g_ref,) = torch.autograd.grad((expected * weights).sum(), ref.layer.linear.weight)
    torch.testing.assert_close(g_ours, g_ref, rtol=1e-9, atol=1e-9)
    if training:  # the statistics of the two definitions differ by far more than the tolerance
        points = PillarFeatureNet(decorated.shape[1], 16, norm="points", max_points_per_pillar=m).double()
        points.load_state_dict(ours.state_dict())
        assert (points(decorated, pillars) - out).abs().max() > 1e-2


def test_slot_norm_in_the_precise_bn_recompute():
    """Momentum None (the cumulative average of recompute_batchnorm_stats) is followed as BatchNorm1d does."""
    m = 4
    inputs = []
    for seed in (1, 2):
        xyz, offsets = _points(seed)
        pillars = pillarize(xyz, offsets, GRID, max_points_per_pillar=m)
        inputs.append((decorate_bev(xyz, xyz.clone(), pillars), pillars))
    ours = PillarFeatureNet(8, 16, norm="slots", max_points_per_pillar=m).double()
    ref = PillarFeatureNet(8, 16, norm="points", max_points_per_pillar=m).double()
    ref.load_state_dict(ours.state_dict())
    recompute_batchnorm_stats(ours, inputs, lambda model, batch: model(*batch))
    recompute_batchnorm_stats(ref, inputs, lambda model, batch: _padded_reference(model, batch[0], batch[1], m))
    for name in ("running_mean", "running_var"):
        torch.testing.assert_close(getattr(ours.layer.norm, name), getattr(ref.layer.norm, name), rtol=1e-9, atol=1e-12)


def test_slot_norm_statistics_under_bf16_autocast_count_every_empty_slot():
    """Under bf16 autocast the statistics are float32 sums of the bf16 Linear outputs over all P * M slots.

    The reference is a float32 BatchNorm1d over the padded tensor of those same bf16 outputs: the two
    differ only by float32 summation order (relative 1e-5 is hundreds of float32 ulps of sums of a
    few thousand terms), while a count of empty slots rounded to bf16 would be off by up to 2^-9.
    """
    m = 10
    xyz, offsets = _points(3, frames=(900, 700))
    fine = GridSpec(lower=(0.0, -2.0, -3.0), upper=(4.0, 2.0, 2.0), cell_size=(0.1, 0.1, 5.0))  # most pillars short
    pillars = pillarize(xyz.float(), offsets, fine, max_points_per_pillar=m)
    decorated = decorate_bev(xyz.float(), xyz.float(), pillars)
    ours = PillarFeatureNet(8, 16, norm="slots", max_points_per_pillar=m)
    ours.layer.norm.momentum = 1.0  # running statistics = this batch's
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ours(decorated, pillars)
        rows = ours.layer.linear(decorated[pillars.point_keep]).float()  # (K, 16), bf16-rounded
    empty = pillars.num_pillars * m - rows.shape[0]
    assert empty > 256  # more than bf16 represents exactly beyond 256 with its 8 bits
    padded = torch.cat([rows, rows.new_zeros(empty, rows.shape[1])])
    torch.testing.assert_close(ours.layer.norm.running_mean, padded.mean(0), rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(ours.layer.norm.running_var, padded.var(0, unbiased=True), rtol=1e-5, atol=1e-7)


def test_bev_decoration_with_z_centre():
    xyz, offsets = _points()
    pillars = pillarize(xyz, offsets, GRID, max_points_per_pillar=10)
    feats = torch.randn(xyz.shape[0], 2, dtype=torch.float64)
    plain = decorate_bev(xyz, feats, pillars)
    with_z = decorate_bev(xyz, feats, pillars, z_centre=True)
    assert plain.shape[1] == decorated_channels(2, "bev") == 7
    assert with_z.shape[1] == decorated_channels(2, "bev", z_centre=True) == 8
    assert decorated_channels(2, "cylinder", z_centre=True) == decorated_channels(2, "cylinder")
    torch.testing.assert_close(with_z[:, :7], plain, rtol=0, atol=0)
    centre_z = pillar_centres(pillars, torch.float64)[pillars.point_pillar, 2]
    torch.testing.assert_close(centre_z, torch.full_like(centre_z, -0.5), rtol=0, atol=1e-12)  # one 5 m cell from -3
    torch.testing.assert_close(with_z[:, 7], xyz[:, 2] + 0.5, rtol=0, atol=1e-12)


def _head_case(seed: int = 0, b: int = 3, a: int = 50):
    g = torch.Generator().manual_seed(seed)
    cls_target = torch.randint(-1, 2, (b, a), generator=g)
    cls_target[0, :] = torch.where(cls_target[0] > 0, 0, cls_target[0])  # a frame without positives
    cls_target[1, :5] = 1
    positive = cls_target > 0
    boxes = torch.zeros(b, a, 7)
    boxes[positive] = torch.cat([torch.randn(int(positive.sum()), 3, generator=g),
                                 torch.rand(int(positive.sum()), 3, generator=g) + 1.0,
                                 torch.rand(int(positive.sum()), 1, generator=g) * 6 - 3], dim=1)
    targets = AssignResult(cls_target=cls_target, positive=positive, matched_gt=torch.where(positive, 0, -1), matched_boxes=boxes)
    anchors = torch.cat([torch.randn(a, 3, generator=g), torch.full((a, 3), 1.5), torch.rand(a, 1, generator=g) * 3], dim=1)
    out = HeadOutput(cls_logits=torch.randn(b, a, 1, generator=g, requires_grad=True),
                     box_deltas=torch.randn(b, a, 7, generator=g).mul(0.3).requires_grad_(),
                     dir_logits=torch.randn(b, a, 2, generator=g, requires_grad=True))
    return out, anchors, targets


def _frame(out: HeadOutput, targets: AssignResult, i: int):
    sl = slice(i, i + 1)
    return (HeadOutput(cls_logits=out.cls_logits[sl], box_deltas=out.box_deltas[sl], dir_logits=out.dir_logits[sl]),
            AssignResult(cls_target=targets.cls_target[sl], positive=targets.positive[sl], matched_gt=targets.matched_gt[sl],
                         matched_boxes=targets.matched_boxes[sl]))


@pytest.mark.parametrize("yaw_in_loc", [False, True])
def test_frame_normalisation_is_the_mean_of_the_frames_alone(yaw_in_loc):
    out, anchors, targets = _head_case()
    frame = anchor_head_loss(head_output=out, anchors=anchors, targets=targets,
                             config=HeadLossConfig(loss_normalize="frame", yaw_in_loc=yaw_in_loc))
    batch = anchor_head_loss(head_output=out, anchors=anchors, targets=targets, config=HeadLossConfig(yaw_in_loc=yaw_in_loc))
    alone = [anchor_head_loss(head_output=o, anchors=anchors, targets=t, config=HeadLossConfig(yaw_in_loc=yaw_in_loc))
             for o, t in (_frame(out, targets, i) for i in range(3))]
    # float32 sums of at most 150 terms: relative error well under 1e-5.
    for name in ("total", "cls", "loc", "dir", "dir_cls"):
        mean = sum(getattr(x, name) for x in alone) / 3
        torch.testing.assert_close(getattr(frame, name), mean, rtol=1e-5, atol=1e-7)
    assert abs(float(frame.cls.detach()) - float(batch.cls.detach())) > 1e-3  # frame 0 has no positives: the two differ


def test_yaw_in_loc_moves_the_sine_term_with_the_loc_weight():
    out, anchors, targets = _head_case(1)
    sep = anchor_head_loss(head_output=out, anchors=anchors, targets=targets, config=HeadLossConfig())
    inl = anchor_head_loss(head_output=out, anchors=anchors, targets=targets, config=HeadLossConfig(yaw_in_loc=True))
    torch.testing.assert_close(inl.loc, sep.loc + sep.dir)
    torch.testing.assert_close(inl.dir, sep.dir)
    torch.testing.assert_close(inl.total, sep.cls + 2.0 * (sep.loc + sep.dir) + 0.2 * sep.dir_cls)
    torch.testing.assert_close(sep.total, sep.cls + 2.0 * sep.loc + 0.2 * sep.dir + 0.2 * sep.dir_cls)
    (g_sep,) = torch.autograd.grad(sep.total, out.box_deltas, retain_graph=True)
    (g_inl,) = torch.autograd.grad(inl.total, out.box_deltas)
    pos = targets.positive
    torch.testing.assert_close(g_inl[pos][:, 6], 10.0 * g_sep[pos][:, 6], rtol=1e-5, atol=1e-8)  # 2 against 0.2
    torch.testing.assert_close(g_inl[pos][:, :6], g_sep[pos][:, :6])


def test_loss_config_checks_normalize():
    with pytest.raises(ValueError, match="normalize"):
        HeadLossConfig(loss_normalize="anchor")


def test_config_fields_reach_the_model():
    cfg = load_config("astyx_pointpillars", overrides=["model.pfn_norm=slots", "model.pfn_z_centre=true",
                                                       "model.yaw_in_loc=true", "model.loss_normalize=frame"])
    model = build_model(cfg)
    assert model.bev_view.pfn.norm == "slots" and model.bev_view.pfn_z_centre
    assert model.bev_view.pfn.in_channels == decorated_channels(len(cfg.data.point_features), "bev", z_centre=True)
    assert model.head_loss.yaw_in_loc and model.head_loss.loss_normalize == "frame"
    with pytest.raises(ConfigError, match="pfn_norm"):
        load_config("astyx_pointpillars", overrides=["model.pfn_norm=padded"])
    with pytest.raises(ConfigError, match="loss_normalize"):
        load_config("astyx_pointpillars", overrides=["model.loss_normalize=anchor"])


def test_dataclass_defaults_keep_the_literal_reading():
    """Checkpoints written before these fields existed load with what they were trained with."""
    fields = ModelConfig.__dataclass_fields__
    assert (fields["yaw_in_loc"].default, fields["loss_normalize"].default, fields["pfn_norm"].default,
            fields["pfn_z_centre"].default) == (False, "batch", "points", False)
    assert math.isclose(fields["weight_dir"].default, 0.2)
