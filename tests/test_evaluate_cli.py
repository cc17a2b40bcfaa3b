"""`mvfan evaluate` end to end: simulated ground truth, perturbed detections, the JSON layout, errors."""

import json
import math
import shutil
from pathlib import Path

import pytest

from mvfan.cli import main
from mvfan.eval.run import evaluate_prediction_dir
from mvfan.sim import write_dataset
from mvfan.sim.detections import write_perturbed_detections


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def sim_vod(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("vod")
    write_dataset("vod", root, 30, seed=3, progress=False, val_fraction=0.5)
    return root


def test_vod_evaluate_end_to_end(sim_vod, tmp_path, capsys):
    pred = tmp_path / "pred"
    write_perturbed_detections("vod", sim_vod, "val", pred, seed=1, progress=False)
    code, out, _ = run(capsys, "evaluate", "--dataset", "vod", "--data-root", sim_vod, "--pred-dir", pred, "--json", tmp_path / "r.json")
    assert code == 0
    assert "Entire annotated area" in out and "Driving corridor" in out and "mAP" in out
    res = json.loads((tmp_path / "r.json").read_text())
    assert set(res) == {"entire_area", "driving_corridor"}
    for region in res.values():
        assert set(region) == {"Car", "Pedestrian", "Cyclist", "mAP"}
        for entry in region.values():
            assert set(entry) == {"3d", "bev", "aos"}
            for metric in entry.values():
                assert set(metric) == {"r11", "r40"} and all(0.0 <= v <= 100.0 for v in metric.values())
    # Perturbed detections score well but not perfectly; the printed table holds the JSON values.
    car = res["entire_area"]["Car"]["3d"]["r11"]
    assert 20.0 < car < 100.0
    assert f"{car:6.2f}" in out


def test_ground_truth_as_detections_scores_the_capped_maximum(sim_vod, tmp_path, capsys):
    # Ground-truth label files plus a score column are perfect detections.
    labels = sim_vod / "training" / "label_2"
    pred = tmp_path / "perfect"
    pred.mkdir()
    for fid in (sim_vod / "ImageSets" / "val.txt").read_text().split():
        lines = [" ".join(line.split()[:15]) + " 1.0" for line in (labels / f"{fid}.txt").read_text().splitlines() if line.strip()]
        (pred / f"{fid}.txt").write_text("".join(line + "\n" for line in lines))
    code, _, _ = run(capsys, "evaluate", "--dataset", "vod", "--data-root", sim_vod, "--pred-dir", pred, "--json", tmp_path / "p.json")
    assert code == 0
    res = json.loads((tmp_path / "p.json").read_text())
    counts = evaluate_prediction_dir("vod", sim_vod, pred, warn=lambda _: None).num_valid_gt
    for region in ("entire_area", "driving_corridor"):
        for cls in ("Car", "Pedestrian", "Cyclist"):
            n = counts[region][cls]
            expected = 100.0 * math.ceil(n / 4) / 11 if n <= 40 else 100.0
            for metric in ("3d", "bev"):
                assert res[region][cls][metric]["r11"] == pytest.approx(expected, abs=1e-9), (region, cls, metric, n)
            # AOS matches on image boxes, where people overlap and an ignored one can take a neighbour's box.
            assert res[region][cls]["aos"]["r11"] <= expected + 1e-9


def test_malformed_prediction_file_is_named(sim_vod, tmp_path, capsys):
    pred = tmp_path / "bad"
    write_perturbed_detections("vod", sim_vod, "val", pred, seed=1, progress=False)
    victim = sorted(pred.glob("*.txt"))[0]
    victim.write_text("Car -1 -1 0.1 10 10 50 80 1.5 1.6 3.9 1.0 1.5 nan 0.2 0.9\n")
    code, _, err = run(capsys, "evaluate", "--dataset", "vod", "--data-root", sim_vod, "--pred-dir", pred)
    assert code == 2 and victim.name in err and "line 1" in err


def test_prediction_for_a_frame_without_ground_truth_is_an_error(sim_vod, tmp_path, capsys):
    pred = tmp_path / "extra"
    write_perturbed_detections("vod", sim_vod, "val", pred, seed=1, progress=False)
    shutil.copy(sorted(pred.glob("*.txt"))[0], pred / "99999.txt")
    code, _, err = run(capsys, "evaluate", "--dataset", "vod", "--data-root", sim_vod, "--pred-dir", pred)
    assert code == 2 and "99999" in err and "not in split" in err


def test_missing_prediction_files_are_reported_not_fatal(sim_vod, tmp_path, capsys):
    pred = tmp_path / "partial"
    write_perturbed_detections("vod", sim_vod, "val", pred, seed=1, progress=False)
    sorted(pred.glob("*.txt"))[0].unlink()
    code, out, err = run(capsys, "evaluate", "--dataset", "vod", "--data-root", sim_vod, "--pred-dir", pred)
    assert code == 0 and "have no detection file" in err


def test_astyx_evaluate_on_simulated_data(tmp_path, capsys):
    root = tmp_path / "astyx"
    write_dataset("astyx", root, 12, seed=2, progress=False, val_fraction=0.5)
    pred = tmp_path / "pred"
    write_perturbed_detections("astyx", root, "val", pred, seed=0, progress=False)
    code, out, _ = run(capsys, "evaluate", "--dataset", "astyx", "--data-root", root, "--pred-dir", pred,
                       "--json", tmp_path / "a.json")
    assert code == 0 and "moderate" in out
    res = json.loads((tmp_path / "a.json").read_text())
    assert set(res) == {"easy", "moderate", "hard"}
    assert set(res["hard"]) == {"Car"} and set(res["hard"]["Car"]) == {"3d", "bev"}
    assert res["hard"]["Car"]["bev"]["r11"] >= res["hard"]["Car"]["3d"]["r11"] > 10.0


def test_astyx_real_data_openpcdet_compat(astyx_root, tmp_path, capsys):
    pred = tmp_path / "pred"
    write_perturbed_detections("astyx", astyx_root, "dev_val", pred, seed=0, progress=False)
    args = ["evaluate", "--dataset", "astyx", "--data-root", astyx_root, "--split", "dev_val", "--pred-dir", pred]
    run(capsys, *args, "--json", tmp_path / "plain.json")
    run(capsys, *args, "--openpcdet-compat", "--json", tmp_path / "compat.json")
    plain = json.loads((tmp_path / "plain.json").read_text())
    compat = json.loads((tmp_path / "compat.json").read_text())
    assert plain["easy"]["Car"]["3d"]["r11"] > 30.0
    assert plain != compat or plain["easy"]["Car"]["3d"]["r11"] == compat["easy"]["Car"]["3d"]["r11"]


def test_openpcdet_compat_is_astyx_only(sim_vod, tmp_path, capsys):
    pred = tmp_path / "p"
    write_perturbed_detections("vod", sim_vod, "val", pred, seed=1, progress=False)
    code, _, err = run(capsys, "evaluate", "--dataset", "vod", "--data-root", sim_vod, "--pred-dir", pred, "--openpcdet-compat")
    assert code == 2 and "Astyx" in err
