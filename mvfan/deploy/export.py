"""``mvfan export --format onnx``: a checkpoint's learned network as one ONNX graph (docs/deploy.md).

The file holds the graph of :mod:`mvfan.deploy.graph` (dynamic point, pillar and level counts,
opset :data:`OPSET`) and, as ONNX metadata, everything the pre- and post-processing need: the
checkpoint's resolved config (grids, columns, anchors, decoding), the graph's input names and the
format version. :class:`mvfan.deploy.runtime.ExportedModel` runs the file alone.

Before the file is written, the graph is run by ONNX Runtime on a probe frame and its outputs are
compared with the PyTorch model's (:func:`check_equal`); an export whose graph disagrees fails.
"""

from __future__ import annotations

import json
import logging
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional, Tuple

import torch
from torch import Tensor

from mvfan import __version__
from mvfan.config import Config, config_to_dict
from mvfan.deploy import require
from mvfan.deploy.graph import OUTPUT_NAMES, GraphModule, dynamic_shapes, input_names, plan_inputs
from mvfan.errors import MvfanError
from mvfan.model.detector import MVFAN
from mvfan.io import write_atomic
from mvfan.structures import PointBatch

OPSET = 18  # ScatterElements with max reduction (the pillar max) needs opset 18
FORMAT_VERSION = 1
META_FORMAT = "mvfan.format"
META_CONFIG = "mvfan.config"
META_INPUTS = "mvfan.inputs"
META_VERSION = "mvfan.version"
META_SOURCE = "mvfan.source"


def probe_frame(model: MVFAN, num_points: int = 400, seed: int = 0) -> PointBatch:
    """A frame to trace and check the graph with: points spread over the BEV grid, a cluster of
    more than ``max_points_per_pillar`` points in one pillar (so every count differs), feature
    columns at the model's normalisation scale."""
    gen = torch.Generator().manual_seed(seed)
    grid = model.bev_grid
    lo = torch.tensor([float(v) for v in grid.lower], dtype=torch.float64)
    hi = torch.tensor([float(v) for v in grid.upper], dtype=torch.float64)
    # Keep x >= 0.5 m so that the cylinder view's angles are well inside their range.
    lo_x = lo.clone()
    lo_x[0] = max(float(lo[0]), 0.5)
    xyz = lo_x + (hi - lo_x) * (0.02 + 0.96 * torch.rand(num_points, 3, generator=gen, dtype=torch.float64))
    cluster = model.bev_view.max_points_per_pillar + 3
    centre = (lo_x + hi) / 2
    xyz[:cluster] = centre + 0.01 * torch.rand(cluster, 3, generator=gen, dtype=torch.float64)
    c = len(model.point_features)
    rest = model.feature_mean[3:].cpu().double() + model.feature_std[3:].cpu().double() * torch.randn(num_points, c - 3, generator=gen, dtype=torch.float64)
    return PointBatch(torch.cat([xyz, rest], dim=1).float(), torch.tensor([0, num_points]), model.point_features)


def graph_inputs(model: MVFAN, points: PointBatch) -> Dict[str, Tensor]:
    """The graph's inputs for a one-frame batch: its points inside the grid and their plan."""
    kept = model._kept_points(points)
    return plan_inputs(model, kept.points, model.plan(kept, one_frame=True))


@dataclass(frozen=True)
class Agreement:
    """How far a runtime's head outputs are from the PyTorch model's on one frame."""

    max_abs: Dict[str, float]
    bound: Dict[str, float]

    @property
    def ok(self) -> bool:
        return all(self.max_abs[k] <= self.bound[k] for k in self.max_abs)

    def describe(self) -> str:
        return ", ".join(f"{k} {self.max_abs[k]:.2e} (bound {self.bound[k]:.2e})" for k in self.max_abs)


@dataclass(frozen=True)
class RoundingModel:
    """The two numbers of :func:`float32_bound`: the learned layers from the points to the head in
    sequence, and the longest sum any of them takes (a convolution's ``C_in * k * k``, a linear
    layer's width, an attention map's points)."""

    depth: int
    reduction: int


def rounding_model(model: MVFAN, num_points: int) -> RoundingModel:
    """:class:`RoundingModel` of ``model`` on a frame of ``num_points`` points."""
    depth, reduction = 0, max(1, num_points)
    for m in model.modules():
        if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
            depth += 1
            reduction = max(reduction, m.in_channels * m.kernel_size[0] * m.kernel_size[1])
        elif isinstance(m, torch.nn.Linear):
            depth += 1
            reduction = max(reduction, m.in_features)
    return RoundingModel(max(1, depth), reduction)


# lambda of the probabilistic bound: each sum's bound holds with probability >= 1 - 2 exp(-lambda^2 / 2) (~3e-8).
PROBABILISTIC_LAMBDA = 6.0


def float32_bound(reference: Tensor, rounding: RoundingModel) -> float:
    """A bound on the difference between two float32 evaluations of the same network that sum in
    different orders (another runtime, other kernels, AVX2 or AVX-512).

    A float32 sum of n products has a relative error (to the sum of the absolute products) of at
    most ``lambda * sqrt(n) * u`` (u = 2**-24, the unit roundoff) with probability at least
    ``1 - 2 exp(-lambda**2 / 2)``, the rounding errors being independent and of mean zero (Higham and
    Mary, "A new approach to probabilistic rounding error analysis", SIAM J. Sci. Comput. 2019;
    the worst case, ``n * u``, is reached only by adversarial data). Both evaluations are within that
    of the exact result layer by layer; taking each layer's gain on a relative error as at most 1
    (layers between normalisations), the errors add over the ``depth`` layers, relative to the
    largest magnitude of the output (at least 1, the logits' scale):
    ``2 * depth * lambda * sqrt(n) * u * max(1, max|y|)``. A wrong layer, index or weight moves
    the outputs by orders of magnitude more.
    """
    u = 2.0 ** -24
    per_layer = PROBABILISTIC_LAMBDA * math.sqrt(rounding.reduction) * u
    scale = max(1.0, float(reference.abs().max())) if reference.numel() else 1.0
    return 2.0 * rounding.depth * per_layer * scale


def compare(reference: Tuple[Tensor, ...], other: Tuple[Tensor, ...], rounding: RoundingModel) -> Agreement:
    """Largest absolute differences of the head's three maps and their float32 bounds."""
    diffs, bounds = {}, {}
    for name, ref, got in zip(OUTPUT_NAMES, reference, other):
        got = torch.as_tensor(got)
        if tuple(got.shape) != tuple(ref.shape):
            raise MvfanError(f"{name}: the runtime returned shape {tuple(got.shape)}, the model {tuple(ref.shape)}")
        diffs[name] = float((got.float() - ref.float()).abs().max()) if ref.numel() else 0.0
        bounds[name] = float32_bound(ref, rounding)
    return Agreement(diffs, bounds)


NAME_SCOPES = "pkg.torch.onnx.name_scopes"


def scoped_node_names(proto) -> None:
    """Prefix each node's name with the module it came from (``bev_view.pfn/node_Gemm_12``), from the
    scopes torch's exporter records in the node metadata: a profile or an NNCF ignored scope can
    then name a part of the network. Names stay unique (the exporter's own name is kept)."""
    for node in proto.graph.node:
        scope = ""
        for prop in node.metadata_props:
            if prop.key == NAME_SCOPES:
                try:
                    scopes = [s for s in json.loads(prop.value.replace("'", '"')) if s.startswith("model.")]
                except ValueError:
                    scopes = []
                if scopes:
                    scope = scopes[-1][len("model."):]
        if scope and not node.name.startswith(scope + "/"):
            node.name = f"{scope}/{node.name}"


def onnx_bytes(model: MVFAN, cfg: Config, *, source: str = "", check: bool = True) -> Tuple[bytes, Optional[Agreement]]:
    """The ONNX file of ``model`` (see :func:`export_onnx`) as bytes, checked unless ``check`` is False."""
    inner = getattr(model, "module", model)
    graph = GraphModule(inner)
    probe = probe_frame(graph.model)
    inputs = graph_inputs(graph.model, probe)
    quiet = [logging.getLogger(name) for name in ("torch.onnx", "onnx_ir", "onnxscript")]
    levels = [log.level for log in quiet]
    with warnings.catch_warnings():
        # The exporter's notes (unused axis names, torchvision ops it skips, empty attribute lists) are not the user's concern.
        warnings.simplefilter("ignore")
        for log in quiet:
            log.setLevel(logging.ERROR)
        try:
            program = torch.onnx.export(graph, tuple(inputs.values()), dynamo=True, input_names=list(inputs),
                                        output_names=list(OUTPUT_NAMES), dynamic_shapes=(dynamic_shapes(graph.model),),
                                        opset_version=OPSET, verbose=False)
        finally:
            for log, level in zip(quiet, levels):
                log.setLevel(level)
    proto = program.model_proto
    scoped_node_names(proto)
    meta = {
        META_FORMAT: str(FORMAT_VERSION),
        META_CONFIG: json.dumps(config_to_dict(cfg)),
        META_INPUTS: json.dumps(input_names(graph.model)),
        META_VERSION: __version__,
        META_SOURCE: source,
    }
    del proto.metadata_props[:]
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.producer_name, proto.producer_version = "mvfan", __version__
    data = proto.SerializeToString()
    agreement = None
    if check:
        from mvfan.deploy.runtime import ExportedModel

        runner = ExportedModel.from_bytes(data, backend="onnxruntime")
        with torch.no_grad():
            ref = graph.model(probe).head
        got = runner.run_graph(inputs)
        rounding = rounding_model(graph.model, int(inputs["points"].shape[0]))
        agreement = compare((ref.cls_logits, ref.box_deltas, ref.dir_logits), got, rounding)
        if not agreement.ok:
            raise MvfanError(f"the exported graph does not reproduce the model on a probe frame: {agreement.describe()}")
    return data, agreement


def export_onnx(model: MVFAN, cfg: Config, out: Path, *, source: str = "", overwrite: bool = False,
                check: bool = True) -> Tuple[Path, Optional[Agreement]]:
    """Write ``model``'s network (float32) as ONNX to ``out``, with ``cfg`` stored in the file.

    Args:
        model: a trained MVFAN (any ablation); not changed.
        cfg: its resolved config (what the checkpoint stores).
        out: the ``.onnx`` file to write (atomically).
        source: what the model came from (a checkpoint path), stored in the metadata.
        overwrite: replace an existing file.
        check: run the written graph with ONNX Runtime on a probe frame and require its outputs to
            equal the PyTorch model's within float32 bounds.

    Returns:
        ``(out, agreement)``; the agreement is None without ``check``.
    """
    require("onnx")
    out = Path(out)
    if out.exists() and not overwrite:
        raise MvfanError(f"{out}: exists; pass --overwrite to replace it")
    try:
        data, agreement = onnx_bytes(model, cfg, source=source, check=check)
    except MvfanError as err:
        raise MvfanError(f"{out}: {err}") from None
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, data)
    return out, agreement


def openvino_model(onnx_data: bytes):
    """The OpenVINO model of an exported ONNX model (bytes), the mvfan metadata carried over as the
    model's runtime info (``framework`` section)."""
    ov = require("openvino")
    onnx = require("onnx")
    meta = {p.key: p.value for p in onnx.load_from_string(onnx_data).metadata_props}
    model = ov.Core().read_model(onnx_data, b"")
    set_openvino_metadata(model, meta)
    return model


def set_openvino_metadata(model, meta: Dict[str, str]) -> None:
    """Store mvfan metadata entries in an OpenVINO model's runtime info."""
    for key, value in meta.items():
        model.set_rt_info(value, ["framework", key])


def save_openvino(model, out: Path, *, overwrite: bool = False) -> Path:
    """Write OpenVINO ``model`` as IR ``out`` (``.xml`` beside its ``.bin``), the weights first."""
    ov = require("openvino")
    out = Path(out)
    if out.suffix != ".xml":
        raise MvfanError(f"{out}: an OpenVINO model is written as NAME.xml (with NAME.bin beside it)")
    if out.exists() and not overwrite:
        raise MvfanError(f"{out}: exists; pass --overwrite to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".partial.xml")
    ov.save_model(model, str(tmp), compress_to_fp16=False)
    # The .bin first, then the .xml that names it: a reader never sees an .xml without its weights.
    import os

    os.replace(tmp.with_suffix(".bin"), out.with_suffix(".bin"))
    text = tmp.read_text(encoding="utf-8").replace(tmp.with_suffix(".bin").name, out.with_suffix(".bin").name)
    tmp.unlink()
    write_atomic(out, text)
    return out


def export_openvino(onnx_data: bytes, out: Path, *, overwrite: bool = False) -> Path:
    """Convert an exported ONNX model (bytes) to OpenVINO IR ``out`` (``.xml`` beside its ``.bin``),
    the mvfan metadata carried over as the model's runtime info (``framework`` section)."""
    out = Path(out)
    if out.suffix != ".xml":
        raise MvfanError(f"{out}: an OpenVINO model is written as NAME.xml (with NAME.bin beside it)")
    if out.exists() and not overwrite:
        raise MvfanError(f"{out}: exists; pass --overwrite to replace it")
    return save_openvino(openvino_model(onnx_data), out, overwrite=overwrite)

