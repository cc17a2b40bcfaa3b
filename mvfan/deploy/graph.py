"""The learned network of a model as a graph of tensors: what ``mvfan export`` writes to ONNX.

A forward splits in two (:meth:`mvfan.model.detector.MVFAN.plan` and
:meth:`~mvfan.model.detector.MVFAN.forward_planned`): the *plan* holds everything that depends on
the points' positions alone (pillars, kNN, farthest point sampling, interpolation weights: indices
and counts that ONNX expresses badly), the *network* everything learned. The graph is the network
of one frame; its inputs are the frame's points and its plan, flattened into named tensors
(:func:`input_names`, :func:`plan_inputs`); its outputs are the anchor head's raw maps. Pre- and
post-processing (cropping, the plan, decoding, NMS) stay mvfan's own, the same code as the
PyTorch path.

Graph inputs of one frame of N points (those inside the BEV grid, the model's columns):

=========================  ==============  ===========================================
name                       shape, dtype    what
=========================  ==============  ===========================================
points                     (N, C) float32  the points, x, y, z first
bev_point_pillar           (N,) int64      BEV pillar of each point
bev_pillar_cell            (P, 3) int64    grid cell of each BEV pillar
bev_kept_rows              (K,) int64      the points within their pillar's first max_points_per_pillar
cyl_coords                 (N, 3) float32  the points' cylinder coordinates rho, phi, z
cyl_*                      as bev_*        the cylinder view's pillars (multi-view models)
knn_idx, knn_valid         (N, k)          the points' kNN (Positional Map, radar backbone)
fa{i}_knn_idx, _valid      (N_i, k)        kNN of radar-backbone level i >= 1
fa{i}_sample               (N_{i+1},)      the rows of level i that FPS keeps
fa{i}_interp_idx, _weight  (N_i, 3)        the decoder's interpolation from level i + 1
=========================  ==============  ===========================================

Outputs: ``cls_logits`` (1, A, classes), ``box_deltas`` (1, A, 7), ``dir_logits`` (1, A, bins).
"""

from __future__ import annotations

import copy
from typing import Dict, List, Tuple

import torch
from torch import Tensor, nn

from mvfan.model.detector import MVFAN, PointPlan
from mvfan.model.radar_backbone import RadarLevels
from mvfan.ops.pillarize import Pillars

OUTPUT_NAMES = ("cls_logits", "box_deltas", "dir_logits")
_PILLAR_FIELDS = ("point_pillar", "pillar_cell", "kept_rows")


def input_names(model: MVFAN) -> List[str]:
    """The graph's input names for ``model``'s switches, in order (module docstring)."""
    names = ["points"] + [f"bev_{f}" for f in _PILLAR_FIELDS]
    if model.cyl_view is not None:
        names += ["cyl_coords"] + [f"cyl_{f}" for f in _PILLAR_FIELDS]
    if model.pos_map is not None or model.radar_backbone is not None:
        names += ["knn_idx", "knn_valid"]
    if model.radar_backbone is not None:
        for i in range(len(model.radar_backbone.blocks)):
            if i > 0:
                names += [f"fa{i}_knn_idx", f"fa{i}_knn_valid"]
            names += [f"fa{i}_sample", f"fa{i}_interp_idx", f"fa{i}_interp_weight"]
    return names


def plan_inputs(model: MVFAN, points: Tensor, plan: PointPlan) -> Dict[str, Tensor]:
    """The graph's named inputs: one frame's (N, C) kept points and their plan."""
    if plan.bev.batch_size != 1:
        raise ValueError(f"a graph runs one frame; the plan has {plan.bev.batch_size}")
    out: Dict[str, Tensor] = {"points": points.float()}
    for prefix, pillars in (("bev", plan.bev), ("cyl", plan.cylinder)):
        if pillars is not None:
            out.update({f"{prefix}_{f}": getattr(pillars, f) for f in _PILLAR_FIELDS})
    if plan.cylinder_coords is not None:
        out["cyl_coords"] = plan.cylinder_coords.float()
    if plan.neighbours is not None:
        out["knn_idx"], out["knn_valid"] = plan.neighbours
    if plan.radar is not None:
        for i, (nb, sample, interp) in enumerate(zip(plan.radar.neighbours, plan.radar.samples, plan.radar.interpolation)):
            if i > 0:
                out[f"fa{i}_knn_idx"], out[f"fa{i}_knn_valid"] = nb
            out[f"fa{i}_sample"] = sample
            out[f"fa{i}_interp_idx"], out[f"fa{i}_interp_weight"] = interp[0], interp[1].float()
    names = input_names(model)
    if sorted(out) != sorted(names):
        raise ValueError(f"the plan does not match the model: has {sorted(out)}, the graph takes {names}")
    return {n: out[n] for n in names}


def _pillars(model_view, tensors: Dict[str, Tensor], prefix: str) -> Pillars:
    cell = tensors[f"{prefix}_pillar_cell"]  # (P, 3)
    point_pillar, kept = tensors[f"{prefix}_point_pillar"], tensors[f"{prefix}_kept_rows"]
    keep = torch.zeros_like(point_pillar, dtype=torch.bool).index_fill(0, kept, True)  # (N,) not read by the network
    return Pillars(point_pillar=point_pillar, pillar_batch=cell.new_zeros(cell.shape[0]), pillar_cell=cell, point_keep=keep,
                   kept_rows=kept, batch_size=1, grid=model_view.grid)


def plan_from_inputs(model: MVFAN, tensors: Dict[str, Tensor]) -> PointPlan:
    """The one-frame :class:`PointPlan` that :func:`plan_inputs` flattened."""
    neighbours = (tensors["knn_idx"], tensors["knn_valid"]) if "knn_idx" in tensors else None
    radar = None
    if model.radar_backbone is not None:
        blocks = range(len(model.radar_backbone.blocks))
        radar = RadarLevels(
            neighbours=tuple(neighbours if i == 0 else (tensors[f"fa{i}_knn_idx"], tensors[f"fa{i}_knn_valid"]) for i in blocks),
            samples=tuple(tensors[f"fa{i}_sample"] for i in blocks),
            offsets=(),
            interpolation=tuple((tensors[f"fa{i}_interp_idx"], tensors[f"fa{i}_interp_weight"]) for i in blocks),
        )
    return PointPlan(
        bev=_pillars(model.bev_view, tensors, "bev"),
        cylinder=_pillars(model.cyl_view, tensors, "cyl") if model.cyl_view is not None else None,
        cylinder_coords=tensors.get("cyl_coords"),
        neighbours=neighbours, radar=radar, one_frame=True,
    )


def graph_model(model: MVFAN) -> MVFAN:
    """A float32 evaluation copy of ``model`` in the form a graph holds: dense canvases, the view
    ResNets over the whole canvas, the default memory layout (the results equal the model's to
    float rounding; the model itself is not changed)."""
    inner = getattr(model, "module", model)
    graph = copy.deepcopy(inner).float().cpu().eval()
    graph.requires_grad_(False)
    graph.dense_canvas = True
    graph.fp32_point_ops = False
    graph.backbone.channels_last = False
    for view in (graph.bev_view, graph.cyl_view):
        if view is not None:
            view.dense_canvas = True
            if view.resnet is not None:
                view.resnet.crop_in_eval = False
                view.resnet.channels_last = False
    return graph


class GraphModule(nn.Module):
    """``model``'s network as a function of positional tensors (:func:`input_names` order) ->
    ``(cls_logits, box_deltas, dir_logits)``: the module ``torch.onnx.export`` traces."""

    def __init__(self, model: MVFAN) -> None:
        super().__init__()
        self.model = graph_model(model)
        self.names = input_names(self.model)

    def forward(self, *inputs: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        tensors = dict(zip(self.names, inputs))
        plan = plan_from_inputs(self.model, tensors)
        out = self.model.forward_planned(tensors["points"], None, plan)
        return out.head.cls_logits, out.head.box_deltas, out.head.dir_logits


def dynamic_shapes(model: MVFAN) -> Tuple[Dict[int, object], ...]:
    """``torch.export`` dynamic dimensions of each input: the point, pillar and level counts."""
    dim = torch.export.Dim
    n, p, q = dim("points", min=2), dim("bev_pillars", min=2), dim("cyl_pillars", min=2)
    levels: Dict[int, object] = {}
    kept: Dict[str, object] = {}
    shapes = []
    for name in input_names(model):
        if name.startswith("fa") and "_" in name:
            i = int(name[2 : name.index("_")])
            if name.endswith("_sample"):
                level = i + 1
            else:
                level = i
            if level == 0:
                levels.setdefault(0, n)
            levels.setdefault(level, dim(f"level{level}_points", min=2))
            shapes.append({0: levels[level]})
        elif name == "bev_pillar_cell":
            shapes.append({0: p})
        elif name == "cyl_pillar_cell":
            shapes.append({0: q})
        elif name.endswith("_kept_rows"):
            shapes.append({0: kept.setdefault(name, dim(name, min=2))})
        else:
            shapes.append({0: n})
    return tuple(shapes)
