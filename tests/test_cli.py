"""The `mvfan` command line: help, inspect, config, and errors as one line with status 2."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from mvfan.cli import main
from mvfan.config import load_config


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_help_explains_each_subcommand(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    for name in ("simulate", "inspect", "configs", "config"):
        assert f"  {name} " in out
    for name in ("simulate", "inspect", "configs", "config"):
        with pytest.raises(SystemExit):
            main([name, "--help"])
        assert "usage: mvfan " + name in capsys.readouterr().out


def test_python_dash_m_and_error_exit_status(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "mvfan", "inspect", "--dataset", "vod", "--root", str(tmp_path / "missing")],
        capture_output=True, text=True,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.startswith("mvfan inspect: error: ") and "not a VoD root" in proc.stderr
    assert proc.stderr.count("\n") == 1


def test_inspect_split_summary(capsys, vod_root):
    code, out, _ = run(capsys, "inspect", "--dataset", "vod", "--root", str(vod_root), "--split", "train", "--json")
    assert code == 0
    summary = json.loads(out)
    assert summary["frames"] == 2
    assert summary["objects_per_class"] == {"Car": 1}
    assert summary["frames_without_points"] == {"count": 1, "examples": ["00003"]}
    assert summary["frames_without_labels"] == {"count": 1, "examples": ["00003"]}
    assert summary["points_per_frame"]["max"] == 40.0
    assert list(summary["point_features"]) == ["x", "y", "z", "rcs", "v_r", "v_r_comp", "time"]
    x = summary["point_features"]["x"]
    assert 0 <= x["min"] <= x["mean"] <= x["max"] <= 50
    code, text, _ = run(capsys, "inspect", "--dataset", "vod", "--root", str(vod_root))
    assert code == 0 and "2 frames" in text and "Car 1" in text and "frames without points: 1 (e.g. 00003)" in text


def test_inspect_one_frame(capsys, vod_root):
    code, out, _ = run(capsys, "inspect", "--dataset", "vod", "--root", str(vod_root), "--frame", "00001", "--json")
    frame = json.loads(out)
    assert code == 0 and frame["num_points"] == 40 and len(frame["points"]) == 40
    (box,) = frame["boxes"]
    assert box["class"] == "Car" and len(box["box"]) == 7
    # label: camera bottom centre (1.0, 1.5, 15.0), ry -1.57; the camera sits 1.44 m ahead of the radar -> x about 13.5, yaw about 0
    assert box["box"][0] == pytest.approx(13.5, abs=0.1) and abs(box["box"][6]) < 0.01
    code, _, err = run(capsys, "inspect", "--dataset", "vod", "--root", str(vod_root), "--frame", "99999")
    assert code == 2 and "'99999' is not in split 'train'" in err


def test_inspect_astyx(capsys, astyx_root):
    code, out, _ = run(capsys, "inspect", "--dataset", "astyx", "--root", str(astyx_root), "--split", "dev_val", "--json")
    summary = json.loads(out)
    assert code == 0 and summary["frames"] == 57 and summary["feature_names"] == ["x", "y", "z", "v_r", "mag"]


def test_config_prints_a_reloadable_config(capsys, tmp_path):
    code, out, _ = run(capsys, "config", "vod", "--set", "grid.bev_cell_m=[0.32,0.32,5]")
    assert code == 0
    path = tmp_path / "resolved.yaml"
    path.write_text(out)
    cfg = load_config(path)
    assert cfg.bev_grid.shape == (160, 160, 1)
    assert cfg == load_config("vod", ["grid.bev_cell_m=[0.32,0.32,5]"])
    code, _, err = run(capsys, "config", "vod", "--set", "grid.nope=1")
    assert code == 2 and "valid keys in grid" in err
    code, out, _ = run(capsys, "configs")
    assert code == 0 and out.splitlines()[0].startswith("astyx ")
