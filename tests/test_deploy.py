"""Exported graphs run by ONNX Runtime and OpenVINO equal the PyTorch model (docs/deploy.md).

The bound on the head's raw maps is :func:`mvfan.deploy.export.float32_bound`, derived from float32
arithmetic (a probabilistic rounding bound per sum, added over the network's layers); the final
boxes must be the same boxes, to the same bound on their coordinates, except that a detection whose
score lies within the bound of the score threshold may appear on one side only. Every built-in
config exports and runs under both runtimes. The published Astyx weights are compared on real
frames (skipped without the data), maps and boxes; a randomly initialised VoD MVFAN on simulated
frames, an empty frame, a one-point frame and a frame with a pillar over its point cap, maps only
(see the note above ``vod_frames``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from mvfan.config import builtin_config_names, load_config
from mvfan.data.collate import collate
from mvfan.datasets.build import build_dataset
from mvfan.model import build_model
from mvfan.sim import write_dataset
from mvfan.structures import PointBatch

from support.engine_helpers import randomise_bn

pytest.importorskip("onnx", reason="the deployment extra is not installed: pip install 'mvfan[deploy]'")
pytest.importorskip("onnxruntime", reason="the deployment extra is not installed: pip install 'mvfan[deploy]'")
pytest.importorskip("openvino", reason="the deployment extra is not installed: pip install 'mvfan[deploy]'")

from mvfan.deploy.export import compare, export_onnx, float32_bound, graph_inputs, probe_frame, rounding_model  # noqa: E402
from mvfan.deploy.graph import input_names  # noqa: E402
from mvfan.deploy.runtime import BACKENDS, ExportedModel  # noqa: E402

PROJECT = Path(__file__).resolve().parents[1]
MODEL_CONFIGS = [name for name in builtin_config_names() if name not in ("vod", "astyx")]
# Randomly initialised models get class biases N(-3, 1): their logits spread over the scale of a
# trained model's.
CLS_BIAS = (-3.0, 1.0)


def _randomised(name: str, seed: int = 0):
    """A built-in config's model with random weights and BatchNorm statistics, its class logits
    spread (:data:`CLS_BIAS`) so that boxes decode."""
    cfg = load_config(name)
    torch.manual_seed(seed)
    model = build_model(cfg)
    randomise_bn(model, seed)
    nn.init.normal_(model.head.conv_cls.bias, mean=CLS_BIAS[0], std=CLS_BIAS[1])
    return model.eval(), cfg


def _heads(output):
    return output.head.cls_logits, output.head.box_deltas, output.head.dir_logits


def assert_same_detections(ref, got, bound: float, threshold: float) -> None:
    """The same boxes (each coordinate within ``bound``, matched greedily by centre), except
    detections whose score is within ``bound`` of the threshold, which may be on one side only."""
    sure_ref = [i for i in range(len(ref)) if float(ref.scores[i]) > threshold + bound]
    sure_got = [i for i in range(len(got)) if float(got.scores[i]) > threshold + bound]
    a, b = ref.boxes.tensor.float(), got.boxes.tensor.float()
    unmatched = set(range(len(got)))

    def distance(i: int, j: int) -> float:
        d = a[i] - b[j]
        d[6] = d[6] - 2 * np.pi * torch.round(d[6] / (2 * np.pi))  # yaw is wrapped to (-pi, pi]
        return float(d.abs().max())

    for i in sure_ref:
        if not unmatched:
            raise AssertionError(f"detection {i} of the model ({a[i].tolist()}) has no counterpart")
        j = min(unmatched, key=lambda j: distance(i, j))
        tol = bound * max(1.0, float(a[i, :6].abs().max()))
        assert float((a[i, :6] - b[j, :6]).abs().max()) <= tol, (a[i], b[j])
        dyaw = float(a[i, 6] - b[j, 6])
        assert abs(dyaw - 2 * np.pi * round(dyaw / (2 * np.pi))) <= tol, (a[i], b[j])  # yaw is wrapped to (-pi, pi]
        assert abs(float(ref.scores[i]) - float(got.scores[j])) <= bound
        assert int(ref.labels[i]) == int(got.labels[j])
        unmatched.discard(j)
    extra = [j for j in unmatched if j in sure_got]
    assert not extra, f"the runtime found {len(extra)} detections the model did not: {[b[j].tolist() for j in extra]}"


def _check_frame(model, exported: ExportedModel, points: PointBatch, frame_id: str = "f", boxes: bool = True) -> None:
    with torch.no_grad():
        ref = model(points)
        got = exported(points)
    rounding = rounding_model(model, points.num_points)
    agreement = compare(_heads(ref), _heads(got), rounding)
    assert agreement.ok, f"{exported.describe()}: {agreement.describe()}"
    # Scores are sigmoids of the logits: within the logits' bound (the sigmoid's slope is <= 1/4).
    if not boxes:
        return
    bound = max(agreement.bound.values())
    threshold = model.decoding.score_threshold
    with torch.no_grad():
        assert_same_detections(model.decode(ref, [frame_id])[0], exported.decode(got, [frame_id])[0], bound, threshold)


# Boxes are compared for trained weights only (the published Astyx weights on real frames). A randomly
# initialised model scores every anchor far from the points alike (a radar canvas is mostly empty,
# and so is a map's receptive field there): thousands of boxes tie in score above the threshold and
# rounding decides which of them NMS keeps. A trained model scores the empty background low.


@pytest.fixture(scope="module")
def vod_frames(tmp_path_factory):
    root = tmp_path_factory.mktemp("vod")
    write_dataset("vod", root, 3, seed=5, progress=False, val_fraction=0.0)
    return root


@pytest.fixture(scope="module")
def astyx_sim(tmp_path_factory):
    root = tmp_path_factory.mktemp("astyx")
    write_dataset("astyx", root, 3, seed=5, progress=False, val_fraction=0.0)
    return root


def _frames(cfg, root: Path, split: str, count: int):
    ds = build_dataset(cfg, split, train=False, root=str(root))
    return [collate([ds[i]]) for i in range(min(count, len(ds)))]


def _edge_frames(model):
    """An empty frame, a one-point frame, and a frame with a pillar over its point cap."""
    names = model.point_features
    lo = [float(v) for v in model.bev_grid.lower]
    hi = [float(v) for v in model.bev_grid.upper]
    one = torch.tensor([[max(lo[0], 0.5) + 0.4 * (hi[0] - lo[0]), 0.3, (lo[2] + hi[2]) / 2] + [0.5] * (len(names) - 3)])
    return {
        "empty": PointBatch(torch.zeros(0, len(names)), torch.tensor([0, 0]), names),
        "one point": PointBatch(one, torch.tensor([0, 1]), names),
        "pillar over its cap": probe_frame(model, num_points=300, seed=3),
    }


@pytest.mark.parametrize("name", MODEL_CONFIGS)
def test_every_builtin_config_exports_and_runs(name, tmp_path, vod_frames, astyx_sim):
    """Export (which checks ONNX Runtime on a probe frame), then both runtimes on a simulated frame."""
    model, cfg = _randomised(name)
    path, agreement = export_onnx(model, cfg, tmp_path / f"{name}.onnx")
    assert agreement is not None and agreement.ok
    frame = _frames(cfg, vod_frames if cfg.data.dataset == "vod" else astyx_sim, "train", 1)[0]
    for backend in BACKENDS:
        exported = ExportedModel.load(path, backend, threads=1)
        assert exported.names == input_names(model)
        _check_frame(model, exported, frame.points, boxes=False)


@pytest.fixture(scope="module")
def vod_mvfan_export(tmp_path_factory):
    model, cfg = _randomised("vod_mvfan", seed=1)
    path, _ = export_onnx(model, cfg, tmp_path_factory.mktemp("export") / "vod_mvfan.onnx")
    return model, cfg, path


@pytest.mark.parametrize("backend", BACKENDS)
def test_simulated_vod_frames_and_edge_cases(backend, vod_mvfan_export, vod_frames):
    model, cfg, path = vod_mvfan_export
    exported = ExportedModel.load(path, backend, threads=1)
    for batch in _frames(cfg, vod_frames, "train", 3):
        _check_frame(model, exported, batch.points, batch.frame_ids[0], boxes=False)
    for what, points in _edge_frames(model).items():
        _check_frame(model, exported, points, what, boxes=False)


@pytest.mark.parametrize("weights", ["astyx_mvfan.pt", "astyx_pointpillars.pt"])
def test_published_weights_on_real_astyx_frames(weights, astyx_root, tmp_path):
    """The published weights on real dev_val frames: the same raw maps and the same boxes at the
    config's own score threshold, under both runtimes."""
    from mvfan.engine.checkpoint import load_model

    model, cfg, _ = load_model(PROJECT / "weights" / weights)
    path, _ = export_onnx(model, cfg, tmp_path / "model.onnx")
    frames = _frames(cfg, astyx_root, "dev_val", 3)
    for backend in BACKENDS:
        exported = ExportedModel.load(path, backend, threads=1)
        for batch in frames:
            _check_frame(model, exported, batch.points, batch.frame_ids[0])


def test_a_batch_of_frames_runs_frame_by_frame(vod_mvfan_export, vod_frames):
    """Several frames in one packed batch: the runtime runs the graph per frame; the outputs are the batch's."""
    model, cfg, path = vod_mvfan_export
    ds = build_dataset(cfg, "train", train=False, root=str(vod_frames))
    batch = collate([ds[0], ds[1], ds[2]])
    exported = ExportedModel.load(path, "onnxruntime", threads=1)
    with torch.no_grad():
        ref, got = model(batch.points), exported(batch.points)
    assert got.head.cls_logits.shape[0] == 3
    assert compare(_heads(ref), _heads(got), rounding_model(model, batch.points.num_points)).ok


def test_the_file_alone_is_enough(vod_mvfan_export):
    """The stored config rebuilds the pre- and post-processing; the metadata names the inputs."""
    import onnx

    model, cfg, path = vod_mvfan_export
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert json.loads(meta["mvfan.inputs"]) == input_names(model)
    exported = ExportedModel.load(path)
    assert exported.backend == "onnxruntime" and exported.precision == "fp32"
    assert exported.config.data.point_features == cfg.data.point_features
    points = _edge_frames(model)["pillar over its cap"]
    dets = exported.predict(points.points.numpy())
    assert len(dets) == len(exported.decode(exported(points), ["frame"])[0])


def test_the_bound_fails_a_wrong_graph(vod_mvfan_export, vod_frames):
    """The equality check can fail: one layer's weights wrong (the backbone's first convolution
    drawn anew), or the pillars one cell off, is far outside the bound."""
    model, cfg, path = vod_mvfan_export
    exported = ExportedModel.load(path, "onnxruntime", threads=1)
    batch = _frames(cfg, vod_frames, "train", 1)[0]
    rounding = rounding_model(model, batch.points.num_points)
    wrong = build_model(cfg)
    wrong.load_state_dict(model.state_dict())
    torch.manual_seed(123)
    nn.init.kaiming_uniform_(wrong.backbone.blocks[0][0].weight)
    wrong.eval()
    with torch.no_grad():
        agreement = compare(_heads(wrong(batch.points)), _heads(exported(batch.points)), rounding)
        assert not agreement.ok, agreement.describe()
        inputs = graph_inputs(model, batch.points)
        inputs["bev_pillar_cell"] = inputs["bev_pillar_cell"] + torch.tensor([1, 0, 0])
        agreement = compare(_heads(model(batch.points)), exported.run_graph(inputs), rounding)
    assert not agreement.ok, agreement.describe()


@pytest.mark.parametrize("corrupt", ["knn_idx", "fa0_sample", "fa0_interp_weight"])
def test_the_bound_fails_a_wrong_plan(corrupt, astyx_root, tmp_path):
    """The published MVFAN on a real frame: a plan with one part wrong (each point the kNN of the
    point before it, FPS's samples one place off, the interpolation weights swapped between
    neighbours) is outside the bound."""
    from mvfan.engine.checkpoint import load_model

    model, cfg, _ = load_model(PROJECT / "weights" / "astyx_mvfan.pt")
    path, _ = export_onnx(model, cfg, tmp_path / "model.onnx", check=False)
    exported = ExportedModel.load(path, "onnxruntime", threads=1)
    batch = _frames(cfg, astyx_root, "dev_val", 1)[0]
    inputs = graph_inputs(model, batch.points)
    inputs[corrupt] = inputs[corrupt].roll(1, dims=1 if corrupt == "fa0_interp_weight" else 0)
    with torch.no_grad():
        agreement = compare(_heads(model(batch.points)), exported.run_graph(inputs), rounding_model(model, batch.points.num_points))
    assert not agreement.ok, agreement.describe()


def test_bad_files_get_clear_errors(tmp_path):
    from mvfan.errors import MvfanError

    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(MvfanError, match="junk.onnx: not an ONNX model"):
        ExportedModel.load(junk)
    with pytest.raises(MvfanError, match="no such file"):
        ExportedModel.load(tmp_path / "missing.onnx")
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    plain = tmp_path / "plain.onnx"
    onnx.save(helper.make_model(graph), str(plain))
    with pytest.raises(MvfanError, match="not a model exported by mvfan"):
        ExportedModel.load(plain)


def test_float32_bound_grows_with_depth_and_width():
    ref = torch.tensor([3.0, -2.0])
    from mvfan.deploy.export import RoundingModel

    small, deep, wide = RoundingModel(10, 100), RoundingModel(20, 100), RoundingModel(10, 400)
    assert float32_bound(ref, deep) == pytest.approx(2 * float32_bound(ref, small))
    assert float32_bound(ref, wide) == pytest.approx(2 * float32_bound(ref, small))
    assert float32_bound(ref, small) == pytest.approx(2 * 10 * 6.0 * 10 * 2.0 ** -24 * 3.0)
