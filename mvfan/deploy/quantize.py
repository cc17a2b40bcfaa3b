"""``mvfan export --int8``: post-training INT8 quantisation of an exported network with NNCF (docs/deploy.md).

NNCF inserts quantisers (8-bit weights per output channel, 8-bit activations per tensor) into
the OpenVINO model of :func:`mvfan.deploy.export.export_openvino`, their ranges set from
statistics of the graph's activations on calibration frames, training frames only: each
activation's range is the mean over the frames of the frame's quantiles (NNCF's
``MEAN_QUANTILE``); the extremes (``MINMAX``) cost the published PointPillars 10 of its 19
moderate 3D AP on ``dev_val``. What runs in
INT8 is what OpenVINO's CPU plugin has INT8 kernels for (convolutions, matrix products); the rest
stays in floating point.

Parts whose inputs lose too much at 8 bits stay in floating point (:data:`FLOAT_PARTS`), found by
measuring the published weights' AP on ``dev_val`` (docs/deploy.md gives the table). A part is
named by the module path that torch's exporter records for each ONNX node
(:func:`mvfan.deploy.export.scoped_node_names` writes it into the node names).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Dict, Iterable, List, Sequence

import numpy as np

from mvfan.deploy import require
from mvfan.errors import MvfanError

META_PRECISION = "mvfan.precision"
ACTIVATION_RANGES = "MEAN_QUANTILE"  # NNCF's range estimator for activations (quantize_openvino)
META_CALIBRATION = "mvfan.calibration"

# Module-path patterns (regular expressions over node names) kept in floating point by default.
FLOAT_PARTS: Sequence[str] = (
    r".*\.pfn.*",  # the pillar feature nets: their inputs mix metres, m/s and RCS on one scale
    # the view ResNets' upsampling at the pillars (a product with the transposed convolutions'
    # flattened weights, which NNCF cannot assign a channel axis; (P, C) x (C, out * s * s), cheap)
    r"(bev|cyl)_view/node_matmul_\d+.*",
)


@dataclass(frozen=True)
class Calibration:
    """What an INT8 model was calibrated on, stored in its metadata."""

    split: str
    frames: int
    float_parts: Sequence[str]
    nncf_version: str

    def to_json(self) -> str:
        return json.dumps({"split": self.split, "frames": self.frames, "float_parts": list(self.float_parts),
                           "activation_ranges": ACTIVATION_RANGES, "nncf": self.nncf_version})


def calibration_indices(num_frames: int, wanted: int) -> List[int]:
    """``wanted`` frame indices spread evenly over a split of ``num_frames`` (all when fewer)."""
    if wanted < 1:
        raise MvfanError(f"--calib-frames: must be >= 1, got {wanted}")
    if num_frames < 1:
        raise MvfanError("the calibration split has no frames")
    if wanted >= num_frames:
        return list(range(num_frames))
    return sorted({int(i) for i in np.linspace(0, num_frames - 1, wanted).round()})


def check_calibration_split(split_ids: Sequence[str], val_ids: Sequence[str], split: str, val_split: str) -> None:
    """Calibration frames must not be frames the model is validated on."""
    shared = sorted(set(split_ids) & set(val_ids))
    if shared:
        raise MvfanError(f"--calib-split {split}: {len(shared)} of its frames (e.g. {shared[0]}) are in the model's "
                         f"validation split {val_split} (data.val_split); calibrate on training frames only")


def calibration_inputs(model, dataset, indices: Sequence[int], *, progress: bool = True) -> List[Dict[str, np.ndarray]]:
    """The graph's named inputs (numpy) of ``dataset``'s frames ``indices``, as the exported model
    would receive them (the evaluation crop and the plan of :func:`mvfan.deploy.export.graph_inputs`)."""
    import torch

    from tqdm import tqdm

    from mvfan.deploy.export import graph_inputs
    from mvfan.structures import PointBatch

    out = []
    for i in tqdm(indices, desc="calibration frames", unit="frame", disable=not progress, leave=False, dynamic_ncols=True):
        frame = dataset[i]
        points = torch.as_tensor(frame.points, dtype=torch.float32)
        batch = PointBatch(points, torch.tensor([0, points.shape[0]]), tuple(frame.feature_names))
        with torch.no_grad():
            out.append({k: v.cpu().numpy() for k, v in graph_inputs(model, batch).items()})
    return out


def quantize_openvino(model, calibration: Iterable[Dict[str, np.ndarray]], *, frames: int,
                      float_parts: Sequence[str] = FLOAT_PARTS, progress: bool = True):
    """An INT8 copy of OpenVINO ``model`` calibrated on the graph inputs of ``frames`` frames.

    Args:
        model: an ``openvino.Model`` of an exported network (read from its ONNX bytes).
        calibration: the graph's named inputs per frame (:func:`mvfan.deploy.export.graph_inputs`).
        frames: how many items ``calibration`` yields (all are used).
        float_parts: node-name patterns (regular expressions) to keep in floating point.
        progress: NNCF's progress bar.
    """
    nncf = require("nncf")
    from nncf.quantization.advanced_parameters import AdvancedQuantizationParameters
    from nncf.quantization.range_estimator import RangeEstimatorParametersSet

    ignored = nncf.IgnoredScope(patterns=list(float_parts), validate=False) if float_parts else None
    dataset = nncf.Dataset(list(calibration))
    # Activation ranges from the mean over frames of each frame's quantiles, not from the extremes:
    # a radar frame's canvases are sparse and a few frames' outliers would widen every range.
    estimator = getattr(RangeEstimatorParametersSet, ACTIVATION_RANGES)
    advanced = AdvancedQuantizationParameters(activations_range_estimator_params=estimator)
    kwargs = {"subset_size": int(frames), "ignored_scope": ignored, "advanced_parameters": advanced}
    if not progress:
        import logging

        logging.getLogger("nncf").setLevel(logging.WARNING)
    try:
        return nncf.quantize(model, dataset, **{k: v for k, v in kwargs.items() if v is not None})
    except Exception as err:  # noqa: BLE001 - NNCF raises its own error types
        raise MvfanError(f"NNCF could not quantise the model: {type(err).__name__}: {err}") from None


def quantized_layers(model) -> int:
    """How many convolutions and matrix products of an OpenVINO model take quantised inputs."""
    count = 0
    for op in model.get_ops():
        if op.get_type_name() in ("Convolution", "MatMul", "GroupConvolution", "ConvolutionBackpropData"):
            sources = [op.input_value(i).get_node() for i in range(op.get_input_size())]
            if any(_is_quantized(src) for src in sources):
                count += 1
    return count


def _is_quantized(node) -> bool:
    seen = 0
    while node is not None and seen < 4:  # a quantiser, possibly behind a Convert / Reshape / Transpose
        name = node.get_type_name()
        if name == "FakeQuantize":
            return True
        if name not in ("Convert", "Reshape", "Transpose", "Multiply", "Subtract") or node.get_input_size() == 0:
            return False
        node = node.input_value(0).get_node()
        seen += 1
    return False


def int8_openvino_model(model, onnx_data: bytes, dataset, split: str, frames: int, *, progress: bool = True,
                        float_parts: Sequence[str] = FLOAT_PARTS):
    """The INT8 OpenVINO model of ``model`` (exported as ``onnx_data``), calibrated on ``frames``
    frames spread over ``dataset`` (split ``split``), with its metadata (mvfan's, the precision and
    the :class:`Calibration`)."""
    from mvfan.deploy.export import openvino_model, set_openvino_metadata

    indices = calibration_indices(len(dataset), frames)
    calib = calibration_inputs(model, dataset, indices, progress=progress)
    quantized = quantize_openvino(openvino_model(onnx_data), calib, frames=len(calib), float_parts=float_parts, progress=progress)
    record = Calibration(split=split, frames=len(calib), float_parts=tuple(float_parts), nncf_version=nncf_version())
    set_openvino_metadata(quantized, {META_PRECISION: "int8", META_CALIBRATION: record.to_json()})
    return quantized


def nncf_version() -> str:
    return str(getattr(require("nncf"), "__version__", "unknown"))


__all__ = ["Calibration", "FLOAT_PARTS", "META_CALIBRATION", "META_PRECISION", "calibration_indices", "calibration_inputs",
           "check_calibration_split", "int8_openvino_model", "nncf_version", "quantize_openvino", "quantized_layers"]
