"""The attention options of issue 24: cosine logits with a bounded temperature, the Positional Map's residual."""

from __future__ import annotations

import math

import pytest
import torch

from mvfan.config import load_config
from mvfan.model import build_model
from mvfan.model.attention import TAU_MAX, TAU_MIN, AttentionLogits
from mvfan.model.positional_map import PositionalMap, frame_sigmoid_attention
from mvfan.model.radar_backbone import RadarAssistedBlock


def _reference(query, key, value, offsets, scale):
    """float64 per-frame rownorm(sigmoid(scale q k^T)) @ v, the N x N matrix whole."""
    out = torch.zeros(query.shape[0], value.shape[1], dtype=torch.float64)
    b = offsets.tolist()
    for lo, hi in zip(b[:-1], b[1:]):
        w = torch.sigmoid(scale * query[lo:hi].double() @ key[lo:hi].double().T)
        out[lo:hi] = (w / w.sum(dim=1, keepdim=True)) @ value[lo:hi].double()
    return out


def test_cosine_logits_are_bounded_by_the_temperature_and_train_it():
    torch.manual_seed(0)
    logits = AttentionLogits(16, "cosine")
    q, k = torch.randn(40, 16) * 1e4, torch.randn(40, 16) * 1e4  # the magnitudes of a saturated trained model
    offsets = torch.tensor([0, 25, 40])
    qn, kn, scale = logits(q, k, offsets)
    x = scale * qn @ kn.T
    # |cos| <= 1 (a float32 unit vector's norm is 1 within a few ulps), so |x| <= tau.
    assert float(x.detach().abs().max()) <= float(scale.detach()) * (1 + 1e-5)
    # The temperature is clamped to its bounds whatever the parameter holds, and takes a gradient inside them.
    with torch.no_grad():
        logits.log_temperature.fill_(10.0)
    assert float(logits.temperature().detach()) == pytest.approx(TAU_MAX)
    with torch.no_grad():
        logits.log_temperature.fill_(-10.0)
    assert float(logits.temperature().detach()) == pytest.approx(TAU_MIN)
    with torch.no_grad():
        logits.log_temperature.fill_(math.log(2.0))
    v = torch.randn(40, 3)
    out = frame_sigmoid_attention(*logits(q, k, offsets)[:2], v, offsets, block_rows=7, scale=logits.temperature())
    out.square().sum().backward()
    assert logits.log_temperature.grad is not None and float(logits.log_temperature.grad.abs()) > 0
    # Equal to the float64 reference of the same map (float32 products of unit vectors: error ~1e-6).
    ref = _reference(torch.nn.functional.normalize(q.double(), dim=1), torch.nn.functional.normalize(k.double(), dim=1), v, offsets, 2.0)
    assert torch.allclose(out.detach().double(), ref, atol=1e-5, rtol=1e-5)


def test_dot_logits_keep_the_papers_scale_and_no_parameters():
    logits = AttentionLogits(64, "dot")
    q, k = torch.randn(5, 64), torch.randn(5, 64)
    qq, kk, scale = logits(q, k, torch.tensor([0, 5]))
    assert qq is q and kk is k and scale == 1 / 8 and not list(logits.parameters())
    with pytest.raises(ValueError, match="attention logits"):
        AttentionLogits(4, "softmax")


def test_residual_positional_map_starts_as_the_identity_and_follows_its_gamma():
    torch.manual_seed(0)
    pm = PositionalMap(feature_channels=6, d=8, k=4, residual=True).eval()
    xyz, feats = torch.randn(30, 3), torch.randn(30, 6)
    offsets = torch.tensor([0, 12, 30])
    out = pm(xyz, feats, offsets)
    assert torch.equal(out.features, feats)  # gamma = 0: F + 0 * (w @ F) is F exactly
    literal = PositionalMap(feature_channels=6, d=8, k=4).eval()
    literal.load_state_dict({k: v for k, v in pm.state_dict().items() if k != "gamma"})
    mixed = literal(xyz, feats, offsets)
    with torch.no_grad():
        pm.gamma.fill_(0.5)
    out = pm(xyz, feats, offsets)
    # Same weights: the residual form is F + gamma * (the literal map's output), and aux logits are unchanged.
    assert torch.allclose(out.features, feats + 0.5 * mixed.features, atol=1e-6)
    assert torch.equal(out.aux_logits, mixed.aux_logits)
    # The gain learns from a loss on the features (its gradient at 0 is <dL/dM, w @ F>).
    with torch.no_grad():
        pm.gamma.zero_()
    pm.train()
    pm(xyz, feats, offsets).features.sum().backward()
    assert pm.gamma.grad is not None and float(pm.gamma.grad.abs()) > 0


def test_radar_block_with_cosine_logits_matches_its_reference():
    torch.manual_seed(1)
    block = RadarAssistedBlock(8, 2, 16, k=4, logits="cosine").eval()
    feats, xyz, radar = torch.randn(20, 8), torch.randn(20, 3), torch.randn(20, 2)
    offsets = torch.tensor([0, 9, 20])
    out = block(feats, xyz, radar, offsets)
    from mvfan.model.positional_map import local_geometry

    with torch.no_grad():
        value = block.theta(torch.cat([radar, local_geometry(xyz, offsets, 4)], dim=1))
        q, k = block.phi(feats), block.psi(feats)
        mixed = _reference(torch.nn.functional.normalize(q, dim=1), torch.nn.functional.normalize(k, dim=1), value, offsets,
                           float(block.logits.temperature()))
        expected = torch.relu(block.norm(mixed.float() + q))
    assert torch.allclose(out, expected, atol=1e-5)


def test_default_configs_build_the_literal_model_whose_weights_checkpoints_hold():
    """Built-in configs keep the literal reading: no new parameters, so every earlier checkpoint loads as it was."""
    model = build_model(load_config("astyx_mvfan"))
    names = set(model.state_dict())
    assert not any("log_temperature" in n or n.endswith("gamma") for n in names)
    options = build_model(load_config("astyx_mvfan", ["model.attention_logits=cosine", "model.pm_residual=true"]))
    extra = set(options.state_dict()) - names
    assert extra == {"pos_map.gamma", "pos_map.logits.log_temperature",
                     *(f"radar_backbone.blocks.{i}.logits.log_temperature" for i in range(3))}
