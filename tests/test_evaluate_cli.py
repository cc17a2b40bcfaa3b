"""`mvfan evaluate` end to end: simulated ground truth, perturbed detections, the JSON layout, errors."""

import json
import math
import shutil
from pathlib import Path

import pytest

from mvfan.cli import main
from mvfan.datasets.evaluate import evaluate_prediction_dir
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
    assert res.pop("protocol") == "vod" and "protocol vod (" in out
    assert set(res) == {"entire_area", "driving_corridor"}
    for region in res.values():
        assert set(region) == {"Car", "Pedestrian", "Cyclist", "mAP"}
        for entry in region.values():
            assert set(entry) == {"3d", "bev", "2d", "aos"}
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
    assert res.pop("protocol") == "astyx"
    assert set(res) == {"easy", "moderate", "hard"}
    assert set(res["hard"]) == {"Car"} and set(res["hard"]["Car"]) == {"3d", "bev"}
    assert res["hard"]["Car"]["bev"]["r11"] >= res["hard"]["Car"]["3d"]["r11"] > 10.0


# The table: `mvfan perturb --seed 3` detections on dev_val, IoU 0.5, AP|R11 / AP|R40 (level, metric).
DEFAULT_COLUMN = {("easy", "3d"): (79.34, 80.12), ("moderate", "3d"): (79.63, 78.25), ("hard", "3d"): (79.93, 78.66),
                  ("moderate", "bev"): (81.73, 87.13)}
RPFA_COLUMN = {("easy", "3d"): (68.80, 72.14), ("moderate", "3d"): (69.85, 71.40), ("hard", "3d"): (70.37, 74.13),
               ("moderate", "bev"): (81.43, 86.76)}


def test_astyx_real_data_both_protocols_give_the_published_comparison(astyx_root, tmp_path, capsys):
    """The default protocol gives the issue's mvfan column, astyx-rpfa the independent run of the RPFA-Net pipeline."""
    pred = tmp_path / "pred"
    write_perturbed_detections("astyx", astyx_root, "dev_val", pred, seed=3, progress=False)
    args = ["evaluate", "--dataset", "astyx", "--data-root", astyx_root, "--split", "dev_val", "--pred-dir", pred]
    assert run(capsys, *args, "--json", tmp_path / "default.json")[0] == 0
    code, out, _ = run(capsys, *args, "--openpcdet-compat", "--json", tmp_path / "rpfa.json")
    assert code == 0 and "Car_strict" in out
    default = json.loads((tmp_path / "default.json").read_text())
    rpfa = json.loads((tmp_path / "rpfa.json").read_text())
    assert default["protocol"] == "astyx" and rpfa["protocol"] == "astyx-rpfa"
    for (level, metric), (r11, r40) in DEFAULT_COLUMN.items():
        assert round(default[level]["Car"][metric]["r11"], 2) == r11 and round(default[level]["Car"][metric]["r40"], 2) == r40
    for (level, metric), (r11, r40) in RPFA_COLUMN.items():
        assert round(rpfa[level]["Car"][metric]["r11"], 2) == r11 and round(rpfa[level]["Car"][metric]["r40"], 2) == r40
    assert set(rpfa["hard"]) == {"Car", "Car_strict"} and set(rpfa["hard"]["Car_strict"]) == {"3d", "bev", "2d"}
    assert rpfa["moderate"]["Car_strict"]["3d"]["r40"] < rpfa["moderate"]["Car"]["3d"]["r40"]
    # --protocol astyx-rpfa is the same as --openpcdet-compat.
    assert run(capsys, *args, "--protocol", "astyx-rpfa", "--json", tmp_path / "same.json")[0] == 0
    assert json.loads((tmp_path / "same.json").read_text()) == rpfa


def test_protocol_options_must_fit_the_dataset_and_agree(sim_vod, tmp_path, capsys):
    pred = tmp_path / "p"
    write_perturbed_detections("vod", sim_vod, "val", pred, seed=1, progress=False)
    base = ["evaluate", "--dataset", "vod", "--data-root", sim_vod, "--pred-dir", pred]
    code, _, err = run(capsys, *base, "--openpcdet-compat")
    assert code == 2 and "'astyx-rpfa' does not apply to vod" in err
    code, _, err = run(capsys, *base, "--vod-devkit-1.0.3", "--protocol", "vod")
    assert code == 2 and "conflicting protocols: vod, vod-devkit-1.0.3" in err
    code, out, _ = run(capsys, *base, "--vod-devkit-1.0.3", "--json", tmp_path / "pkg.json")
    assert code == 0 and "protocol vod-devkit-1.0.3" in out
    assert json.loads((tmp_path / "pkg.json").read_text())["protocol"] == "vod-devkit-1.0.3"


def test_a_label_folder_with_dontcare_rows_evaluates(sim_vod, tmp_path, capsys):
    """KITTI DontCare rows (the issue's row, and one over the whole image) in every label file: the folder
    evaluates; 3D and BEV do not change; in 2D the whole-image region absorbs every false positive.
    tests/test_vod_devkit.py compares the 2D figures with the official devkit's."""
    root = tmp_path / "with_dontcare"
    shutil.copytree(sim_vod, root)
    for label in (root / "training" / "label_2").glob("*.txt"):
        label.write_text(label.read_text() + "DontCare -1 -1 -10 97.8 445.1 154.9 513.2 -1 -1 -1 -1000 -1000 -1000 -10\n"
                         "DontCare -1 -1 -10 0.00 0.00 1935.00 1215.00 -1 -1 -1 -1000 -1000 -1000 -10\n")
    pred = tmp_path / "p"
    write_perturbed_detections("vod", sim_vod, "val", pred, seed=1, progress=False, false_positives_per_frame=3.0)
    results = {}
    for name, data in (("plain", sim_vod), ("dontcare", root)):
        code, _, err = run(capsys, "evaluate", "--dataset", "vod", "--data-root", data, "--pred-dir", pred, "--json", tmp_path / f"{name}.json")
        assert code == 0, err
        results[name] = json.loads((tmp_path / f"{name}.json").read_text())
    plain, dontcare = results["plain"], results["dontcare"]
    for region in ("entire_area", "driving_corridor"):
        for cls in ("Car", "Pedestrian", "Cyclist"):
            assert dontcare[region][cls]["3d"] == plain[region][cls]["3d"] and dontcare[region][cls]["bev"] == plain[region][cls]["bev"]
            assert dontcare[region][cls]["2d"]["r40"] >= plain[region][cls]["2d"]["r40"]
    assert dontcare["entire_area"]["Car"]["2d"]["r40"] > plain["entire_area"]["Car"]["2d"]["r40"]
