"""`mvfan export --format onnx|openvino` and `--backend` on predict and evaluate, as a user runs them."""

from __future__ import annotations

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
