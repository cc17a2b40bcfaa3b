"""Training diagnostics (attention saturation, per-part gradients and updates), feature statistics, adam_onecycle."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mvfan.cli import main
from mvfan.config import load_config
from mvfan.data.statistics import feature_statistics
from mvfan.datasets.build import build_dataset
from mvfan.engine.checkpoint import load_checkpoint
from mvfan.engine.diagnostics import attention_statistics, part_of
from mvfan.engine.logging import read_metrics
from mvfan.errors import ConfigError, MvfanError
from mvfan.model.attention import AttentionRecord
from mvfan.sim import write_dataset

from support.engine_helpers import TINY, set_args


@pytest.fixture(scope="module")
def vod_sim(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sim_vod_diag")
    write_dataset("vod", root, 16, seed=3, progress=False, val_fraction=0.25)  # 12 train, 4 val frames
    return root


def _record(query, key, scale=1.0, offsets=None):
    n = query.shape[0]
    return AttentionRecord(query.float(), key.float(), scale, torch.tensor([0, n]) if offsets is None else offsets)


def test_attention_statistics_of_a_uniform_and_a_hard_map():
    n = 50
    # All logits 0: every weight sigmoid(0) = 0.5, uniform rows, n effective points of n.
    stats, rows = attention_statistics([_record(torch.zeros(n, 4), torch.zeros(n, 4))])
    assert stats["logit_q01"] == stats["logit_q99"] == 0.0 and stats["above_099"] == stats["below_001"] == 0.0
    assert stats["effective_share"] == pytest.approx(1.0) and stats["argmax_changed"] is None and stats["rows"] == n
    # x_ii = 90, x_ij = -10: a hard mask, one effective point per row, its argmax the point itself.
    eye = torch.eye(n)
    stats, rows_hard = attention_statistics([_record(eye * 10.0, eye * 10.0 - 1.0)], previous_argmax=rows)
    assert stats["above_099"] == pytest.approx(1 / n) and stats["below_001"] == pytest.approx((n - 1) / n)
    assert stats["effective_share"] == pytest.approx(1 / n, rel=1e-2) and torch.equal(rows_hard, torch.arange(n))
    assert stats["argmax_changed"] == pytest.approx((n - 1) / n)  # the uniform rows' argmax was point 0
    assert stats["logit_q01"] == -10.0 and stats["logit_q99"] == pytest.approx(90.0)
    # Two frames: rows of each frame see their own frame only; the argmax change is counted against the last call.
    offsets = torch.tensor([0, 20, n])
    keys = torch.randn(n, 4)
    stats_a, rows_a = attention_statistics([_record(keys * 10, keys * 10, offsets=offsets)])
    stats_b, _ = attention_statistics([_record(keys * 10, keys * 10, offsets=offsets)], previous_argmax=rows_a)
    assert stats_b["argmax_changed"] == 0.0 and int(rows_a[:20].max()) < 20 and int(rows_a[20:].max()) < n - 20
    assert 0 < stats_a["effective_share"] < 1


def test_parts_of_the_detectors_parameters():
    assert part_of("bev_view.pfn.linear.weight") == part_of("cyl_view.resnet.0.conv1.weight") == "views"
    assert part_of("pos_map.phi.weight") == "pm" and part_of("radar_backbone.blocks.0.phi.weight") == "fa"
    assert part_of("backbone.blocks.0.0.weight") == "backbone" and part_of("head.conv_cls.weight") == "head"


def test_feature_statistics_are_the_splits_mean_and_std(vod_sim):
    cfg = load_config("vod_mvfan", TINY)
    ds = build_dataset(cfg, "train", train=False, root=str(vod_sim))
    stats = feature_statistics(ds, ["rcs", "v_r"], cfg.data.point_range_m)
    values = torch.cat([ds[i].points for i in range(len(ds))]).double().numpy()
    cols = [cfg.data.point_features.index(n) for n in ("rcs", "v_r")]
    for name, c in zip(("rcs", "v_r"), cols):
        mean, std = stats[name]
        assert mean == pytest.approx(values[:, c].mean(), rel=1e-5, abs=1e-6)
        assert std == pytest.approx(values[:, c].std(), rel=1e-5)


def test_feature_norm_from_train_errors():
    with pytest.raises(ConfigError, match="feature_norm_from_train.*'speed' not in point_features"):
        load_config("astyx_mvfan", ["data.feature_norm_from_train=[speed]"])
    with pytest.raises(ConfigError, match="feature_norm_from_train.*'rcs' is in feature_norm already"):
        load_config("vod_mvfan", ["data.feature_norm_from_train=[rcs]"])


def test_feature_statistics_refuse_a_constant_column(vod_sim, tmp_path):
    cfg = load_config("vod_mvfan", TINY)
    ds = build_dataset(cfg, "train", train=False, root=str(vod_sim))
    ds.frame_ids = ()
    with pytest.raises(MvfanError, match="no point in range"):
        feature_statistics(ds, ["rcs"], cfg.data.point_range_m)


def _train(root: Path, out: Path, extra) -> None:
    args = ["train", "--config", "vod_mvfan", "--data-root", str(root), "--out", str(out),
            *set_args(TINY + ["train.log_every_steps=2"] + extra), "--max-steps", "4", "--no-val", "--no-progress"]
    assert main(args) == 0


def test_diagnostics_are_recorded_and_change_nothing(vod_sim, tmp_path):
    with_probe, without = tmp_path / "probe", tmp_path / "none"
    _train(vod_sim, with_probe, ["train.diagnostics_frames=2", "model.attention_logits=cosine", "model.pm_residual=true"])
    _train(vod_sim, without, ["train.diagnostics_frames=0", "model.attention_logits=cosine", "model.pm_residual=true"])
    a, b = load_checkpoint(with_probe / "checkpoints" / "last.pt"), load_checkpoint(without / "checkpoints" / "last.pt")
    for key, value in a["model"].items():  # weights and BatchNorm statistics alike
        assert torch.equal(value, b["model"][key]), key
    records = read_metrics(with_probe / "metrics.jsonl")
    losses = [r["loss"] for r in records if r["kind"] == "train"]
    assert losses == [r["loss"] for r in read_metrics(without / "metrics.jsonl") if r["kind"] == "train"]
    diag = [r for r in records if r["kind"] == "diag"]
    assert [r["step"] for r in diag] == [2, 4]
    assert set(diag[0]["attention"]) == {"pm", "fa0", "fa1", "fa2"} and "pm_gamma" in diag[0]
    pm = diag[1]["attention"]["pm"]
    assert pm["logit_q01"] <= pm["logit_q50"] <= pm["logit_q99"] and 0 < pm["effective_share"] <= 1
    assert diag[0]["attention"]["pm"]["argmax_changed"] is None and 0 <= pm["argmax_changed"] <= 1
    assert abs(pm["logit_q99"]) <= pm["temperature"] * (1 + 1e-5) and 0.1 <= pm["temperature"] <= 10
    assert set(diag[0]["parts"]) == {"views", "pm", "fa", "backbone", "head"}
    assert all(v["grad_norm"] > 0 and v["update_ratio"] > 0 for v in diag[0]["parts"].values())
    # Without the probe the per-part sizes are still there, the attention is not.
    plain = [r for r in read_metrics(without / "metrics.jsonl") if r["kind"] == "diag"]
    assert [r["step"] for r in plain] == [2, 4] and "attention" not in plain[0]


def test_measured_feature_norm_goes_into_the_run_and_adam_onecycle_uses_beta2_099(vod_sim, tmp_path, capsys):
    run = tmp_path / "run"
    # vod.yaml normalises rcs, v_r and v_r_comp with fixed figures; measure v_r on the training split instead.
    _train(vod_sim, run, ["data.feature_norm={rcs: [-13.0, 14.0]}", "data.feature_norm_from_train=[v_r, v_r_comp]",
                          "train.optimizer=adam_onecycle", "train.diagnostics_frames=0"])
    stored = load_config(run / "config.yaml")
    assert stored.data.feature_norm_from_train == () and set(stored.data.feature_norm) == {"rcs", "v_r", "v_r_comp"}
    cfg = load_config("vod_mvfan", TINY)
    expected = feature_statistics(build_dataset(cfg, "train", train=False, root=str(vod_sim)), ["v_r", "v_r_comp"], cfg.data.point_range_m)
    assert stored.data.feature_norm["v_r"] == expected["v_r"] and stored.data.feature_norm["rcs"] == (-13.0, 14.0)
    state = load_checkpoint(run / "checkpoints" / "last.pt")
    assert state["config"]["data"]["feature_norm"]["v_r_comp"] == list(expected["v_r_comp"])
    assert all(group["betas"][1] == 0.99 for group in state["optimizer"]["param_groups"])
    # The model of the checkpoint normalises with the measured figures.
    from mvfan.engine.checkpoint import checkpoint_config
    from mvfan.model import build_model

    model = build_model(checkpoint_config(state, run / "checkpoints" / "last.pt"))
    i = model.point_features.index("v_r")
    assert float(model.feature_mean[i]) == pytest.approx(expected["v_r"][0]) and float(model.feature_std[i]) == pytest.approx(expected["v_r"][1])
    # Resumed, the run keeps the stored figures (nothing is measured again; config.yaml is written from the checkpoint).
    (run / "config.yaml").unlink()
    capsys.readouterr()
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert "feature normalisation measured" not in capsys.readouterr().err
    assert load_config(run / "config.yaml").data.feature_norm == stored.data.feature_norm
