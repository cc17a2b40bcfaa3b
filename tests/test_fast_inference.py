"""The optimised inference path equals the reference model within stated tolerances.

Tolerances: fp32 paths agree to 1e-4 relative to the output's scale (only the summation order
changes); bf16 inference agrees with the fp32 reference to 5% of the scale (bf16 keeps 8 bits of
mantissa) and decodes the same boxes from the same head output.
"""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch
from torch import nn

from mvfan.config import load_config
from mvfan.data.collate import collate
from mvfan.datasets.build import build_dataset
from mvfan.engine.fast_inference import InferenceModel, fold_batchnorm, optimize_for_inference
from mvfan.model import build_model
from mvfan.model.multiview import MultiScaleResNet
from mvfan.ops.pillarize import pillarize, scatter_to_canvas
from mvfan.sim import write_dataset
from mvfan.structures import GridSpec

from support.engine_helpers import randomise_bn

SMALL = [
    "data.point_range_m=[0,-12.8,-3,25.6,12.8,2]", "grid.cylinder_range=[0,0,-3,36.2,pi,2]",
    "grid.cylinder_cell=[36.2,pi/320,0.2]", "grid.bev_cell_m=[0.32,0.32,5]", "model.view_channels=16", "model.pfn_channels=16",
    "model.pm_channels=8", "model.knn_k=8", "model.backbone_filters=[16,32,32]", "model.backbone_upsample_filters=[16,16,16]",
    "model.backbone_layer_nums=[1,1,1]",
]


@pytest.fixture(scope="module")
def vod_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("vod")
    write_dataset("vod", root, 6, seed=3, progress=False, val_fraction=0.0)
    return root


def _model_and_batches(name: str, root):
    cfg = load_config(name, SMALL)
    ds = build_dataset(cfg, "train", train=False, root=str(root))
    torch.manual_seed(0)
    model = randomise_bn(build_model(cfg)).eval()
    # Wider head outputs than the focal prior's, so that boxes pass the score threshold.
    torch.nn.init.normal_(model.head.conv_cls.bias, mean=-2.5, std=0.5)
    return model, [collate([ds[i]]) for i in range(3)] + [collate([ds[3], ds[4], ds[5]])]


@pytest.mark.parametrize("conv", [nn.Conv2d(5, 7, 3, stride=2, padding=1, bias=False), nn.Conv2d(5, 7, 1, bias=True),
                                  nn.ConvTranspose2d(5, 7, 2, stride=2, bias=False)])
def test_fold_batchnorm_is_the_conv_then_bn(conv):
    bn = randomise_bn(nn.BatchNorm2d(7, eps=1e-3)).eval()
    x = torch.randn(2, 5, 9, 8)
    torch.testing.assert_close(fold_batchnorm(conv, bn)(x), bn(conv(x)), rtol=1e-5, atol=1e-5)
    with pytest.raises(TypeError):
        fold_batchnorm(nn.Conv2d(4, 4, 3, groups=2), nn.BatchNorm2d(4))


@pytest.mark.parametrize("strides", [(1, 2, 4), (2, 4, 8), (1, 2), (1,)])
def test_cropped_view_resnet_equals_dense_in_eval(strides):
    """Clusters inside the canvas, at its border and spread over it: the crop gives the dense result."""
    torch.manual_seed(1)
    net = randomise_bn(MultiScaleResNet(16, (16,) * len(strides), strides, 8)).eval()
    grid = GridSpec((0.0, 0.0, -1.0), (40.0, 30.0, 1.0), (0.25, 0.25, 2.0))  # 160 x 120 canvas
    xyz = torch.cat([torch.rand(40, 3) * torch.tensor([5.0, 4.0, 1.0]) + torch.tensor([17.0, 11.0, -0.5]),
                     torch.rand(30, 3) * torch.tensor([3.0, 3.0, 1.0]) + torch.tensor([0.0, 26.9, -0.5]),
                     torch.rand(20, 3) * torch.tensor([39.9, 29.9, 1.0]) + torch.tensor([0.0, 0.0, -0.5])])
    offsets = torch.tensor([0, 40, 70, 70, 90])  # frame 2 is empty
    pillars = pillarize(xyz, offsets, grid)
    canvas = scatter_to_canvas(torch.randn(pillars.num_pillars, 16), pillars)
    with torch.no_grad():
        cropped = net.at_pillars(canvas, pillars)
        net.crop_in_eval = False
        dense = net.at_pillars(canvas, pillars)
    torch.testing.assert_close(cropped, dense, rtol=1e-5, atol=1e-5)
    # The first frame's crop is far smaller than the canvas, so the test exercises cropping.
    assert 5 / 0.25 + 2 * net.crop_halo() < 160


def _outputs(net, batch, precision="fp32"):
    from mvfan.engine.precision import autocast

    with torch.no_grad(), autocast(precision, torch.device("cpu")):
        out = net(batch.points)
    return out


@pytest.mark.parametrize("name", ["vod_pointpillars", "vod_mvfan", "vod_pp_fa"])
def test_optimized_fp32_equals_reference(name, vod_root):
    model, batches = _model_and_batches(name, vod_root)
    fast = optimize_for_inference(model, "fp32")
    for batch in batches:
        ref, got = _outputs(model, batch), _outputs(fast, batch)
        for field in ("cls_logits", "box_deltas", "dir_logits"):
            a, b = getattr(ref.head, field), getattr(got.head, field)
            torch.testing.assert_close(b, a, rtol=0, atol=1e-4 * float(a.abs().max()))
        # A threshold in the widest score gap among the top 20-80 anchors: untrained weights give
        # a flat score field, and a threshold inside it would make the box count a coin toss.
        top = torch.sigmoid(ref.head.cls_logits).amax(dim=-1).flatten().topk(81).values  # (81,)
        i = 20 + int(torch.argmax(top[20:80] - top[21:81]))
        decoding = dataclasses.replace(model.decoding, score_threshold=float(top[i] + top[i + 1]) / 2)
        dets_ref, dets = model.decode(ref, batch.frame_ids, decoding), fast.decode(got, batch.frame_ids, decoding)
        assert sum(len(d.scores) for d in dets_ref) > 0
        for d_ref, d in zip(dets_ref, dets):
            assert len(d.scores) == len(d_ref.scores) < decoding.max_detections
            # The same boxes (to 5 cm: sizes decode through exp) and scores; equal scores may come
            # in another order.
            if len(d.scores):
                gap = torch.cdist(d_ref.boxes.tensor, d.boxes.tensor).min(dim=1)
                assert float(gap.values.max()) < 0.05
                torch.testing.assert_close(d.scores[gap.indices], d_ref.scores, rtol=0, atol=1e-4)


def test_optimized_bf16_close_to_fp32_reference(vod_root):
    model, batches = _model_and_batches("vod_mvfan", vod_root)
    fast = optimize_for_inference(model, "bf16")
    for batch in batches:
        ref, got = _outputs(model, batch), _outputs(fast, batch)
        a, b = ref.head.cls_logits, got.head.cls_logits.float()
        torch.testing.assert_close(b, a, rtol=0, atol=0.05 * float(a.abs().max()))
        # The reference under bf16 autocast and the optimised bf16 path agree as closely.
        auto = _outputs(model, batch, "bf16").head.cls_logits.float()
        torch.testing.assert_close(b, auto, rtol=0, atol=0.05 * float(a.abs().max()))


def test_optimize_leaves_the_model_alone_and_refuses_training(vod_root):
    model, batches = _model_and_batches("vod_mvfan", vod_root)
    before = copy.deepcopy(model.state_dict())
    fast = optimize_for_inference(model, "bf16")
    assert isinstance(fast, InferenceModel)
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fast.model.backbone.modules())
    with pytest.raises(RuntimeError, match="cannot train"):
        fast.train()
    with pytest.raises(ValueError, match="precision"):
        optimize_for_inference(model, "fp16")
