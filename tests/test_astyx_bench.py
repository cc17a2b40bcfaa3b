"""benchmarks/astyx.py: train per seed, score with the Astyx protocol, report beside the paper's table."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from support.engine_helpers import PROJECT, TINY

SCRIPT = PROJECT / "benchmarks" / "astyx.py"
# TINY is MVFAN at VoD-like reduced size; on Astyx data the anchors and ranges still fit.
ASTYX_TINY = [o for o in TINY if not o.startswith("train.batch_size")] + ["train.batch_size=2", "train.eval_every_epochs=1"]


def load_script():
    spec = importlib.util.spec_from_file_location("astyx_bench", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_script(*args: str, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def rpfa(fig: dict, shift: float) -> dict:
    """RPFA-Net figures of a fake result: the default's moved by ``shift``, plus 2D."""
    out = {k: {lv: {r: v + shift for r, v in rec.items()} for lv, rec in levels.items()} for k, levels in fig.items()}
    return {**out, "2d": out["bev"]}


def fake_result(seed: int, switches, mod3d: float, config: str) -> dict:
    levels = {"easy": mod3d + 5, "moderate": mod3d, "hard": mod3d - 2}
    fig = {k: {lv: {"r11": v + (10 if k == "bev" else 0), "r40": v - 1} for lv, v in levels.items()} for k in ("3d", "bev")}
    return {"config": config, "seed": seed, "train_split": "dev_train", "eval_split": "dev_val", "switches": switches,
            "schedule": {"epochs": 2, "max_steps": 0, "batch_size": 4, "micro_batch_size": 0, "lr": 0.003, "precision": "bf16"},
            "steps": 176, "train_time_s": 3600.0, "wall_s_this_call": 3700.0, "threads": "1", "final": fig,
            "final_rpfa": {"iou_0.5": rpfa(fig, -10.0), "iou_0.7": rpfa(fig, -30.0)}, "final_in_run_moderate_3d_r11": mod3d,
            "curve": [{"step": 88, "epoch": 1, "time_s": 1800.0, **{f"{lv}_{k}_r11": 1.0 for lv in levels for k in ("3d", "bev")}},
                      {"step": 176, "epoch": 2, "time_s": 3600.0, **{f"{lv}_{k}_r11": mod3d for lv in levels for k in ("3d", "bev")}}],
            "loss": [{"step": 10, "total": 4.0}, {"step": 20, "total": 3.0}, {"step": 30, "total": None}]}


def write_variant(folder: Path, switches, values, config: str) -> None:
    for seed, value in enumerate(values):
        (folder / f"seed_{seed}").mkdir(parents=True)
        (folder / f"seed_{seed}" / "result.json").write_text(json.dumps(fake_result(seed, switches, value, config)))


def test_report_gives_mean_and_range_over_seeds_beside_the_paper(tmp_path):
    write_variant(tmp_path / "pp", [False, False, False], [10.0, 14.0], "astyx_pointpillars")
    write_variant(tmp_path / "mvfan", [True, True, True], [20.5], "astyx_mvfan")
    md, png = tmp_path / "table.md", tmp_path / "curves.png"
    proc = run_script("report", str(tmp_path / "pp"), str(tmp_path / "mvfan"), "--markdown", str(md), "--plot", str(png),
                      "--per-seed", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    text = md.read_text()
    assert text == proc.stdout.rstrip("\n") + "\n"
    # moderate 3D of PointPillars: mean 12.00 over seeds 10 and 14
    assert "| PointPillars | 0,1 | 17.00 (15.00-19.00) | 12.00 (10.00-14.00) | 10.00 (8.00-12.00) |" in text
    assert "| PointPillars, seed 1 | 1 | 19.00 | 14.00 |" in text
    assert "| MVFAN | 0 | 25.50 | 20.50 | 18.50 | 35.50 | 30.50 | 28.50 | 1.00 |" in text
    assert "| MVFAN (paper, Table 2) | | 45.60 | 39.52 | 38.53 | 58.68 | 50.24 | 46.56 | |" in text
    assert "AP|R40" in text and "RPFA-Net pipeline (`--protocol astyx-rpfa`, the paper's), Car 3D / BEV at 0.5" in text
    # Under the RPFA-Net pipeline (here the default's figures - 10 at 0.5, - 30 at 0.7), beside the paper's rows too.
    rpfa_05 = text.split("**AP|R11, RPFA-Net pipeline")[1]
    assert "| PointPillars | 0,1 | 7.00 (5.00-9.00) | 2.00 (0.00-4.00) |" in rpfa_05
    assert rpfa_05.index("| MVFAN (paper, Table 2) |") < rpfa_05.index("**AP|R40, RPFA-Net pipeline")
    assert "| MVFAN | 0 | -4.50 | -9.50 |" in text.split("Car 3D / BEV at 0.7**")[1]
    assert text.count("(paper, Table 2)") == 4  # beside the default's and the pipeline's R11 at 0.5
    assert "Verdict (RPFA-Net pipeline, 0.5): MVFAN beats PointPillars" in text
    assert "2 epochs (176 steps), batch 4, peak lr 0.003, bf16, 1 thread(s) per run" in text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_of_results_scored_before_the_rpfa_protocol_shows_dashes(tmp_path):
    write_variant(tmp_path / "pp", [False, False, False], [10.0], "astyx_pointpillars")
    path = tmp_path / "pp" / "seed_0" / "result.json"
    old = json.loads(path.read_text())
    del old["final_rpfa"]
    path.write_text(json.dumps(old))
    proc = run_script("report", str(tmp_path / "pp"), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "| PointPillars | 0 | 15.00 | 10.00 | 8.00 |" in proc.stdout  # the default protocol's figures
    assert "| PointPillars | 0 | - | - | - | - | - | - | 1.00 |" in proc.stdout
    assert "No RPFA-Net figures" in proc.stdout and "PointPillars seed 0" in proc.stdout


def test_verdict_needs_ranges_that_do_not_overlap():
    bench = load_script()
    pp = [fake_result(s, [False, False, False], v, "astyx_pointpillars") for s, v in enumerate([10.0, 14.0])]
    better = [fake_result(s, [True, True, True], v, "astyx_mvfan") for s, v in enumerate([15.0, 18.0])]
    overlapping = [fake_result(s, [True, True, True], v, "astyx_mvfan") for s, v in enumerate([13.0, 30.0])]
    assert bench.verdict(pp, better).startswith("MVFAN beats PointPillars")
    assert bench.verdict(pp, overlapping).startswith("not beyond the seed spread")
    assert bench.verdict(better, pp).startswith("not beyond the seed spread")


def test_labels_name_rows_and_curves_read_runs_in_progress(tmp_path):
    write_variant(tmp_path / "pp", [False, False, False], [10.0], "astyx_pointpillars")
    write_variant(tmp_path / "pp2", [False, False, False], [12.0], "astyx_pointpillars")
    proc = run_script("report", "literal=pp", "openpcdet=pp2", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "| literal | 0 | 15.00 | 10.00 |" in proc.stdout and "| openpcdet | 0 | 17.00 | 12.00 |" in proc.stdout
    run = tmp_path / "run"
    run.mkdir()
    figures = {lv: {"Car": {"3d": {"r11": 2.0 * i, "r40": 1.0 * i}, "bev": {"r11": 3.0 * i, "r40": 2.5 * i}}}
               for i, lv in enumerate(("easy", "moderate", "hard"), start=1)}
    records = [{"kind": "train", "step": 5, "loss": {"total": 1.0}},
               {"kind": "val", "step": 88, "epoch": 2, "metrics": figures, "time_s": 1800.0},
               {"kind": "val", "step": 176, "epoch": 4, "metrics": figures, "time_s": 3600.0}]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    png = tmp_path / "c.png"
    proc = run_script("curves", "a=run", "--plot", str(png), "--markdown", str(tmp_path / "c.md"), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "| a | 4 | 176 | 4.00 | 6.00 | 2.00 | 5.00 | 1.00 |" in proc.stdout  # moderate: 3D R11, BEV R11, 3D R40, BEV R40
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    proc = run_script("curves", "pp", "--plot", str(png), cwd=tmp_path)
    assert proc.returncode == 2 and "no metrics.jsonl" in proc.stderr


def test_report_of_a_folder_without_results_names_it(tmp_path):
    (tmp_path / "empty").mkdir()
    proc = run_script("report", str(tmp_path / "empty"), cwd=tmp_path)
    assert proc.returncode == 2
    assert "empty" in proc.stderr and "no seed_*/result.json" in proc.stderr


@pytest.mark.parametrize("args,message", [
    (["--data-root", "{tmp}/nowhere", "--seeds", "0"], "no radar_6455/ folder"),
    (["--data-root", "{astyx}", "--seeds", "zero"], "--seeds 'zero': expected comma-separated integers"),
])
def test_train_refuses_bad_arguments(tmp_path, args, message):
    (tmp_path / "astyx" / "radar_6455").mkdir(parents=True)
    args = [a.format(tmp=tmp_path, astyx=tmp_path / "astyx") for a in args]
    proc = run_script("train", "--config", "astyx_mvfan", "--out", str(tmp_path / "out"), *args, cwd=tmp_path)
    assert proc.returncode == 2
    assert message in proc.stderr


def test_train_scores_the_final_checkpoint_and_resumes_nothing_twice(tmp_path):
    """End to end on simulated Astyx frames, run from a folder holding a `mvfan/` folder (it must not shadow the package)."""
    sim = tmp_path / "astyx_sim"
    subprocess.run([sys.executable, "-m", "mvfan", "simulate", "--format", "astyx", "--out", str(sim), "--frames", "12",
                    "--seed", "0"], cwd=PROJECT, check=True, capture_output=True)
    out = tmp_path / "mvfan"
    args = ["train", "--config", "astyx_mvfan", "--data-root", str(sim), "--train-split", "train", "--eval-split", "val",
            "--seeds", "0", "--epochs", "1", "--threads", "1", "--num-workers", "0", "--no-progress", "--out", str(out)]
    for o in ASTYX_TINY:
        args += ["--set", o]
    proc = run_script(*args, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads((out / "seed_0" / "result.json").read_text())
    assert result["switches"] == [True, True, True] and result["train_split"] == "train" and result["eval_split"] == "val"
    assert result["threads"] == "1" and result["steps"] > 0 and result["curve"][-1]["step"] == result["steps"]
    # The checkpoint scored afresh gives what the run's own last validation gave.
    assert result["final"]["3d"]["moderate"]["r11"] == pytest.approx(result["final_in_run_moderate_3d_r11"], abs=1e-9)
    # Both protocols: the default and the RPFA-Net pipeline at both overlap sets, as `mvfan evaluate` wrote them.
    rpfa_doc = json.loads((out / "seed_0" / "final_eval_rpfa.json").read_text())
    assert json.loads((out / "seed_0" / "final_eval.json").read_text())["protocol"] == "astyx" and rpfa_doc["protocol"] == "astyx-rpfa"
    assert result["final_rpfa"]["iou_0.5"]["3d"]["hard"]["r40"] == rpfa_doc["hard"]["Car"]["3d"]["r40"]
    assert result["final_rpfa"]["iou_0.7"]["2d"]["easy"]["r11"] == rpfa_doc["easy"]["Car_strict"]["2d"]["r11"]
    assert result["in_run_protocol"] == "astyx"
    assert len(list((out / "seed_0" / "predictions").glob("*.json"))) > 0
    assert (out / "summary.md").is_file() and (out / "curve.png").is_file()
    assert "| MVFAN | 0 |" in (out / "summary.md").read_text()
    again = run_script(*args, cwd=tmp_path)
    assert again.returncode == 0 and "is finished" in again.stdout
    # A result from before the RPFA-Net protocol is scored again from its checkpoint, to the same figures.
    old = {k: v for k, v in result.items() if k != "final_rpfa"}
    (out / "seed_0" / "result.json").write_text(json.dumps({**old, "final_openpcdet_compat": result["final"]}))
    rescored = run_script(*args, cwd=tmp_path)
    assert rescored.returncode == 0 and "scoring its final checkpoint again" in rescored.stdout
    assert json.loads((out / "seed_0" / "result.json").read_text()) == result


def test_diagnose_reports_the_positional_map_recall_and_feature_use(tmp_path):
    sim = tmp_path / "astyx_sim"
    subprocess.run([sys.executable, "-m", "mvfan", "simulate", "--format", "astyx", "--out", str(sim), "--frames", "8",
                    "--seed", "1"], cwd=PROJECT, check=True, capture_output=True)
    run = tmp_path / "run"
    subprocess.run([sys.executable, "-m", "mvfan", "train", "--config", "astyx_mvfan", "--data-root", str(sim), "--out", str(run),
                    "--max-steps", "2", "--no-progress", *[a for o in ASTYX_TINY for a in ("--set", o)]],
                   cwd=PROJECT, check=True, capture_output=True)
    out = tmp_path / "diag.json"
    proc = subprocess.run([sys.executable, str(PROJECT / "benchmarks" / "astyx_diagnose.py"), "--checkpoint",
                           str(run / "checkpoints" / "last.pt"), "--split", "val", "--json", str(out)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    (report,) = json.loads(out.read_text())
    assert report["frames"] > 0 and 0 < report["points"]["foreground_share"] < 1
    assert set(report["points"]["features"]) == {"v_r", "mag"}
    assert 0 <= report["positional_map"]["roc_auc"] <= 1
    assert set(report["attention"]) == {"pm", "fa0", "fa1", "fa2"}
    assert all(0 <= a["above_099"] <= 1 and 0 < a["effective_share"] <= 1 for a in report["attention"].values())
    assert report["boxes"]["gt_objects"] > 0 and 0 <= report["boxes"]["bev_matches"] <= report["boxes"]["gt_objects"]
    removal = report["test_time_feature_removal"]
    assert set(removal) == {"as_is", "v_r_replaced_by_mean", "mag_replaced_by_mean"}
    assert set(removal["as_is"]) == {"moderate.Car.3d.r11", "moderate.Car.3d.r40", "moderate.Car.bev.r11", "moderate.Car.bev.r40"}
    bad = subprocess.run([sys.executable, str(PROJECT / "benchmarks" / "astyx_diagnose.py"), "--checkpoint", str(tmp_path / "none.pt")],
                         cwd=tmp_path, capture_output=True, text=True)
    assert bad.returncode == 2 and "none.pt" in bad.stderr


def test_roc_auc_counts_pairs_with_ties_as_half():
    import numpy as np

    spec = importlib.util.spec_from_file_location("astyx_diagnose", PROJECT / "benchmarks" / "astyx_diagnose.py")
    diag = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(diag)
    rng = np.random.default_rng(0)
    scores = rng.integers(0, 5, 200).astype(float)  # many ties
    positive = rng.random(200) < 0.3
    pos, neg = scores[positive], scores[~positive]
    brute = ((pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()) / (len(pos) * len(neg))
    assert diag.roc_auc(scores, positive) == pytest.approx(brute, abs=1e-12)
    assert np.isnan(diag.roc_auc(scores, np.zeros(200, bool)))


@pytest.mark.parametrize("variant", ["pointpillars", "pp_mv", "pp_fa", "mvfan"])
def test_the_committed_trained_configs_are_the_builtin_ones_with_the_documented_schedule(variant):
    """benchmarks/astyx_configs/ holds what docs/results.md says was trained."""
    from mvfan.config import load_config

    schedule = ["data.train_split=dev_train", "data.val_split=dev_val", "train.epochs=2", "train.batch_size=4",
                "train.precision=bf16", "train.eval_every_epochs=1", "train.precise_bn_batches=4"]
    path = PROJECT / "benchmarks" / "astyx_configs" / f"astyx_{variant}_2ep.yaml"
    assert load_config(str(path)) == load_config(f"astyx_{variant}", schedule)


def test_diagnose_box_errors_match_each_object_to_the_best_scoring_free_detection():
    from mvfan.structures import Boxes3D, Detections, Frame

    spec = importlib.util.spec_from_file_location("astyx_diagnose", PROJECT / "benchmarks" / "astyx_diagnose.py")
    diag = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(diag)
    import math

    import torch

    gt = torch.tensor([[10.0, 0.0, 0.6, 4.0, 1.8, 1.6, 0.0], [20.0, 5.0, 0.6, 4.0, 1.8, 1.6, 0.5]])
    frame = Frame("000001", torch.zeros(0, 5), ("x", "y", "z", "v_r", "mag"), Boxes3D(gt), ("Car", "Car"),
                  torch.tensor([0, 0]), ("Car",), torch.tensor([0, 0]))
    dets = Detections("000001", Boxes3D(torch.tensor([
        [10.0, 0.0, 1.1, 4.0, 1.8, 1.6, 0.0],  # score 0.5: same BEV box, 0.5 m high: BEV IoU 1, 3D IoU 1.1 / 2.1
        [10.1, 0.0, 0.7, 4.0, 1.8, 1.6, 0.1],  # score 0.9: the match of object 0 (best-scoring)
        [20.0, 5.0, 0.6, 4.0, 1.8, 1.6, 0.5 + math.pi],  # flipped: BEV IoU 1, yaw error 180 degrees
        [50.0, 0.0, 0.6, 4.0, 1.8, 1.6, 0.0],  # overlaps nothing
    ])), torch.tensor([0.5, 0.9, 0.3, 0.99]), torch.tensor([0, 0, 0, 0]), ("Car",))
    out = diag.box_errors([frame], [dets])
    assert out["gt_objects"] == 2 and out["bev_matches"] == 2
    # |dz| 0.1 and 0.0; yaw errors 0.1 rad and 180 degrees; both reach 3D IoU 0.5.
    assert out["median_abs_dz_m"] == pytest.approx(0.05, abs=1e-6)
    assert out["median_yaw_error_deg"] == pytest.approx((math.degrees(0.1) + 180.0) / 2, abs=1e-3)
    assert out["share_3d_iou_0.5"] == 1.0
    assert diag.box_errors([frame], [Detections("000001", Boxes3D(torch.zeros(0, 7)), torch.zeros(0), torch.zeros(0, dtype=torch.long), ("Car",))]) \
        == {"gt_objects": 2, "bev_matches": 0}
