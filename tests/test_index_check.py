"""The start-up check of `mvfan train`: every split frame read once, problems reported in one summary."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mvfan.cli import main
from mvfan.config import load_config
from mvfan.data.inspect import SplitCheckError, summarize_split
from mvfan.datasets import open_dataset
from mvfan.datasets.build import build_checked_dataset
from mvfan.datasets.vod.loader import VodDataset
from mvfan.engine.checkpoint import load_checkpoint
from mvfan.errors import DataFormatError
from mvfan.sim import write_dataset

from support.engine_helpers import TINY, set_args


@pytest.fixture(scope="module")
def flawed_vod(tmp_path_factory) -> Path:
    """20 simulated frames; the train list repeats one id and names frames with a missing, a truncated,
    an empty and an out-of-range point file and one with an empty label file."""
    root = tmp_path_factory.mktemp("flawed_vod")
    write_dataset("vod", root, 20, seed=3, progress=False, val_fraction=0.2)  # 00000-00015 train, 00016-00019 val
    ids = (root / "ImageSets" / "train.txt").read_text().split()
    velodyne = root / "training" / "velodyne"
    (velodyne / "00002.bin").unlink()  # missing
    (velodyne / "00003.bin").write_bytes(b"\0" * 30)  # not a multiple of 28 bytes: unreadable
    (velodyne / "00004.bin").write_bytes(b"")  # no points at all
    far = np.fromfile(velodyne / "00005.bin", dtype="<f4").reshape(-1, 7)
    far[:, 0] += 40.0  # still in the camera view, but all beyond the 25.6 m range
    far.tofile(velodyne / "00005.bin")
    (root / "training" / "label_2" / "00006.txt").write_text("")  # no objects
    (root / "ImageSets" / "train.txt").write_text("\n".join(ids[:8] + ["00001"] + ids[8:]) + "\n")  # 00001 twice, line 9
    return root


def _cfg(*extra: str):
    return load_config("vod_mvfan", TINY + list(extra))


def test_every_problem_of_a_split_is_reported_in_one_error(flawed_vod):
    with pytest.raises(SplitCheckError) as info:
        build_checked_dataset(_cfg(), "train", train=True, root=str(flawed_vod))
    message = str(info.value)
    assert message.splitlines()[0] == f"split 'train' ({flawed_vod / 'ImageSets' / 'train.txt'}): 3 of 17 listed frames cannot be used:"
    assert "1 listed twice: 00001 (line 9, first on line 2)" in message
    assert "1 with missing files: 00002 (no point file velodyne/00002.bin" in message
    assert "1 unreadable: 00003 (" in message and "not a multiple of 28" in message
    assert "train.skip_bad_frames=true (mvfan train --skip-bad-frames) to train on the 14 others" in message
    # Outside the start-up check the loader still stops at the first problem, as before.
    with pytest.raises(DataFormatError, match="listed twice"):
        VodDataset(flawed_vod, "train")


def test_skipping_leaves_out_the_bad_frames_and_keeps_the_empty_ones(flawed_vod):
    ds, check = build_checked_dataset(_cfg(), "train", train=True, root=str(flawed_vod), skip_bad_frames=True)
    assert len(ds) == 14 and ds.frame_ids.count("00001") == 1
    assert not {"00002", "00003"} & set(ds.frame_ids) and {"00004", "00005", "00006"} <= set(ds.frame_ids)
    assert check.bad_frames == ["00002", "00003"] and [f for f, _ in check.duplicates] == ["00001"]
    assert check.without_points == ["00004"]
    assert {"00004", "00005"} <= set(check.without_points_in_range)
    assert "00006" in check.without_labels
    warning = check.format_warnings()
    assert "without points in the range" in warning and "1 of them without any point" in warning and "take part" in warning
    assert check.format_skipped().startswith("split 'train': left out 3 of 17 listed frames (train.skip_bad_frames)")
    assert all(ds[i].frame_id == f for i, f in enumerate(ds.frame_ids))  # the remaining frames load, in order


def test_inspect_counts_the_same_empty_frames(flawed_vod, tmp_path):
    root = tmp_path / "clean"
    shutil.copytree(flawed_vod, root)
    (root / "ImageSets" / "train.txt").write_text("00004\n00005\n00006\n00007\n")
    summary = summarize_split(open_dataset("vod", str(root), "train"), _cfg().data.point_range_m, progress=False)
    _, check = build_checked_dataset(_cfg(), "train", train=False, root=str(root))
    assert summary["frames_without_points"]["examples"] == check.without_points == ["00004"]
    assert summary["frames_without_labels"]["examples"] == check.without_labels


def test_train_stops_with_the_summary_or_skips_when_asked(flawed_vod, tmp_path, capsys):
    common = ["train", "--config", "vod_mvfan", "--data-root", str(flawed_vod), *set_args(TINY), "--max-steps", "2",
              "--no-val", "--no-progress"]
    assert main([*common, "--out", str(tmp_path / "stopped")]) == 2
    err = capsys.readouterr().err
    assert "3 of 17 listed frames cannot be used" in err and "--skip-bad-frames" in err
    assert not (tmp_path / "stopped" / "checkpoints" / "last.pt").exists()

    run = tmp_path / "skipped"
    assert main([*common, "--out", str(run), "--skip-bad-frames"]) == 0
    err = capsys.readouterr().err
    assert "mvfan train: split 'train': left out 3 of 17 listed frames" in err
    assert "without labels (e.g." in err and "they take part as they are" in err
    state = load_checkpoint(run / "checkpoints" / "last.pt")
    assert state["config"]["train"]["skip_bad_frames"] is True
    assert state["dropped_frames"]["train"] == ["00001", "00002", "00003"] and state["step"] == 2
    # --skip-bad-frames is part of the config, which --resume takes from the checkpoint.
    assert main(["train", "--resume", str(run), "--skip-bad-frames"]) == 2
    assert "--skip-bad-frames cannot be combined with it" in capsys.readouterr().err


def test_resume_refuses_when_other_frames_would_be_left_out(flawed_vod, tmp_path, capsys):
    root = tmp_path / "data"
    shutil.copytree(flawed_vod, root)
    run = tmp_path / "run"
    args = ["train", "--config", "vod_mvfan", "--data-root", str(root), *set_args(TINY), "--max-steps", "2", "--no-val",
            "--no-progress", "--skip-bad-frames", "--out", str(run)]
    assert main(args) == 0
    (root / "training" / "velodyne" / "00007.bin").unlink()  # one more frame gone, same step count (max_steps)
    capsys.readouterr()
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2
    assert "the training split's files changed since it was written" in capsys.readouterr().err


def test_astyx_frames_with_missing_files_are_listed(tmp_path):
    root = tmp_path / "astyx"
    write_dataset("astyx", root, 6, seed=0, progress=False, val_fraction=0.0)
    ids = (root / "ImageSets" / "train.txt").read_text().split()
    (root / "calibration" / f"{ids[1]}.json").unlink()
    (root / "groundtruth_obj3d" / f"{ids[4]}.json").write_text("{not json")
    cfg = load_config("astyx_mvfan")
    with pytest.raises(SplitCheckError, match=r"2 of 6 listed frames cannot be used") as info:
        build_checked_dataset(cfg, "train", train=False, root=str(root))
    assert f"1 with missing files: {ids[1]} (missing {root / 'calibration' / ids[1]}.json)" in str(info.value)
    assert f"1 unreadable: {ids[4]} (" in str(info.value) and "invalid JSON" in str(info.value)


def test_missing_frame_error_names_its_line_with_blank_lines_before(tmp_path):
    """The line of a frame with a missing file counts the split file's blank lines too."""
    from mvfan.datasets.build import build_dataset

    write_dataset("vod", tmp_path, 5, seed=0, progress=False, val_fraction=0.0)
    split = tmp_path / "ImageSets" / "train.txt"
    ids = split.read_text().split()
    split.write_text("\n\n\n" + "\n".join(ids) + "\n")
    (tmp_path / "training" / "velodyne" / f"{ids[1]}.bin").unlink()
    with pytest.raises(DataFormatError, match=r"train\.txt, line 5: frame '" + ids[1]):
        build_dataset(load_config("vod_mvfan"), "train", train=False, root=str(tmp_path))
