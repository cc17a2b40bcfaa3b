"""A fast inference copy of a trained model: folded BatchNorm, channels_last, bf16 weights.

:func:`optimize_for_inference` returns an :class:`InferenceModel` that computes what the model
computes in evaluation, faster:

* every BatchNorm that follows a 2D convolution (the view ResNets, the BEV backbone and its
  transposed convs) is folded into the convolution's weights and bias (an evaluation-mode BN
  is a per-channel affine map, so the fold is exact up to rounding);
* the 2D networks (view ResNets, BEV backbone, anchor head) run in the layout measured fastest for
  the machine (:mod:`mvfan.engine.kernels`; channels_last on every CPU and GPU measured so far) with
  their weights stored that way, so oneDNN / cuDNN need no layout conversions per call;
* with ``precision="bf16"`` the 2D networks' weights are stored in bf16 once, instead of being
  cast by autocast on every forward, and the forward runs under bf16 autocast, except the
  Positional Map and the radar backbone, which run in fp32: on this CPU bf16 autocast made them
  slower at every size measured, from a VoD frame (radar backbone 30 ms in bf16, 11 ms in fp32)
  to 10k points (2.03 s against 1.98 s); see benchmarks/RESULTS.md.

The view ResNets evaluate only the bounding box of each frame's pillars in evaluation mode
(:meth:`mvfan.model.multiview.MultiScaleResNet.pillar_stage_features`), the decoder decodes only
the anchors above the score threshold: both are part of the model itself and exact.

Outputs equal the reference model's within the tolerances that ``tests/test_fast_inference.py``
checks: fp32 to about 1e-4 of the logits' scale (summation order), and bf16 to bf16's resolution.
The copy is for inference only: it refuses ``train()``.
"""

from __future__ import annotations

import copy
import sys
from typing import List, Optional, Sequence, Union

import torch
from torch import nn

from mvfan.engine.kernels import KernelPlan, apply_plan, choose_plan
from mvfan.engine.precision import autocast
from mvfan.model.bev_backbone import BevBackbone
from mvfan.model.detector import MVFAN, ModelOutput
from mvfan.model.multiview import BasicBlock
from mvfan.model.postprocess import Decoding
from mvfan.structures import Detections, PointBatch

__all__ = ["InferenceModel", "fold_batchnorm", "optimize_for_inference"]

PRECISIONS = ("fp32", "bf16")


@torch.no_grad()
def fold_batchnorm(conv: nn.Module, bn: nn.modules.batchnorm._BatchNorm) -> nn.Module:
    """A copy of ``conv`` (Conv2d or ConvTranspose2d) with the evaluation-mode ``bn`` after it folded in.

    ``bn(conv(x)) = conv'(x)`` with ``w' = w * g`` per output channel and
    ``b' = (b - running_mean) * g + beta``, ``g = gamma / sqrt(running_var + eps)``.
    """
    if not isinstance(conv, (nn.Conv2d, nn.ConvTranspose2d)) or conv.groups != 1:
        raise TypeError(f"fold_batchnorm folds into an ungrouped Conv2d or ConvTranspose2d, got {conv}")
    fused = copy.deepcopy(conv)
    gain = bn.weight / torch.sqrt(bn.running_var + bn.eps) if bn.affine else 1.0 / torch.sqrt(bn.running_var + bn.eps)
    shift = bn.bias if bn.affine else torch.zeros_like(bn.running_mean)
    bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
    out_dim = 1 if isinstance(conv, nn.ConvTranspose2d) else 0  # ConvTranspose2d weights are (in, out, kh, kw)
    shape = [1] * conv.weight.dim()
    shape[out_dim] = -1
    fused.weight = nn.Parameter(conv.weight * gain.view(shape))
    fused.bias = nn.Parameter((bias - bn.running_mean) * gain + shift)
    return fused


def _fold_sequential(seq: nn.Sequential) -> None:
    """Fold every (conv, BatchNorm2d) pair of ``seq`` in place; the BN becomes an Identity."""
    names = list(seq._modules)
    for a, b in zip(names, names[1:]):
        conv, bn = seq._modules[a], seq._modules[b]
        if isinstance(conv, (nn.Conv2d, nn.ConvTranspose2d)) and isinstance(bn, nn.BatchNorm2d):
            seq._modules[a] = fold_batchnorm(conv, bn)
            seq._modules[b] = nn.Identity()


def _fold_model(model: MVFAN) -> None:
    for module in model.modules():
        if isinstance(module, BasicBlock):
            module.conv1, module.bn1 = fold_batchnorm(module.conv1, module.bn1), nn.Identity()
            module.conv2, module.bn2 = fold_batchnorm(module.conv2, module.bn2), nn.Identity()
            if isinstance(module.shortcut, nn.Sequential):
                _fold_sequential(module.shortcut)
        elif isinstance(module, BevBackbone):
            for seq in list(module.blocks) + list(module.deblocks):
                _fold_sequential(seq)


def _image_modules(model: MVFAN) -> List[nn.Module]:
    """The 2D networks (their convolutions store bf16 weights in bf16 inference)."""
    mods: List[nn.Module] = [model.backbone, model.head]
    mods += [view.resnet.stages for view in (model.bev_view, model.cyl_view) if view is not None and view.resnet is not None]
    return mods


class InferenceModel(nn.Module):
    """An optimised evaluation-only MVFAN (see the module docstring); call it like the model.

    Attributes:
        model: the optimised copy.
        precision: "fp32" or "bf16"; the forward enters the matching autocast itself.
        kernel_plan: the layout of its 2D networks (:mod:`mvfan.engine.kernels`).
    """

    def __init__(self, model: MVFAN, precision: str, kernel_plan: Optional[KernelPlan] = None) -> None:
        super().__init__()
        self.model = model
        self.precision = precision
        self.kernel_plan = kernel_plan

    @property
    def classes(self) -> Sequence[str]:
        return self.model.classes

    def train(self, mode: bool = True) -> "InferenceModel":
        if mode:
            raise RuntimeError("an InferenceModel has its BatchNorms folded and cannot train; train the original model")
        return super().train(False)

    def forward(self, points: PointBatch) -> ModelOutput:
        device = self.model.feature_mean.device
        with torch.no_grad(), autocast(self.precision, device):
            return self.model(points.to(device))

    @property
    def decoding(self) -> Decoding:
        return self.model.decoding

    def decode(self, output: ModelOutput, frame_ids: Sequence[str], decoding: Optional[Decoding] = None) -> List[Detections]:
        return self.model.decode(output, frame_ids, decoding)


def _log(line: str) -> None:
    print(f"mvfan: {line} (once per machine)", file=sys.stderr)


def optimize_for_inference(model: MVFAN, precision: str = "fp32", *, device: Optional[torch.device] = None,
                           kernels: Union[str, KernelPlan] = "auto", fold_bn: bool = True,
                           point_ops_fp32: bool = True) -> InferenceModel:
    """An optimised evaluation-only copy of ``model`` (the model itself is not changed).

    Args:
        model: a trained MVFAN (any ablation), in either mode.
        precision: "fp32" or "bf16" (fp16 inference: run the reference model under autocast).
        device: where the copy runs (default: the model's device).
        kernels: the layout of the 2D networks: a ``train.kernels`` setting (``auto``: the faster of
            channels_last and the default layout for each part, measured once per machine on the
            forward pass; ``native`` and ``gemm``: channels_last; ``contiguous``) or a
            :class:`KernelPlan` (a training run's: validation keeps the run's layouts). On the CPU
            networks narrower than 16 channels keep the default layout (see mvfan/ops/conv.py).
        fold_bn: fold the BatchNorms of the 2D networks into their convolutions.
        point_ops_fp32: with bf16, run the Positional Map and the radar backbone in fp32 (faster on
            radar-sized point sets, and closer to the fp32 model).
    """
    if precision not in PRECISIONS:
        raise ValueError(f"optimize_for_inference: precision must be one of {PRECISIONS}, got {precision!r}")
    inner = getattr(model, "module", model)
    device = torch.device(device) if device is not None else inner.feature_mean.device
    fast = copy.deepcopy(inner).to(device).eval()
    fast.requires_grad_(False)
    if fold_bn:
        _fold_model(fast)
    if precision == "bf16":
        for module in _image_modules(fast):
            for conv in module.modules():
                if isinstance(conv, (nn.Conv2d, nn.ConvTranspose2d)):
                    conv.to(torch.bfloat16)
    plan = kernels if isinstance(kernels, KernelPlan) else choose_plan(fast, device, precision, kernels, training=False, log=_log)
    apply_plan(fast, plan)
    fast.fp32_point_ops = precision == "bf16" and point_ops_fp32
    return InferenceModel(fast, precision, plan).eval()
