"""The 2D BEV backbone: PointPillars' / SECOND's top-down network (DESIGN.md sec. 5).

Stage i downsamples its input by ``layer_strides[i]`` with a 3x3 conv, then applies
``layer_nums[i]`` 3x3 convs (each conv: BatchNorm eps 1e-3, momentum 0.01, ReLU). Every
stage's output is upsampled by a transposed conv of stride ``upsample_strides[i]`` to
``upsample_filters[i]`` channels at one common resolution and the maps are concatenated
(384 channels at stride 2 by default; 160 x 160 on VoD's 320 x 320 canvas).

Radar maps (DESIGN.md sec. 4): with ``extra_channels = R > 0`` the forward pass takes a BEV
map of R radar channels on the canvas grid; it is max-pooled to each stage's *input*
resolution and concatenated to that stage's input.
"""

from __future__ import annotations

from typing import List, Optional, Sequence, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mvfan.ops.conv import Conv2d, ConvTranspose2d
from mvfan.ops.pillar_conv import PillarCanvas

BN_EPS = 1e-3
BN_MOMENTUM = 0.01


def _conv_bn_relu(in_channels: int, out_channels: int, stride: int) -> List[nn.Module]:
    return [
        Conv2d(in_channels, out_channels, kernel_size=3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(out_channels, eps=BN_EPS, momentum=BN_MOMENTUM),
        nn.ReLU(inplace=True),
    ]


def _match_size(x: Tensor, height: int, width: int) -> Tensor:
    """Crop or zero-pad the bottom / right of ``x`` (B, C, h, w) to (B, C, height, width).

    With a side not divisible by the total stride, strided convs round up (ceil(H / s)), so an
    upsampled deep map can be a few cells larger than stage 1's; F.pad crops with negative pads.
    """
    dh, dw = height - x.shape[-2], width - x.shape[-1]
    if dh == 0 and dw == 0:
        return x
    return F.pad(x, (0, dw, 0, dh))


class BevBackbone(nn.Module):
    """Top-down 2D network over the BEV canvas.

    Args:
        in_channels: channels C of the input canvas.
        layer_nums: number of extra 3x3 convs after the strided conv of each stage.
        layer_strides: stride of each stage's first conv.
        filters: output channels of each stage.
        upsample_strides: integer stride (>= 1) of each stage's transposed conv; the products
            ``prod(layer_strides[:i+1]) / upsample_strides[i]`` must be equal (the output stride).
        upsample_filters: channels of each upsampled map; they are concatenated.
        extra_channels: R, channels of the optional radar map concatenated to every stage input.
    """

    def __init__(
        self,
        *,
        in_channels: int,
        layer_nums: Sequence[int] = (3, 5, 5),
        layer_strides: Sequence[int] = (2, 2, 2),
        filters: Sequence[int] = (64, 128, 256),
        upsample_strides: Sequence[int] = (1, 2, 4),
        upsample_filters: Sequence[int] = (128, 128, 128),
        extra_channels: int = 0,
    ) -> None:
        super().__init__()
        n = len(layer_nums)
        lengths = {len(layer_strides), len(filters), len(upsample_strides), len(upsample_filters)}
        if n == 0 or lengths != {n}:
            raise ValueError(
                "BevBackbone: layer_nums, layer_strides, filters, upsample_strides and upsample_filters "
                f"must have the same non-zero length, got {list(layer_nums)}, {list(layer_strides)}, {list(filters)}, "
                f"{list(upsample_strides)}, {list(upsample_filters)}"
            )
        if in_channels <= 0 or extra_channels < 0:
            raise ValueError(f"BevBackbone: in_channels must be > 0 and extra_channels >= 0, got {in_channels}, {extra_channels}")
        if any(int(s) < 1 for s in list(layer_strides) + list(upsample_strides)):
            raise ValueError(f"BevBackbone: strides must be integers >= 1, got {list(layer_strides)} and {list(upsample_strides)}")
        total, out_strides = 1, []
        for stride, up in zip(layer_strides, upsample_strides):
            total *= int(stride)
            out_strides.append(total / int(up))
        if len(set(out_strides)) != 1 or out_strides[0] != int(out_strides[0]):
            raise ValueError(
                f"BevBackbone: every upsampled map must land on one integer stride, got strides {out_strides} "
                f"from layer_strides {list(layer_strides)} and upsample_strides {list(upsample_strides)}"
            )
        self.in_channels = int(in_channels)
        self.extra_channels = int(extra_channels)
        self._out_stride = int(out_strides[0])
        self._out_channels = int(sum(upsample_filters))
        # Run the convolutions in the channels_last layout (set by optimize_for_inference, which
        # also stores the weights that way; faster with oneDNN and cuDNN).
        self.channels_last = False

        self.blocks = nn.ModuleList()
        self.deblocks = nn.ModuleList()
        stage_in = self.in_channels
        for num_layers, stride, width, up, up_width in zip(layer_nums, layer_strides, filters, upsample_strides, upsample_filters):
            layers = _conv_bn_relu(stage_in + self.extra_channels, width, int(stride))
            for _ in range(int(num_layers)):
                layers += _conv_bn_relu(width, width, 1)
            self.blocks.append(nn.Sequential(*layers))
            self.deblocks.append(
                nn.Sequential(
                    ConvTranspose2d(width, up_width, kernel_size=int(up), stride=int(up), bias=False),
                    nn.BatchNorm2d(up_width, eps=BN_EPS, momentum=BN_MOMENTUM),
                    nn.ReLU(inplace=True),
                )
            )
            stage_in = width

    @property
    def out_channels(self) -> int:
        """Channels of the output map (the sum of ``upsample_filters``)."""
        return self._out_channels

    @property
    def out_stride(self) -> int:
        """Stride of the output map relative to the input canvas."""
        return self._out_stride

    def _check_inputs(self, canvas: Union[Tensor, PillarCanvas], radar_map: Optional[Union[Tensor, PillarCanvas]]) -> None:
        if len(canvas.shape) != 4 or canvas.shape[1] != self.in_channels:
            raise ValueError(f"BevBackbone: canvas must be (B, {self.in_channels}, H, W), got {tuple(canvas.shape)}")
        if self.extra_channels == 0:
            if radar_map is not None:
                raise ValueError("BevBackbone: got a radar map but was built with extra_channels=0")
            return
        expected = (canvas.shape[0], self.extra_channels, canvas.shape[2], canvas.shape[3])
        if radar_map is None or tuple(radar_map.shape) != expected:
            got = None if radar_map is None else tuple(radar_map.shape)
            raise ValueError(f"BevBackbone: built with extra_channels={self.extra_channels}, expects a radar map of shape {expected}, got {got}")
        if isinstance(radar_map, PillarCanvas) != isinstance(canvas, PillarCanvas):
            raise ValueError("BevBackbone: the canvas and the radar map must both be tensors or both pillar canvases")

    def forward(self, canvas: Union[Tensor, PillarCanvas], radar_map: Optional[Union[Tensor, PillarCanvas]] = None,
                concat: bool = True) -> Union[Tensor, List[Tensor]]:
        """Run the network.

        Args:
            canvas: (B, C, H, W) float BEV pseudo-image (rows = x cells, columns = y cells), or a
                :class:`PillarCanvas` of it: the first convolution then runs from the pillars.
            radar_map: (B, R, H, W) float radar map on the same grid (a PillarCanvas of the same
                pillars with a PillarCanvas); required iff ``extra_channels = R > 0``.
            concat: concatenate the stages' upsampled maps (else return them as a list, which the
                anchor head reads without the concatenated copy).

        Returns:
            (B, out_channels, ceil(H / out_stride), ceil(W / out_stride)) feature map in the input's
            dtype (e.g. (B, 384, 160, 160) for a 320 x 320 canvas), or with ``concat=False`` the
            stages' (B, upsample_filters[i], ...) maps.
        """
        self._check_inputs(canvas, radar_map)
        dense_radar = radar_map
        if isinstance(canvas, PillarCanvas):
            # Stage 1 runs at the canvas's resolution, where the pooling is the identity: its input is the
            # two canvases' pillars side by side. The deeper stages pool the (narrow) dense radar map.
            dense_radar = None if radar_map is None or len(self.blocks) == 1 else radar_map.dense()
        elif self.channels_last:
            canvas = canvas.contiguous(memory_format=torch.channels_last)
            dense_radar = None if radar_map is None else radar_map.contiguous(memory_format=torch.channels_last)
        x = canvas
        ups: List[Tensor] = []
        target_hw = None
        for block, deblock in zip(self.blocks, self.deblocks):
            if isinstance(x, PillarCanvas):
                x = x if radar_map is None else x.cat(radar_map)  # (P, C + R) pillars
            elif dense_radar is not None:
                pooled = F.adaptive_max_pool2d(dense_radar, output_size=x.shape[-2:])  # (B, R, H_i, W_i)
                x = torch.cat([x, pooled.to(x.dtype)], dim=1)  # (B, C_i + R, H_i, W_i)
            x = block(x)  # (B, C_i + R, H_i, W_i) -> (B, F_i, H_i / s_i, W_i / s_i)
            up = deblock(x)  # (B, F_i, h, w) -> (B, U_i, h * u_i, w * u_i)
            if target_hw is None:
                target_hw = (up.shape[-2], up.shape[-1])
            ups.append(_match_size(up, *target_hw))  # (B, U_i, H_out, W_out)
        return torch.cat(ups, dim=1) if concat else ups  # (B, sum U_i, H_out, W_out)
