"""`mvfan export --format onnx|openvino` and `--backend` on predict and evaluate, as a user runs them."""

from __future__ import annotations

import json
import re

import pytest

from mvfan.sim import write_dataset
from support.engine_helpers import run_mvfan, tiny_checkpoint

pytest.importorskip("onnxruntime", reason="the deployment extra is not installed: pip install 'mvfan[deploy]'")
pytest.importorskip("openvino", reason="the deployment extra is not installed: pip install 'mvfan[deploy]'")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    work = tmp_path_factory.mktemp("deploy")
    root = work / "vod"
    write_dataset("vod", root, 4, seed=7, progress=False, val_fraction=0.5)
    ckpt = tiny_checkpoint(work / "tiny.pt", root)
    onnx_path, xml_path = work / "tiny.onnx", work / "tiny.xml"
    out = run_mvfan("export", str(ckpt), str(onnx_path), "--format", "onnx")
    assert "ONNX Runtime reproduces the model" in out.stdout
    run_mvfan("export", str(ckpt), str(xml_path))
    return work, root, ckpt, onnx_path, xml_path


def _ap(stdout: str) -> list:
    return [float(x) for x in re.findall(r"\d+\.\d\d", stdout)]


def test_exported_files_score_like_the_checkpoint(exported):
    work, root, ckpt, onnx_path, xml_path = exported
    assert xml_path.is_file() and xml_path.with_suffix(".bin").is_file()
    ref = run_mvfan("evaluate", "--checkpoint", str(ckpt), "--precision", "fp32", "--no-progress")
    for path in (onnx_path, xml_path):
        got = run_mvfan("evaluate", "--checkpoint", str(path), "--precision", "fp32", "--no-progress")
        assert _ap(got.stdout) == _ap(ref.stdout), (got.stdout, ref.stdout)
        assert re.search(r"backend (onnxruntime|openvino) \S+ \(fp32\)", got.stderr)


def test_predict_with_an_exported_file_writes_the_same_files(exported):
    work, root, ckpt, onnx_path, _ = exported
    run_mvfan("predict", "--checkpoint", str(ckpt), "--precision", "fp32", "--out", str(work / "torch"), "--no-progress")
    run_mvfan("predict", "--checkpoint", str(onnx_path), "--out", str(work / "ort"), "--no-progress")
    torch_files = sorted(p.name for p in (work / "torch").glob("*.txt"))
    assert torch_files and torch_files == sorted(p.name for p in (work / "ort").glob("*.txt"))
    for name in torch_files:
        a = [line.split() for line in (work / "torch" / name).read_text().splitlines()]
        b = [line.split() for line in (work / "ort" / name).read_text().splitlines()]
        assert len(a) == len(b), name
        for la, lb in zip(a, b):
            assert la[0] == lb[0]
            assert all(abs(float(x) - float(y)) <= 0.02 for x, y in zip(la[1:], lb[1:])), (la, lb)


def test_clear_errors(exported, tmp_path):
    work, root, ckpt, onnx_path, xml_path = exported
    bad = run_mvfan("predict", "--checkpoint", str(onnx_path), "--backend", "torch", "--out", str(tmp_path / "x"), check=False)
    assert bad.returncode != 0 and "runs with --backend onnxruntime or openvino" in bad.stderr
    bad = run_mvfan("evaluate", "--checkpoint", str(onnx_path), "--precision", "bf16", check=False)
    assert bad.returncode != 0 and "ONNX Runtime runs fp32" in bad.stderr
    bad = run_mvfan("export", str(ckpt), str(tmp_path / "x.onnx"), "--format", "openvino", check=False)
    assert bad.returncode != 0 and "name the file NAME.xml" in bad.stderr
    bad = run_mvfan("export", str(ckpt), str(onnx_path), check=False)
    assert bad.returncode != 0 and "exists; pass --overwrite" in bad.stderr


def test_published_pointpillars_scores_the_same_through_onnxruntime(astyx_root, tmp_path):
    """The published Astyx PointPillars on real dev_val frames: the same AP table from the exported
    file as from the checkpoint (fp32), every figure to its printed digits."""
    from support.engine_helpers import PROJECT

    ckpt = PROJECT / "weights" / "astyx_pointpillars.pt"
    onnx_path = tmp_path / "pp.onnx"
    run_mvfan("export", str(ckpt), str(onnx_path))
    common = ["--split", "dev_val", "--data-root", str(astyx_root), "--precision", "fp32", "--no-progress"]
    ref = run_mvfan("evaluate", "--checkpoint", str(ckpt), *common, timeout=900)
    got = run_mvfan("evaluate", "--checkpoint", str(onnx_path), *common, timeout=900)
    assert _ap(ref.stdout) and _ap(got.stdout) == _ap(ref.stdout), (got.stdout, ref.stdout)


def test_int8_export_calibrates_on_training_frames_and_runs(exported, tmp_path):
    pytest.importorskip("nncf", reason="the deployment extra is not installed: pip install 'mvfan[deploy]'")
    import openvino as ov

    from mvfan.deploy.quantize import FLOAT_PARTS
    from mvfan.deploy.runtime import ExportedModel

    work, root, ckpt, onnx_path, xml_path = exported
    out_path = tmp_path / "tiny_int8.xml"
    out = run_mvfan("export", str(ckpt), str(out_path), "--int8", "--calib-frames", "2", "--no-progress", timeout=900)
    assert "INT8 calibration on 2 frames of train" in out.stderr, out.stderr
    layers = int(re.search(r"(\d+) layers run in INT8", out.stderr).group(1))
    assert layers > 0 and out_path.with_suffix(".bin").is_file()
    # Smaller than the float32 file: the quantised weights are stored in 8 bits.
    assert out_path.with_suffix(".bin").stat().st_size < xml_path.with_suffix(".bin").stat().st_size

    model = ExportedModel.load(out_path)
    assert model.int8 and "int8" in model.describe()
    calibration = json.loads(model.meta["mvfan.calibration"])
    assert calibration["split"] == "train" and calibration["frames"] == 2 and calibration["float_parts"] == list(FLOAT_PARTS)
    # The pillar feature nets stay in floating point: no quantiser right before their matrix
    # products, neither on the decorated points nor on the weights, while the backbone is quantised.
    # (Further upstream NNCF does quantise the decorations of a multi-view model: docs/deploy.md.)
    graph = ov.Core().read_model(str(out_path))
    assert any(op.get_type_name() == "FakeQuantize" for op in graph.get_ops())
    pfn = [op for op in graph.get_ops() if op.get_type_name() == "MatMul" and ".pfn" in op.get_friendly_name()]
    assert pfn
    for op in pfn:
        near = {op.input_value(i).get_node().get_type_name() for i in range(2)}
        near |= {op.input_value(i).get_node().input_value(0).get_node().get_type_name() for i in range(2)
                 if op.input_value(i).get_node().get_input_size()}
        assert "FakeQuantize" not in near, op.get_friendly_name()
    convs = [op for op in graph.get_ops() if op.get_type_name() == "Convolution" and op.get_friendly_name().startswith("backbone.")]
    assert convs and any("FakeQuantize" in _upstream_types(op, depth=3) for op in convs)

    got = run_mvfan("evaluate", "--checkpoint", str(out_path), "--precision", "fp32", "--no-progress")
    assert re.search(r"backend openvino \S+ \(int8, other layers fp32\)", got.stderr), got.stderr
    assert "VoD evaluation" in got.stdout and "mAP" in got.stdout


def _upstream_types(op, depth: int = 3) -> set:
    """The operation types of the nodes within ``depth`` inputs of ``op``."""
    seen, types, frontier = set(), set(), [op]
    for _ in range(depth):
        nxt = []
        for node in frontier:
            for i in range(node.get_input_size()):
                src = node.input_value(i).get_node()
                if src.get_name() not in seen:  # OpenVINO's unique node name (Python wrappers are made anew)
                    seen.add(src.get_name())
                    types.add(src.get_type_name())
                    nxt.append(src)
        frontier = nxt
    return types


def test_int8_clear_errors(exported, tmp_path):
    work, root, ckpt, onnx_path, xml_path = exported
    bad = run_mvfan("export", str(ckpt), str(tmp_path / "x.onnx"), "--int8", check=False)
    assert bad.returncode != 0 and "--int8: writes an OpenVINO model" in bad.stderr
    bad = run_mvfan("export", str(ckpt), str(tmp_path / "x.xml"), "--calib-split", "train", check=False)
    assert bad.returncode != 0 and "--calib-split: only with --int8" in bad.stderr
    bad = run_mvfan("export", str(ckpt), str(tmp_path / "x.xml"), "--int8", "--calib-frames", "0", check=False)
    assert bad.returncode != 0 and "--calib-frames: must be >= 1" in bad.stderr
    pytest.importorskip("nncf", reason="the deployment extra is not installed: pip install 'mvfan[deploy]'")
    bad = run_mvfan("export", str(ckpt), str(tmp_path / "x.xml"), "--int8", "--calib-split", "val", check=False)
    assert bad.returncode != 0 and "are in the model's validation split val" in bad.stderr, bad.stderr
    assert not (tmp_path / "x.xml").exists()


def test_calibration_frames_are_spread_and_kept_off_the_validation_split():
    from mvfan.deploy.quantize import calibration_indices, check_calibration_split
    from mvfan.errors import MvfanError

    assert calibration_indices(10, 3) == [0, 4, 9]  # the first, the middle and the last
    assert calibration_indices(4, 128) == [0, 1, 2, 3]
    picked = calibration_indices(353, 128)
    assert len(picked) == 128 and picked[0] == 0 and picked[-1] == 352 and picked == sorted(set(picked))
    with pytest.raises(MvfanError, match="--calib-frames: must be >= 1"):
        calibration_indices(10, 0)
    check_calibration_split(["000001", "000002"], ["000003"], "dev_train", "dev_val")
    with pytest.raises(MvfanError, match=r"1 of its frames \(e.g. 000002\) are in the model's validation split dev_val"):
        check_calibration_split(["000001", "000002"], ["000002", "000003"], "train", "dev_val")
