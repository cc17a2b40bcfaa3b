"""An exported graph behind the interface of a model: call it on a point batch, decode its output.

:class:`ExportedModel` reads an ``.onnx`` file written by ``mvfan export --format onnx`` (or an
OpenVINO ``.xml`` converted from one), rebuilds the pre- and post-processing from the config stored
in it, and runs the graph with ONNX Runtime or OpenVINO, one frame at a time::

    from mvfan.deploy.runtime import ExportedModel
    model = ExportedModel.load("astyx_mvfan.onnx", backend="onnxruntime")
    detections = model.predict(points, feature_names)      # one frame: (N, C) array -> Detections

The pre- and post-processing are mvfan's own (the model's :meth:`~mvfan.model.detector.MVFAN.plan`
and :meth:`~mvfan.model.detector.MVFAN.decode`, built on PyTorch's ``meta`` device: no weights,
no memory), so an exported model crops, plans and decodes exactly as the PyTorch model does.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from mvfan.config import Config, config_from_dict
from mvfan.deploy import require
from mvfan.deploy.graph import OUTPUT_NAMES, input_names, plan_inputs
from mvfan.errors import MvfanError, PathLike
from mvfan.model.anchor_head import HeadOutput
from mvfan.model.detector import MVFAN, ModelOutput
from mvfan.model.postprocess import Decoding
from mvfan.structures import Detections, PointBatch

BACKENDS = ("onnxruntime", "openvino")
FORMAT_VERSION = 1


def _metadata_onnx(data: bytes, source: str) -> Dict[str, str]:
    onnx = require("onnx")
    try:
        proto = onnx.load_from_string(data)
    except Exception as err:  # noqa: BLE001 - protobuf raises its own DecodeError
        raise MvfanError(f"{source}: not an ONNX model ({type(err).__name__}: {err})") from None
    return {p.key: p.value for p in proto.metadata_props}


def _metadata_openvino(model, source: str) -> Dict[str, str]:
    info = {}
    for key in ("mvfan.format", "mvfan.config", "mvfan.inputs", "mvfan.version", "mvfan.source", "mvfan.precision",
                "mvfan.calibration"):
        try:
            value = model.get_rt_info(["framework", key])
            info[key] = value.astype(str) if hasattr(value, "astype") else str(value)
        except Exception:  # noqa: BLE001 - a key the file does not have
            continue
    return info


def _config_of(meta: Dict[str, str], source: str) -> Config:
    if meta.get("mvfan.format") is None:
        raise MvfanError(f"{source}: not a model exported by mvfan (no mvfan.format metadata); export one with "
                         "`mvfan export CKPT OUT.onnx --format onnx`")
    if meta["mvfan.format"] != str(FORMAT_VERSION):
        raise MvfanError(f"{source}: export format {meta['mvfan.format']}, this mvfan reads format {FORMAT_VERSION}")
    try:
        data = json.loads(meta["mvfan.config"])
    except (KeyError, ValueError) as err:
        raise MvfanError(f"{source}: the stored config (mvfan.config) is missing or not JSON: {err}") from None
    return config_from_dict(data, f"{source} (stored config)")


class ExportedModel:
    """An exported MVFAN (any ablation) run by ONNX Runtime or OpenVINO.

    Use :meth:`load`. Calling it on a :class:`~mvfan.structures.PointBatch` returns a
    :class:`~mvfan.model.detector.ModelOutput` (the head's maps of every frame, the anchors),
    :meth:`decode` turns that into detections, as for the PyTorch model; :meth:`predict` does both
    for one frame given as an array.

    Attributes:
        config: the resolved config stored in the file.
        backend: ``"onnxruntime"`` or ``"openvino"``.
        precision: what the runtime computes its floating-point layers in (``fp32``; OpenVINO also ``bf16``).
        int8: whether the file is an INT8 model (``mvfan export --int8``): its quantised layers run in
            INT8, the others in ``precision``.
        source: the file.
    """

    is_exported = True
    training = False

    def __init__(self, runner, config: Config, backend: str, precision: str, source: str, meta: Dict[str, str]) -> None:
        from mvfan.model import build_model

        self._runner = runner
        self.config = config
        self.backend = backend
        self.precision = precision
        self.source = source
        self.meta = meta
        self.int8 = meta.get("mvfan.precision") == "int8"
        self.stage_ms: Dict[str, float] = {}  # the last call's plan and network time (mvfan bench)
        with torch.device("meta"):  # the plan and the decoding read the config, never the weights
            self.planner: MVFAN = build_model(config).eval()
        self.names = input_names(self.planner)
        try:
            stored = json.loads(meta.get("mvfan.inputs", "null") or "null")
        except ValueError as err:
            raise MvfanError(f"{source}: the stored input names (mvfan.inputs) are not JSON: {err}") from None
        if stored is not None and list(stored) != self.names:
            raise MvfanError(f"{source}: the graph takes inputs {stored}, its config's model {self.names}")
        self._head_hw = self._head_size()

    # ------------------------------------------------------------------ construction

    @classmethod
    def load(cls, path: PathLike, backend: Optional[str] = None, *, threads: Optional[int] = None,
             precision: str = "fp32") -> "ExportedModel":
        """An exported file: ``.onnx`` (ONNX Runtime by default, or OpenVINO) or OpenVINO ``.xml``."""
        path = Path(path)
        if not path.is_file():
            raise MvfanError(f"{path}: no such file")
        if backend is None:
            backend = "openvino" if path.suffix == ".xml" else "onnxruntime"
        if backend not in BACKENDS:
            raise MvfanError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
        if backend == "onnxruntime":
            if path.suffix == ".xml":
                raise MvfanError(f"{path}: an OpenVINO model runs with --backend openvino only")
            return cls.from_bytes(path.read_bytes(), backend, threads=threads, precision=precision, source=str(path))
        return cls._openvino(path, threads=threads, precision=precision)

    @classmethod
    def from_bytes(cls, data: bytes, backend: str = "onnxruntime", *, threads: Optional[int] = None,
                   precision: str = "fp32", source: str = "<bytes>") -> "ExportedModel":
        """An ONNX model held in memory (what :func:`mvfan.deploy.export.export_onnx` checks)."""
        meta = _metadata_onnx(data, source)
        config = _config_of(meta, source)
        if backend == "onnxruntime":
            if precision != "fp32":
                raise MvfanError(f"ONNX Runtime runs the exported graph in fp32 here, not {precision}; use --backend openvino for bf16")
            runner = _OrtRunner(data, threads)
        elif backend == "openvino":
            runner = _OpenVinoRunner(require("openvino").Core().read_model(data, b""), threads, precision)
        else:
            raise MvfanError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
        return cls(runner, config, backend, precision, source, meta)

    @classmethod
    def from_openvino(cls, model, *, threads: Optional[int] = None, precision: str = "fp32",
                      source: str = "<openvino model>") -> "ExportedModel":
        """An ``openvino.Model`` held in memory (an INT8 model of :mod:`mvfan.deploy.quantize`)."""
        meta = _metadata_openvino(model, source)
        return cls(_OpenVinoRunner(model, threads, precision), _config_of(meta, source), "openvino", precision, source, meta)

    @classmethod
    def _openvino(cls, path: Path, *, threads: Optional[int], precision: str) -> "ExportedModel":
        ov = require("openvino")
        core = ov.Core()
        if path.suffix == ".xml":
            model = core.read_model(str(path))
            meta = _metadata_openvino(model, str(path))
        else:
            data = path.read_bytes()
            meta = _metadata_onnx(data, str(path))
            model = core.read_model(data, b"")
        config = _config_of(meta, str(path))
        return cls(_OpenVinoRunner(model, threads, precision), config, "openvino", precision, str(path), meta)

    def _head_size(self) -> Tuple[int, int]:
        """(H, W) of the head's map, from the backbone's shapes on the meta device."""
        h, w = self.planner.bev_view.grid.shape[0], self.planner.bev_view.grid.shape[1]
        canvas = torch.empty(1, self.planner.backbone.in_channels, h, w, device="meta")
        radar = torch.empty(1, self.planner.backbone.extra_channels, h, w, device="meta") if self.planner.backbone.extra_channels else None
        maps = self.planner.backbone(canvas, radar, concat=False)
        return int(maps[0].shape[-2]), int(maps[0].shape[-1])

    # ------------------------------------------------------------------ the model's interface

    @property
    def classes(self) -> Sequence[str]:
        return self.planner.classes

    @property
    def decoding(self) -> Decoding:
        """The decoding options (score threshold, NMS) of the model's config."""
        return self.planner.decoding

    @property
    def point_features(self) -> Sequence[str]:
        return self.planner.point_features

    def eval(self) -> "ExportedModel":
        return self

    def train(self, mode: bool = True) -> "ExportedModel":
        if mode:
            raise RuntimeError("an exported model runs inference only; train the checkpoint it came from")
        return self

    def describe(self) -> str:
        """The backend, its version and the precision, for a log line."""
        if self.int8:
            return f"{self.backend} {self._runner.version} (int8, other layers {self.precision})"
        return f"{self.backend} {self._runner.version} ({self.precision})"

    def run_graph(self, inputs: Dict[str, Tensor]) -> Tuple[Tensor, Tensor, Tensor]:
        """The graph on one frame's named inputs (:func:`mvfan.deploy.graph.plan_inputs`) -> the head's three maps."""
        arrays = {name: inputs[name].cpu().numpy() for name in self.names}
        return tuple(torch.from_numpy(np.ascontiguousarray(a)) for a in self._runner.run(arrays))  # type: ignore[return-value]

    def __call__(self, points: PointBatch) -> ModelOutput:
        """The head's maps of every frame of a packed batch (one graph run per frame)."""
        t0 = time.perf_counter()
        kept = self.planner._kept_points(points.to("cpu"))
        heads: List[Tuple[Tensor, Tensor, Tensor]] = []
        bounds = kept.offsets.tolist()
        network_s = 0.0
        for b in range(kept.batch_size):
            frame = kept.points[bounds[b] : bounds[b + 1]]
            offsets = torch.tensor([0, frame.shape[0]], dtype=torch.int64)
            frame_batch = PointBatch(frame, offsets, kept.feature_names)
            plan = self.planner.plan(frame_batch, one_frame=True)
            inputs = plan_inputs(self.planner, frame, plan)
            t1 = time.perf_counter()
            heads.append(self.run_graph(inputs))
            network_s += time.perf_counter() - t1
        plan_s = time.perf_counter() - t0 - network_s
        self.stage_ms = {"plan": plan_s * 1e3, "network": network_s * 1e3}
        cls_logits, box_deltas, dir_logits = (torch.cat([h[i] for h in heads], dim=0) for i in range(3))
        anchors, anchor_classes = self.planner._anchors(self._head_hw, torch.device("cpu"))
        layout = (self._head_hw[0], self._head_hw[1], self.planner.anchor_generator.num_anchors_per_location)
        return ModelOutput(HeadOutput(cls_logits, box_deltas, dir_logits), anchors, anchor_classes, None, kept.xyz, kept.offsets, layout)

    forward = __call__

    def decode(self, output: ModelOutput, frame_ids: Sequence[str], decoding: Optional[Decoding] = None) -> List[Detections]:
        """Detections per frame from :meth:`__call__`'s output (the model's own decoding), with the
        options ``decoding`` (default: the config's)."""
        return self.planner.decode(output, frame_ids, decoding)

    def predict(self, points: Union[np.ndarray, Tensor], feature_names: Optional[Sequence[str]] = None,
                frame_id: str = "frame") -> Detections:
        """Detections of one frame of (N, C) points whose columns are ``feature_names`` (default: the model's)."""
        names = tuple(feature_names) if feature_names is not None else tuple(self.point_features)
        tensor = torch.as_tensor(np.asarray(points, dtype=np.float32))
        if tensor.dim() != 2 or tensor.shape[1] != len(names):
            raise MvfanError(f"points must be (N, {len(names)}) for columns {list(names)}, got {tuple(tensor.shape)}")
        batch = PointBatch(tensor, torch.tensor([0, tensor.shape[0]]), names)
        with torch.no_grad():
            return self.decode(self(batch), [frame_id])[0]


class _OrtRunner:
    def __init__(self, data: bytes, threads: Optional[int]) -> None:
        ort = require("onnxruntime")
        options = ort.SessionOptions()
        options.intra_op_num_threads = int(threads or torch.get_num_threads())
        options.inter_op_num_threads = 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(data, sess_options=options, providers=["CPUExecutionProvider"])
        self.version = ort.__version__
        self.outputs = [o.name for o in self.session.get_outputs()]
        if self.outputs != list(OUTPUT_NAMES):
            raise MvfanError(f"the graph's outputs are {self.outputs}, expected {list(OUTPUT_NAMES)}")

    def run(self, arrays: Dict[str, np.ndarray]) -> List[np.ndarray]:
        return self.session.run(self.outputs, arrays)


class _OpenVinoRunner:
    HINTS = {"fp32": "f32", "bf16": "bf16"}

    def __init__(self, model, threads: Optional[int], precision: str) -> None:
        ov = require("openvino")
        if precision not in self.HINTS:
            raise MvfanError(f"OpenVINO precision must be one of {list(self.HINTS)}, got {precision!r}")
        config = {"INFERENCE_NUM_THREADS": int(threads or torch.get_num_threads()), "INFERENCE_PRECISION_HINT": self.HINTS[precision],
                  "PERFORMANCE_HINT": "LATENCY"}
        self.compiled = ov.Core().compile_model(model, "CPU", config)
        self.request = self.compiled.create_infer_request()
        self.version = ov.get_version()
        self.outputs = [self.compiled.output(name) for name in OUTPUT_NAMES]

    def run(self, arrays: Dict[str, np.ndarray]) -> List[np.ndarray]:
        result = self.request.infer(arrays)
        return [np.array(result[o]) for o in self.outputs]
