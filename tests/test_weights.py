"""weights/: the trained models the repository ships, and the table that says what each scores.

weights/models.json is the record (how each file was trained, what it scored on Astyx ``dev_val``);
README.md and docs/results.md show it as a table. Each file must load with ``weights_only=True``,
hold the model state and resolved config only, stay under 40 MB, and, where the Astyx release is
at hand, score on ``dev_val`` what the record says.

Tolerance of the rescoring: the record's fp32 figures come from the CPU named in it; another CPU's
float32 kernels round differently, and a detection whose score lies within that rounding of the 0.1
threshold, or whose IoU lies within it of 0.5, can fall on the other side. Each such detection moves
a moderate AP figure by at most one positive in 247 (0.40 AP) per recall point it touches; 1.0 AP
allows two of them. On the recording CPU the figures repeat exactly (fp32 inference is deterministic).
"""

from __future__ import annotations

import json
import re

import pytest
import torch

from mvfan.engine.checkpoint import load_model
from support.engine_helpers import PROJECT

WEIGHTS = PROJECT / "weights"
RECORD = WEIGHTS / "models.json"
MAX_BYTES = 40 * 1024 * 1024
FIGURES = ("3d_r11", "bev_r11", "3d_r40", "bev_r40")


def _models():
    if not RECORD.is_file():
        return []
    return sorted(json.loads(RECORD.read_text(encoding="utf-8"))["models"].items())


def test_the_record_names_every_file_and_nothing_else():
    listed = {name for name, _ in _models()}
    assert listed == {p.name for p in WEIGHTS.glob("*.pt")}


@pytest.mark.parametrize("name,entry", _models())
def test_weights_load_safely_and_hold_only_the_model(name, entry):
    path = WEIGHTS / name
    assert path.stat().st_size <= MAX_BYTES, f"{name}: {path.stat().st_size / 1e6:.1f} MB"
    state = torch.load(path, map_location="cpu", weights_only=True)
    assert set(state) == {"format", "version", "mvfan_version", "config", "model"}
    model, cfg, _ = load_model(path)
    assert cfg.data.dataset == "astyx" and cfg.data.train_split == entry["train_split"]
    assert not model.training


@pytest.mark.parametrize("name,entry", _models())
def test_readme_and_results_show_the_recorded_figures(name, entry):
    for doc in (PROJECT / "README.md", PROJECT / "docs" / "results.md"):
        text = doc.read_text(encoding="utf-8")
        row = next((ln for ln in text.splitlines() if ln.startswith("|") and f"weights/{name}" in ln), None)
        assert row is not None, f"{doc.name}: no table row for weights/{name}"
        cells = re.findall(r"\d+\.\d\d", row)
        for key in FIGURES:
            assert f"{entry['dev_val_fp32'][key]:.2f}" in cells, f"{doc.name}: {name} {key}"


@pytest.mark.parametrize("name,entry", _models())
def test_weights_score_on_dev_val_what_the_record_says(name, entry, astyx_root):
    from mvfan.datasets.build import build_dataset
    from mvfan.datasets.evaluate import evaluate_detections
    from mvfan.engine.inference import predict_dataset
    from mvfan.eval.protocol import metric_at

    model, cfg, _ = load_model(WEIGHTS / name)
    ds = build_dataset(cfg, "dev_val", train=False, root=str(astyx_root))
    dets = predict_dataset(model, ds, batch_size=4, device=torch.device("cpu"), precision="fp32")
    metrics = evaluate_detections(ds, dets).metrics
    for key in FIGURES:
        kind, recall = key.split("_")
        got = metric_at(metrics, f"moderate.Car.{kind}.{recall}")  # AP in %
        assert got == pytest.approx(entry["dev_val_fp32"][key], abs=1.0), key
