"""MVFAN and its ablations (PointPillars, PP + MV, PP + FA, ...) wired from typed stages.

One architecture in plain Python; the three switches of DESIGN.md sec. 6 pick the path:

    points --crop/normalise--> BEV view: pillarize -> PFN -> (ResNet if MV) -> F_bev
                               cylinder view (MV): pillarize -> PFN -> ResNet -> F_cyl
    M_0 = PositionalMap(F_cyl, F_bev) (PM) | concat(F_cyl, F_bev) (MV) | BEV PFN at points (FA only)
    X   = RadarFeatureBackbone(M_0, P, R) (FA) | M_0
    canvas = scatter-max of X onto the BEV pillars (MV or FA) | the BEV PFN pseudo-image (PP)
    BevBackbone(canvas, radar maps if FA) -> AnchorHead -> HeadOutput

``forward`` returns a :class:`ModelOutput` in training and evaluation alike; :meth:`MVFAN.loss`
and :meth:`MVFAN.decode` are separate calls. Nothing is stored on ``self`` between them.
"""

from __future__ import annotations

from dataclasses import dataclass
import contextlib
import dataclasses
from typing import Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn

from mvfan.config.schema import DataConfig, ModelConfig
from mvfan.model.anchor_head import AnchorHead, HeadOutput
from mvfan.model.anchors import AnchorGenerator
from mvfan.model.assigner import assign_batch
from mvfan.model.bev_backbone import BevBackbone
from mvfan.model.losses import HeadLossConfig, anchor_head_loss, sigmoid_focal_loss
from mvfan.model.multiview import ViewEncoder
from mvfan.model.positional_map import PositionalMap
from mvfan.model.postprocess import Decoding, decode_detections
from mvfan.model.radar_backbone import RadarFeatureBackbone, RadarLevels
from mvfan.ops.common import autocast_dtype
from mvfan.ops.pillar_conv import PillarCanvas
from mvfan.ops.knn import knn
from mvfan.ops.pillarize import Pillars, pillar_to_points
from mvfan.ops.scatter import scatter_max
from mvfan.structures import Batch, Detections, GridSpec, PointBatch


@dataclass(frozen=True)
class ModelOutput:
    """What :meth:`MVFAN.forward` returns.

    Attributes:
        head: the anchor head's outputs, (B, A, ...).
        anchors: (A, 7) anchors of the head map, radar frame.
        anchor_classes: (A,) int64 class of each anchor.
        aux_logits: (N, 2) Positional Map logits (background, foreground) of the points the
            model kept, or None without the Positional Map.
        points_xyz: (N, 3) positions of the kept (in-range) points.
        point_offsets: (B+1,) frame offsets of the kept points (None from a one-frame plan).
        anchor_layout: (rows, columns, anchors per cell) of the head map's anchor grid.
    """

    head: HeadOutput
    anchors: Tensor
    anchor_classes: Tensor
    aux_logits: Optional[Tensor]
    points_xyz: Tensor
    point_offsets: Optional[Tensor]
    anchor_layout: Optional[Tuple[int, int, int]] = None


@dataclass(frozen=True)
class PointPlan:
    """What a forward computes from the kept points' positions alone: indices and interpolation
    weights, no learned weights (:meth:`MVFAN.plan`). The network proper
    (:meth:`MVFAN.forward_planned`) reads them; an exported graph takes them as inputs (mvfan.deploy).

    Attributes:
        bev: the BEV pillars.
        cylinder: the cylinder pillars (multi-view), else None.
        cylinder_coords: (N, 3) the points' cylinder coordinates (rho, phi, z) (multi-view), else None.
        neighbours: the kNN ``(idx, valid)`` of the points (Positional Map, the radar backbone's
            first level), else None.
        radar: the radar backbone's levels (radar-assisted), else None.
        one_frame: the batch is one frame and the network runs without frame offsets (an exported
            graph's form: every per-frame loop becomes one block).
    """

    bev: Pillars
    cylinder: Optional[Pillars] = None
    cylinder_coords: Optional[Tensor] = None
    neighbours: Optional[Tuple[Tensor, Tensor]] = None
    radar: Optional[RadarLevels] = None
    one_frame: bool = False


@dataclass(frozen=True)
class LossOutput:
    """Scalar float32 losses; ``total`` is the weighted sum that is back-propagated."""

    total: Tensor
    cls: Tensor
    loc: Tensor
    dir: Tensor
    dir_cls: Tensor
    ax: Tensor

    def as_dict(self) -> Dict[str, float]:
        return {k: float(getattr(self, k).detach()) for k in ("total", "cls", "loc", "dir", "dir_cls", "ax")}


class MVFAN(nn.Module):
    """The detector, from the typed sections of a config (:func:`mvfan.model.build_model` passes them).

    Every setting of the network keeps the name of its ``ModelConfig`` field (mvfan/config/schema.py
    documents them): the loss weights become :class:`HeadLossConfig`, the decoding options
    :class:`Decoding` and the 2D backbone's ``backbone_*`` fields the keywords of :class:`BevBackbone`,
    each under the same name (less the ``backbone_`` prefix).

    Args:
        model: the ``model`` section: the ablation switches, widths, anchors, losses, decoding.
        data: the ``data`` section: the point columns the model reads (x, y, z first), the radar-assisted
            features, the detection classes and the feature normalisation.
        bev_grid, cylinder_grid: the two pillar grids (``Config.bev_grid``, ``Config.cylinder_grid``);
            points outside the BEV grid are dropped.
    """

    def __init__(self, model: ModelConfig, data: DataConfig, *, bev_grid: GridSpec, cylinder_grid: GridSpec) -> None:
        super().__init__()
        m = model
        if m.positional_map and not m.multi_view:
            raise ValueError("positional_map needs multi_view")
        self.point_features = tuple(data.point_features)
        self.classes = tuple(data.classes)
        self.bev_grid, self.cylinder_grid = bev_grid, cylinder_grid
        self.multi_view, self.positional_map, self.radar_assisted = m.multi_view, m.positional_map, m.radar_assisted
        self.radar_columns = [self.point_features.index(n) for n in data.radar_features]
        feature_norm = dict(data.feature_norm)
        mean = [feature_norm.get(n, (0.0, 1.0))[0] for n in self.point_features]
        std = [feature_norm.get(n, (0.0, 1.0))[1] for n in self.point_features]
        self.register_buffer("feature_mean", torch.tensor(mean), persistent=False)
        self.register_buffer("feature_std", torch.tensor(std), persistent=False)
        c = len(self.point_features)
        view = dict(pfn_channels=m.pfn_channels, resnet_strides=tuple(m.view_strides),
                    resnet_channels=(m.view_channels,) * len(m.view_strides), max_points_per_pillar=m.max_points_per_pillar,
                    pfn_norm=m.pfn_norm, pfn_z_centre=m.pfn_z_centre)
        self.bev_view = ViewEncoder(bev_grid, "bev", c, out_channels=m.view_channels if m.multi_view else m.pfn_channels,
                                    use_resnet=m.multi_view, **view)
        self.cyl_view = ViewEncoder(cylinder_grid, "cylinder", c, out_channels=m.view_channels, **view) if m.multi_view else None
        d0 = 2 * m.view_channels if m.multi_view else m.pfn_channels
        self.pos_map = (PositionalMap(feature_channels=d0, d=m.pm_channels, k=m.knn_k, logits=m.attention_logits,
                                      residual=m.pm_residual)
                        if m.positional_map else None)
        self.radar_backbone = (
            RadarFeatureBackbone(d0, len(self.radar_columns), num_blocks=m.fa_blocks, k=m.knn_k, sample_ratio=m.fa_sample_ratio,
                                 logits=m.attention_logits)
            if m.radar_assisted else None
        )
        canvas_channels = d0 if (m.multi_view or m.radar_assisted) else m.pfn_channels
        self.backbone = BevBackbone(in_channels=canvas_channels, extra_channels=len(self.radar_columns) if m.radar_assisted else 0,
                                    **_fields_of(m, ("layer_nums", "layer_strides", "filters", "upsample_strides", "upsample_filters"),
                                                 prefix="backbone_"))
        self.anchor_generator = AnchorGenerator(grid=bev_grid, feature_stride=self.backbone.out_stride, sizes=m.anchor_sizes_m,
                                                z_centres=m.anchor_z_m, rotations=tuple(m.anchor_rotations))
        self.head = AnchorHead(in_channels=self.backbone.out_channels, num_classes=len(self.classes),
                               num_anchors_per_location=self.anchor_generator.num_anchors_per_location)
        self.matched_iou, self.unmatched_iou = tuple(m.matched_iou), tuple(m.unmatched_iou)
        self.head_loss = HeadLossConfig(**_fields_of(m, _CONFIG_LOSS_FIELDS))
        self.weight_ax = m.weight_ax
        self.decoding = Decoding(**_fields_of(m, [f.name for f in dataclasses.fields(Decoding)]))
        # Run the Positional Map and the radar backbone in fp32 under autocast (set by
        # optimize_for_inference; training keeps autocast everywhere).
        self.fp32_point_ops = False
        # Hand the 2D networks dense canvases instead of pillar canvases (set by mvfan.deploy: a graph
        # runs the first convolutions densely; the sparse form indexes by data-dependent counts).
        self.dense_canvas = False
        self._anchor_cache: Dict[Tuple[Tuple[int, int], str], Tuple[Tensor, Tensor]] = {}

    # ------------------------------------------------------------------ forward

    def _kept_points(self, points: PointBatch) -> PointBatch:
        """The points inside the BEV grid (half-open), with the model's columns."""
        if tuple(points.feature_names) != self.point_features:
            missing = [n for n in self.point_features if n not in points.feature_names]
            if missing:
                raise ValueError(f"the model reads point columns {list(self.point_features)}; the batch lacks {missing}")
            points = PointBatch(points.columns(self.point_features), points.offsets, self.point_features)
        _, inside = self.bev_grid.cell_index(points.xyz)  # (N,)
        return points if bool(inside.all()) else points.select(inside)

    def forward(self, points: PointBatch) -> ModelOutput:
        """Run the network on a packed point batch (inputs are not modified)."""
        kept = self._kept_points(points)
        return self.forward_planned(kept.points, kept.offsets, self.plan(kept))

    @torch.no_grad()
    def plan(self, kept: PointBatch, one_frame: bool = False) -> PointPlan:
        """The :class:`PointPlan` of points inside the BEV grid (:meth:`forward` crops them first).

        ``one_frame``: plan for :meth:`forward_planned` without frame offsets (a one-frame batch).
        """
        xyz, offsets = kept.xyz, kept.offsets  # (N, 3), (B+1,)
        if one_frame and offsets.numel() != 2:
            raise ValueError(f"a one-frame plan needs a batch of one frame, got {offsets.numel() - 1}")
        neighbours = None
        ks = {m.k for m in ([self.pos_map.encoding] if self.pos_map is not None else [])}
        ks |= {self.radar_backbone.blocks[0].k} if self.radar_backbone is not None else set()
        if len(ks) == 1:  # one search serves the Positional Map and the radar backbone's first level
            neighbours = knn(xyz, offsets, ks.pop())
        elif ks:
            raise ValueError(f"the Positional Map and the radar backbone must search the same k neighbours, got {sorted(ks)}")
        cyl = self.cyl_view.coordinates(xyz) if self.cyl_view is not None else None  # (N, 3)
        return PointPlan(
            bev=self.bev_view.pillarize(xyz, offsets),
            cylinder=self.cyl_view.pillarize(xyz, offsets, cyl) if self.cyl_view is not None else None,
            cylinder_coords=cyl,
            neighbours=neighbours,
            radar=self.radar_backbone.plan(xyz, offsets, neighbours) if self.radar_backbone is not None else None,
            one_frame=one_frame,
        )

    def forward_planned(self, points: Tensor, offsets: Optional[Tensor], plan: PointPlan) -> ModelOutput:
        """The network on points inside the BEV grid and their :meth:`plan`.

        Args:
            points: (N, C) float points inside the BEV grid, the model's columns (x, y, z first).
            offsets: (B+1,) int64 frame offsets; None with a one-frame plan.
            plan: :meth:`plan` of the points.
        """
        if offsets is None and not plan.one_frame:
            raise ValueError("forward_planned: offsets are needed unless the plan is a one-frame plan")
        xyz = points[:, :3]  # (N, 3)
        frame_offsets = None if plan.one_frame else offsets  # what the per-frame attention reads
        features = (points - self.feature_mean) / self.feature_std  # (N, C)
        radar = features[:, self.radar_columns]  # (N, |R|)
        # Without the multi-view ResNet the BEV canvas goes to the backbone as it is: in its layout.
        bev = self.bev_view(xyz, features, offsets, canvas_channels_last=self.backbone.channels_last, pillars=plan.bev)
        aux_logits = None
        if self.multi_view:
            cyl = self.cyl_view(xyz, features, offsets, pillars=plan.cylinder, coords=plan.cylinder_coords)
            m0 = torch.cat([cyl.point_features, bev.point_features], dim=1)  # (N, 128)
            if self.pos_map is not None:
                with self._point_precision(xyz.device):
                    pm = self.pos_map(xyz, m0.float() if self.fp32_point_ops else m0, frame_offsets, plan.neighbours)
                m0, aux_logits = pm.features, pm.aux_logits  # (N, 128), (N, 2)
        else:
            m0 = pillar_to_points(bev.pillar_features, bev.pillars)  # (N, 64)
        if self.radar_backbone is not None:
            with self._point_precision(xyz.device):
                x = self.radar_backbone(m0.float() if self.fp32_point_ops else m0, xyz, radar, frame_offsets, plan.radar)  # (N, d0)
        else:
            x = m0  # (N, d0)
        low = autocast_dtype(xyz.device)
        if self.fp32_point_ops and low is not None:
            # The backbone's first conv casts its input to the autocast dtype anyway; casting before
            # the scatter gives the same canvas at half the memory (the max commutes with rounding).
            x = x.to(low)
        if self.multi_view or self.radar_assisted:
            pillar_x = scatter_max(x, bev.pillars.point_pillar, bev.pillars.num_pillars)  # (P, d0)
            canvas = PillarCanvas(pillar_x, bev.pillars, self.backbone.channels_last)  # (B, d0, nx, ny) as its pillars
        else:
            canvas = bev.canvas  # (B, 64, nx, ny)
        radar_map = None
        if self.radar_assisted:
            pillar_r = scatter_max(radar, bev.pillars.point_pillar, bev.pillars.num_pillars)  # (P, |R|)
            radar_map = PillarCanvas(pillar_r, bev.pillars, self.backbone.channels_last)  # (B, |R|, nx, ny) as its pillars
        if self.dense_canvas:
            canvas, radar_map = canvas.dense(), None if radar_map is None else radar_map.dense()
        maps = self.backbone(canvas, radar_map, concat=False)  # 3 x (B, 128, nx/2, ny/2), the 384-channel map in parts
        head = self.head(maps)
        feature = maps[0]
        anchors, anchor_classes = self._anchors(tuple(feature.shape[-2:]), feature.device)  # (A, 7), (A,)
        layout = (int(feature.shape[-2]), int(feature.shape[-1]), self.anchor_generator.num_anchors_per_location)
        return ModelOutput(head, anchors, anchor_classes, aux_logits, xyz, offsets, layout)

    def _point_precision(self, device: torch.device):
        """fp32 for the point-wise networks (Positional Map, radar backbone) when ``fp32_point_ops``:
        on a few thousand points autocast's casts cost more than bf16 saves (measured in `mvfan bench`)."""
        return torch.autocast(device_type=device.type, enabled=False) if self.fp32_point_ops else contextlib.nullcontext()

    def _anchors(self, hw: Tuple[int, int], device: torch.device) -> Tuple[Tensor, Tensor]:
        """The anchors and their classes for a head map of size ``hw``, computed once per device
        (they depend on the config only; callers treat them as read-only)."""
        key = (hw, str(device))
        cached = self._anchor_cache.get(key)
        if cached is None:
            cached = (self.anchor_generator.anchors(hw, device=device, dtype=torch.float32),
                      self.anchor_generator.anchor_classes(hw, device=device))
            self._anchor_cache[key] = cached
        return cached

    # ------------------------------------------------------------------ loss and decoding

    def loss(self, output: ModelOutput, batch: Batch) -> LossOutput:
        """L_total of Eq. loss_total for a batch whose boxes match the forward's points."""
        targets = assign_batch(anchors=output.anchors, anchor_classes=output.anchor_classes, batch=batch,
                               matched_thresholds=self.matched_iou, unmatched_thresholds=self.unmatched_iou,
                               layout=output.anchor_layout)
        head = anchor_head_loss(head_output=output.head, anchors=output.anchors, targets=targets, config=self.head_loss)
        ax = self.aux_loss(output, batch) if output.aux_logits is not None else head.total.new_zeros(())
        total = head.total + self.weight_ax * ax
        return LossOutput(total=total, cls=head.cls, loc=head.loc, dir=head.dir, dir_cls=head.dir_cls, ax=ax)

    def aux_loss(self, output: ModelOutput, batch: Batch) -> Tensor:
        """L_ax: focal loss of the Positional Map's foreground logits, mean over points."""
        target = foreground_mask(output.points_xyz, output.point_offsets, batch)  # (N,)
        logits = output.aux_logits.float()  # (N, 2)
        if logits.shape[0] == 0:
            return logits.sum() * 0.0
        onehot = torch.stack([~target, target], dim=1).to(logits.dtype)  # (N, 2) background, foreground
        return sigmoid_focal_loss(logits, onehot).sum(dim=1).mean()

    @torch.no_grad()
    def decode(self, output: ModelOutput, frame_ids: Sequence[str], decoding: Optional[Decoding] = None) -> List[Detections]:
        """Detections per frame (radar frame) from a forward's output, with the options ``decoding``
        (default: the config's, :attr:`decoding`)."""
        d = self.decoding if decoding is None else decoding
        return decode_detections(output.head, output.anchors, frame_ids, self.classes, score_threshold=d.score_threshold,
                                 nms_iou_threshold=d.nms_iou_threshold, max_detections=d.max_detections,
                                 nms_pre_max=d.nms_pre_max)


# The loss fields of ModelConfig that HeadLossConfig takes under the same names (weight_ax is the detector's).
_CONFIG_LOSS_FIELDS = ("weight_cls", "weight_loc", "weight_dir", "weight_dir_cls", "yaw_in_loc", "loss_normalize")


def _fields_of(section: object, names: Sequence[str], prefix: str = "") -> Dict[str, object]:
    """``{name: section.<prefix + name>}``: a config section's fields as a part's keywords of the same names."""
    return {name: getattr(section, prefix + name) for name in names}


def foreground_mask(xyz: Tensor, offsets: Tensor, batch: Batch) -> Tensor:
    """(N,) True for points inside a ground-truth box of a detection class of their frame."""
    out = torch.zeros(xyz.shape[0], dtype=torch.bool, device=xyz.device)
    for b in range(batch.batch_size):
        lo, hi = int(offsets[b]), int(offsets[b + 1])
        boxes, labels = batch.boxes_of(b), batch.labels_of(b)
        keep = labels >= 0
        if hi > lo and bool(keep.any()):
            inside = boxes[keep].to(xyz.device).points_in_boxes(xyz[lo:hi].float())  # (n, M)
            out[lo:hi] = inside.any(dim=1)
    return out
