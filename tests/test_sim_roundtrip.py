"""Simulator -> loader round trip: the real loaders read back exactly what the simulator made."""

from __future__ import annotations

import numpy as np
import pytest

from mvfan.cli import main
from mvfan.datasets.astyx.loader import AstyxDataset
from mvfan.datasets.vod.loader import VodDataset
from mvfan.sim import simulate_frame, write_dataset


def _compare(ds, fmt: str, seed: int, frames: int, scans: int = 1) -> int:
    """Compare every simulated frame (train and val alike: both live in the same folders)."""
    checked_boxes = 0
    for index in range(frames):
        sim = simulate_frame(fmt, index, seed, scans=scans)
        loaded = ds.load_frame(sim.frame_id)
        assert loaded.feature_names == tuple(sim.feature_names)
        if fmt == "vod":  # binary float32: bit-exact
            np.testing.assert_array_equal(loaded.points.numpy(), sim.points)
        else:  # text: as precise as the digits written
            np.testing.assert_allclose(loaded.points.numpy(), sim.points, rtol=0, atol=1e-5)
        assert loaded.class_names == tuple(sim.class_names)
        assert loaded.occlusion.tolist() == list(sim.occlusion)
        got = loaded.boxes.tensor.double().numpy()
        want = sim.boxes.copy()
        # yaw is compared on the circle: a value at the wrap point may land on either side
        np.testing.assert_allclose(got[:, :6], want[:, :6], atol=1e-4)
        dyaw = np.angle(np.exp(1j * (got[:, 6] - want[:, 6])))
        assert np.all(np.abs(dyaw) < 1e-4)
        checked_boxes += len(want)
    return checked_boxes


@pytest.mark.parametrize("scans", [1, 5])
def test_vod_round_trip(tmp_path, scans):
    write_dataset("vod", tmp_path / "vod", 10, scans=scans, seed=7, progress=False, val_fraction=0.2)
    ids = VodDataset(tmp_path / "vod", "train").frame_ids + VodDataset(tmp_path / "vod", "val").frame_ids
    assert len(ids) == 10
    ds = VodDataset(tmp_path / "vod", "train")
    assert _compare(ds, "vod", 7, 10, scans) > 0


def test_astyx_round_trip(tmp_path):
    write_dataset("astyx", tmp_path / "astyx", 10, seed=3, progress=False)
    ds = AstyxDataset(tmp_path / "astyx", "train")
    assert len(ds) + len(AstyxDataset(tmp_path / "astyx", "val")) == 10
    assert _compare(ds, "astyx", 3, 10) > 0


def test_simulate_command_prints_statistics(tmp_path, capsys):
    assert main(["simulate", "--format", "vod", "--out", str(tmp_path / "d"), "--frames", "5", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "points per frame" in out and "v_r_comp" in out
    assert main(["inspect", "--dataset", "vod", "--root", str(tmp_path / "d"), "--split", "train"]) == 0
    # writing into a non-empty folder needs --overwrite
    assert main(["simulate", "--format", "vod", "--out", str(tmp_path / "d"), "--frames", "5", "--no-progress"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(["simulate", "--format", "astyx", "--out", str(tmp_path / "a"), "--frames", "2", "--scans", "3", "--no-progress"]) == 2
