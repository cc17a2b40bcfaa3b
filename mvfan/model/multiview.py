"""Multi-View feature extraction, one view at a time (Sec. 3.2, DESIGN.md sec. 2).

``ViewEncoder`` runs, for the BEV or the cylinder view: pillarize -> decorate -> PFN -> scatter to
a dense pseudo-image -> a small ResNet -> gather back to pillars -> copy to points (Eq.
pillar_to_point_feature). The ResNet has three stages in series, at strides 1, 2 and 4 relative to
the canvas, one BasicBlock each (the strided blocks downsample with a stride-2 3x3 conv and a 1x1
stride-2 shortcut); each stage's output is brought back to the canvas size by a ConvTranspose2d
with kernel = stride (a 1x1 conv for the stride-1 stage; cropped to the canvas for odd sizes), each
followed by BN + ReLU, and the three are summed (no activation after the sum). The upsampling and
the sum are evaluated at the pillars' pixels only (see :class:`MultiScaleResNet`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mvfan.model.pfn import PillarFeatureNet, PointBatchNorm1d, cylinder_coords, decorate_bev, decorate_cylinder, decorated_channels
from mvfan.ops.conv import Conv2d, channels_last_allowed
from mvfan.ops.pillar_conv import PillarCanvas
from mvfan.ops.pillarize import Pillars, pillar_to_points, pillarize
from mvfan.structures import GridSpec

_BN_EPS = 1e-3
_BN_MOMENTUM = 0.01


@dataclass(frozen=True)
class ViewFeatures:
    """What one view hands on.

    Attributes:
        point_features: (N, out_channels) float, every point's copy of its pillar's ResNet feature
            (the PFN feature when the ResNet is off).
        pillar_features: (P, pfn_channels) float, the PFN output, before the ResNet.
        pillars: the pillars of this view.
        canvas: the PFN pseudo-image (pfn_channels; zeros where no pillar), as its pillars' values
            (``canvas.dense()`` gives the (B, pfn_channels, H, W) tensor).
    """

    point_features: Tensor
    pillar_features: Tensor
    pillars: Pillars
    canvas: PillarCanvas


class BasicBlock(nn.Module):
    """ResNet BasicBlock: conv3x3(stride)-BN-ReLU-conv3x3-BN + shortcut, ReLU. (B, C_in, H, W) -> (B, C_out, ceil(H/s), ceil(W/s))."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = Conv2d(in_channels, out_channels, kernel_size=3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels, eps=_BN_EPS, momentum=_BN_MOMENTUM)
        self.conv2 = Conv2d(out_channels, out_channels, kernel_size=3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels, eps=_BN_EPS, momentum=_BN_MOMENTUM)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                Conv2d(in_channels, out_channels, kernel_size=1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels, eps=_BN_EPS, momentum=_BN_MOMENTUM),
            )

    def forward(self, x: Union[Tensor, PillarCanvas]) -> Tensor:
        """(B, C_in, H, W) map or pillar canvas -> (B, C_out, ceil(H/s), ceil(W/s)).

        A :class:`PillarCanvas` (the first block of a view) is convolved from its pillars, and an
        identity shortcut adds their values at their pixels: the same result without the dense canvas.
        """
        # In-place activations on fresh intermediates only (as torchvision's ResNet); x is untouched.
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)  # (B, C_in, H, W) -> (B, C_out, H', W')
        y = self.bn2(self.conv2(y))  # (B, C_out, H', W')
        if isinstance(x, PillarCanvas) and isinstance(self.shortcut, nn.Identity):
            batch, rows, cols, keep = x.pixels()
            _add_at_pixels(y, batch, rows, cols, x.values[keep])  # (B, C_out, H, W) += the canvas
        else:
            y += self.shortcut(x)  # (B, C_out, H', W')
        return F.relu(y, inplace=True)  # (B, C_out, H', W')


def _add_at_pixels(x: Tensor, batch: Tensor, rows: Tensor, cols: Tensor, values: Tensor) -> None:
    """``x[b, :, r, c] += values`` in place, for (B, C, H, W) ``x`` and (P, C) values at distinct pixels."""
    view = x.permute(0, 2, 3, 1) if x.is_contiguous(memory_format=torch.channels_last) else None
    if view is not None:
        view[batch, rows, cols] += values.to(x.dtype)  # (P, C) rows of the (B, H, W, C) view
    else:
        x[batch, :, rows, cols] += values.to(x.dtype)  # advanced indices around a slice: (P, C)


def _gather_pixels(x: Tensor, batch: Tensor, rows: Tensor, cols: Tensor) -> Tensor:
    """(B, C, H, W) map -> (P, C) values at the given pixels, gathered in the map's memory layout.

    The gather's backward writes a zero map of the layout it indexed; in the map's own layout that
    gradient adds to the convolutions' at full speed (across layouts each add was several times
    slower: 120 ms for a 64-channel BEV map of two Astyx frames).
    """
    if x.is_contiguous(memory_format=torch.channels_last):
        return x.permute(0, 2, 3, 1)[batch, rows, cols]  # (B, H, W, C) -> (P, C)
    return x[batch, :, rows, cols]  # (P, C): advanced indices around a slice put P first


class MultiScaleResNet(nn.Module):
    """BasicBlock stages in series; each stage upsampled back to the canvas, BN + ReLU, and summed.

    The upsampling of a stage at stride s is a ConvTranspose2d with kernel = stride = s (a 1x1 conv
    for s = 1), so every output pixel depends on one pixel of the stage's map. The view encoder only
    needs the output at its pillars' pixels, so :meth:`at_pillars` gathers first and applies the
    per-pixel weights there; in evaluation this equals :meth:`dense` followed by a gather. While
    training, the BN of the upsampling paths then takes its statistics over the pillars (the pixels
    that are used) instead of the whole, mostly empty, canvas.

    Args:
        in_channels: canvas channels.
        stage_channels: output width of each stage.
        strides: cumulative stride of each stage relative to the canvas; non-decreasing, each a whole
            multiple of the previous one (default 1, 2, 4).
        out_channels: width of the summed output.
    """

    def __init__(self, in_channels: int, stage_channels: Sequence[int], strides: Sequence[int], out_channels: int) -> None:
        super().__init__()
        stage_channels, strides = tuple(stage_channels), tuple(strides)
        if len(stage_channels) != len(strides) or not strides:
            raise ValueError(f"need one stride per ResNet stage, got strides {strides} and channels {stage_channels}")
        previous, width = 1, in_channels
        self.strides = strides
        self.stage_widths = (in_channels,) + stage_channels
        self.stages = nn.ModuleList()
        self.ups = nn.ModuleList()
        self.up_norms = nn.ModuleList()
        for channels, stride in zip(stage_channels, strides):
            if stride < previous or stride % previous != 0:
                raise ValueError(f"ResNet strides must be non-decreasing, each a multiple of the previous, got {strides}")
            self.stages.append(BasicBlock(width, channels, stride=stride // previous))
            self.ups.append(nn.ConvTranspose2d(channels, out_channels, kernel_size=stride, stride=stride, bias=False))
            self.up_norms.append(PointBatchNorm1d(out_channels, eps=_BN_EPS, momentum=_BN_MOMENTUM))
            previous, width = stride, channels
        self.crop_in_eval = True
        # The stages' layout, set by a kernel plan (mvfan.engine.kernels); None: channels_last where
        # mvfan.ops.conv.channels_last_allowed allows it for the stage widths.
        self.channels_last: Optional[bool] = None

    def uses_channels_last(self, device: torch.device) -> bool:
        """Whether the stages run in channels_last layout on ``device``."""
        if self.channels_last is not None:
            return self.channels_last
        return channels_last_allowed(self.stage_widths, device)

    def stage_maps(self, canvas: Union[Tensor, PillarCanvas]) -> List[Tensor]:
        """(B, C_in, H, W) map or pillar canvas -> the stage outputs, stage s of shape (B, C_s, ceil(H / s), ceil(W / s))."""
        x = canvas
        if isinstance(canvas, Tensor) and self.uses_channels_last(canvas.device):
            x = canvas.contiguous(memory_format=torch.channels_last)
        maps = []
        for stage in self.stages:
            x = stage(x)  # (B, C_s, ceil(H / s), ceil(W / s))
            maps.append(x)
        return maps

    def crop_halo(self) -> int:
        """Canvas pixels around a pixel that the stages' outputs there depend on, rounded up to the largest stride.

        Each 3x3 conv reaches one pixel of its input, i.e. ``stride_in`` canvas pixels; a stage at
        cumulative stride s also maps a pixel to the s x s cell above it (up to s - 1 more).
        """
        reach, previous = 0, 1
        for stride in self.strides:
            reach += previous + stride  # conv1 at the stage's input stride, conv2 at its output stride
            previous = stride
        reach += self.strides[-1]
        step = self.strides[-1]
        return -(-reach // step) * step

    def pillar_stage_features(self, canvas: Union[Tensor, PillarCanvas], pillars: Pillars) -> List[Tensor]:
        """Every stage's map at the pixel above each pillar: a list of (P, C_s).

        In evaluation each frame runs the stages on the bounding box of its pillars only, widened by
        :meth:`crop_halo` and aligned to the largest stride (BatchNorm then uses its running
        statistics, a per-pixel map, so a crop whose halo covers the receptive field gives the
        dense result at the pillars). A radar frame's pillars fill about half of either canvas, so
        this halves the work. While training the BatchNorm statistics span the whole canvas, so
        the stages run dense; ``crop_in_eval = False`` does that in evaluation too.
        """
        rc = pillars.pillar_rc  # (P, 2)
        if self.training or not self.crop_in_eval:
            maps = self.stage_maps(canvas)
            return [_gather_pixels(x, pillars.pillar_batch, rc[:, 0] // s, rc[:, 1] // s) for x, s in zip(maps, self.strides)]
        height, width = canvas.shape[-2:]
        step, halo = self.strides[-1], self.crop_halo()
        counts = torch.bincount(pillars.pillar_batch, minlength=canvas.shape[0]).tolist()
        feats: List[List[Tensor]] = [[] for _ in self.strides]
        start = 0
        for b, n in enumerate(counts):
            if n == 0:
                continue
            mine = rc[start : start + n]  # (n, 2) the pillars of frame b (pillars are sorted by frame)
            start += n
            lo, hi = mine.min(dim=0).values.tolist(), mine.max(dim=0).values.tolist()
            r0, c0 = max(0, (lo[0] - halo) // step * step), max(0, (lo[1] - halo) // step * step)
            r1, c1 = min(height, hi[0] + 1 + halo), min(width, hi[1] + 1 + halo)
            crop = canvas.crop(b, r0, r1, c0, c1) if isinstance(canvas, PillarCanvas) else canvas[b : b + 1, :, r0:r1, c0:c1]
            maps = self.stage_maps(crop)  # r0, c0 are multiples of every stride
            for out, x, s in zip(feats, maps, self.strides):
                out.append(x[0, :, (mine[:, 0] - r0) // s, (mine[:, 1] - c0) // s].transpose(0, 1))  # (n, C_s)
        if start == 0:
            source = canvas.values if isinstance(canvas, PillarCanvas) else canvas
            return [source.new_zeros((0, w)) for w in self.stage_widths[1:]]
        return [torch.cat(f, dim=0) for f in feats]

    def at_pillars(self, canvas: Union[Tensor, PillarCanvas], pillars: Pillars) -> Tensor:
        """(B, C_in, H, W) canvas (or its pillars) -> (P, out_channels) summed multi-scale features at the pillars' pixels."""
        if tuple(canvas.shape[-2:]) != tuple(pillars.canvas_hw) or canvas.shape[0] != pillars.batch_size:
            raise ValueError(f"canvas {tuple(canvas.shape)} does not match the pillars' ({pillars.batch_size}, C, {pillars.canvas_hw})")
        rc = pillars.pillar_rc  # (P, 2) canvas row, column
        out = None
        for feat, up, norm, s in zip(self.pillar_stage_features(canvas, pillars), self.ups, self.up_norms, self.strides):
            # feat: (P, C_s) the stage pixel above each pillar
            weight = up.weight.flatten(2).to(feat.dtype)  # (C_s, out, s * s)
            sub = ((rc[:, 0] % s) * s + rc[:, 1] % s)  # (P,) position inside the s x s output patch
            every = (feat @ weight.flatten(1)).view(-1, weight.shape[1], s * s)  # (P, out, s * s)
            y = every.gather(2, sub.view(-1, 1, 1).expand(-1, weight.shape[1], 1)).squeeze(2)  # (P, out)
            y = F.relu(norm(y))  # (P, out)
            out = y if out is None else out + y
        return out

    def dense(self, canvas: Tensor) -> Tensor:
        """(B, C_in, H, W) -> (B, out_channels, H, W), the whole multi-scale map (odd sizes cropped exactly)."""
        h, w = canvas.shape[-2:]
        out = None
        for x, up, norm in zip(self.stage_maps(canvas), self.ups, self.up_norms):
            y = up(x)[..., :h, :w]  # (B, out, >= H, >= W) -> (B, out, H, W)
            y = F.relu(F.batch_norm(y, norm.running_mean, norm.running_var, norm.weight, norm.bias, self.training, norm.momentum, norm.eps))
            out = y if out is None else out + y
        return out


class ViewEncoder(nn.Module):
    """Point features of one view (BEV or cylinder), Sec. 3.2.

    Args:
        grid: the view's grid. BEV: axes (x, y, z), shape (nx, ny, 1). Cylinder: axes (rho, phi, z),
            shape (1, nphi, nz).
        view: "bev" or "cylinder".
        num_point_features: C, the raw feature columns handed to ``forward``.
        pfn_channels: PFN output width (the canvas channels).
        resnet_strides: cumulative stride of each ResNet stage.
        resnet_channels: width of each ResNet stage.
        out_channels: width of the point features (the summed ResNet output).
        max_points_per_pillar: PFN cap per pillar; points beyond it still get their pillar's feature.
        use_resnet: False skips the pseudo-image ResNet; the point features are then the PFN pillar
            features, so ``out_channels`` must equal ``pfn_channels``.
        pfn_norm: the PFN's BatchNorm over ``"points"`` or padded ``"slots"`` (:class:`PillarFeatureNet`).
        pfn_z_centre: BEV view: decorate with ``z - centre_z`` too (:func:`decorate_bev`).
    """

    def __init__(
        self,
        grid: GridSpec,
        view: str,
        num_point_features: int,
        pfn_channels: int = 64,
        resnet_strides: Sequence[int] = (1, 2, 4),
        resnet_channels: Sequence[int] = (64, 64, 64),
        out_channels: int = 64,
        max_points_per_pillar: int = 10,
        use_resnet: bool = True,
        pfn_norm: str = "points",
        pfn_z_centre: bool = False,
    ) -> None:
        super().__init__()
        if view not in ("bev", "cylinder"):
            raise ValueError(f"view must be 'bev' or 'cylinder', got {view!r}")
        if not use_resnet and out_channels != pfn_channels:
            raise ValueError(f"without the ResNet out_channels ({out_channels}) must equal pfn_channels ({pfn_channels})")
        if max_points_per_pillar < 1:
            raise ValueError(f"max_points_per_pillar must be >= 1, got {max_points_per_pillar}")
        self.grid = grid
        self.view = view
        self.num_point_features = num_point_features
        self.out_channels = out_channels
        self.max_points_per_pillar = max_points_per_pillar
        self.pfn_z_centre = bool(pfn_z_centre) and view == "bev"
        self.pfn = PillarFeatureNet(decorated_channels(num_point_features, view, self.pfn_z_centre), pfn_channels,
                                    norm=pfn_norm, max_points_per_pillar=max_points_per_pillar)
        self.resnet = MultiScaleResNet(pfn_channels, resnet_channels, resnet_strides, out_channels) if use_resnet else None
        self.dense_canvas = False  # see MVFAN.dense_canvas

    @torch.no_grad()
    def pillarize(self, xyz: Tensor, offsets: Tensor, coords: Optional[Tensor] = None) -> Pillars:
        """The pillars of this view for (N, 3) positions (x, y, z) in frames ``offsets`` (``coords``:
        the view's coordinates of the points if already computed, see :meth:`coordinates`)."""
        coords = self.coordinates(xyz) if coords is None else coords  # (N, 3)
        return pillarize(coords, offsets, self.grid, max_points_per_pillar=self.max_points_per_pillar)

    def coordinates(self, xyz: Tensor) -> Tensor:
        """(N, 3) coordinates of the points on this view's grid: xyz itself (BEV) or (rho, phi, z)."""
        return xyz if self.view == "bev" else cylinder_coords(xyz)

    def forward(self, xyz: Tensor, features: Tensor, offsets: Tensor, canvas_channels_last: Optional[bool] = None,
                pillars: Optional[Pillars] = None, coords: Optional[Tensor] = None) -> ViewFeatures:
        """Encode the packed points of B frames.

        Args:
            xyz: (N, 3) float positions (x, y, z), radar frame, metres.
            features: (N, C) float raw point features, C = ``num_point_features``.
            offsets: (B+1,) int64 frame offsets (empty frames allowed); not used when ``pillars`` is given.
            canvas_channels_last: lay the canvas out channels_last (default: as the ResNet runs;
                without a ResNet the caller says, for the network that reads the canvas).
            pillars: :meth:`pillarize` of the points computed beforehand, or None to compute it here.
            coords: :meth:`coordinates` of the points computed beforehand (the cylinder view's
                rho, phi, z; an exported graph takes them as an input), or None.

        Returns:
            :class:`ViewFeatures`; ``point_features`` is (N, out_channels).
        """
        if xyz.dim() != 2 or xyz.shape[1] != 3:
            raise ValueError(f"xyz must be (N, 3), got {tuple(xyz.shape)}")
        if features.shape != (xyz.shape[0], self.num_point_features):
            raise ValueError(f"features must be ({xyz.shape[0]}, {self.num_point_features}), got {tuple(features.shape)}")
        if self.view == "cylinder" and coords is None:
            coords = cylinder_coords(xyz)  # (N, 3)
        if pillars is None:
            pillars = self.pillarize(xyz, offsets, coords)
        if self.view == "bev":
            decorated = decorate_bev(xyz, features, pillars, z_centre=self.pfn_z_centre)  # (N, C + 5 or 6)
        else:
            cyl = coords  # (N, 3)
            decorated = decorate_cylinder(xyz, cyl, features, pillars)  # (N, C + 8)
        pillar_features = self.pfn(decorated, pillars)  # (N, C') -> (P, pfn)
        channels_last = self.resnet.uses_channels_last(xyz.device) if self.resnet is not None else bool(canvas_channels_last)
        canvas = PillarCanvas(pillar_features, pillars, channels_last)  # (B, pfn, H, W), kept as its (P, pfn) pillars
        if self.resnet is None:
            pillar_out = pillar_features  # (P, pfn)
        else:
            # dense_canvas (mvfan.deploy): the ResNet's first convolution runs on the dense canvas.
            pillar_out = self.resnet.at_pillars(canvas.dense() if self.dense_canvas else canvas, pillars)  # (B, pfn, H, W) -> (P, out)
        point_features = pillar_to_points(pillar_out, pillars)  # (P, out) -> (N, out)
        return ViewFeatures(point_features=point_features, pillar_features=pillar_features, pillars=pillars, canvas=canvas)
