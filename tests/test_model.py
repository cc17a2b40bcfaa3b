"""The detector end to end: every ablation variant, the grid study, reproducibility, bf16, overfitting."""


import pytest
import torch

from mvfan.config import load_config
from mvfan.data.collate import collate
from mvfan.datasets.build import build_dataset
from mvfan.errors import ConfigError
from mvfan.model import ModelOutput, build_model
from mvfan.model.norm import recompute_batchnorm_stats
from mvfan.ops.iou import bev_iou
from mvfan.sim import write_dataset

VOD_VARIANTS = ["vod_pointpillars", "vod_pp_mv", "vod_pp_mv_nopm", "vod_pp_fa", "vod_mvfan_nopm", "vod_mvfan"]
# A smaller scene and narrower layers keep the suite fast; the wiring is the same as the full configs.
SMALL = [
    "data.point_range_m=[0,-12.8,-3,25.6,12.8,2]", "grid.cylinder_range=[0,0,-3,36.2,pi,2]",
    "grid.cylinder_cell=[36.2,pi/320,0.2]", "model.view_channels=16", "model.pfn_channels=16",
    "model.pm_channels=16", "model.backbone_filters=[16,32,64]", "model.backbone_upsample_filters=[32,32,32]",
    "model.backbone_layer_nums=[1,1,1]",
]
ASTYX_SMALL = [
    "data.point_range_m=[0,-19.84,-3,49.92,19.84,1]", "grid.cylinder_range=[0,0,-3,50.3,pi,1]",
    "grid.cylinder_cell=[50.3,pi/320,0.2]", "model.view_channels=16", "model.pfn_channels=16",
    "model.pm_channels=16", "model.backbone_filters=[16,32,64]", "model.backbone_upsample_filters=[32,32,32]",
    "model.backbone_layer_nums=[1,1,1]",
]


@pytest.fixture(scope="module")
def vod_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim_vod")
    write_dataset("vod", root, 8, seed=0, progress=False)
    return root


@pytest.fixture(scope="module")
def astyx_sim(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim_astyx")
    write_dataset("astyx", root, 4, seed=0, progress=False)
    return root


def make_batch(cfg, root, n=3, empty_index=1):
    ds = build_dataset(cfg, "train", train=False, root=str(root))
    frames = [ds[i] for i in range(n)]
    if empty_index is not None:
        f = frames[empty_index]
        frames[empty_index] = f.replace(points=f.points[:0])
    return collate(frames)


def finite_grads(model):
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    return all(g is None or bool(torch.isfinite(g).all()) for g in grads), sum(g is not None and bool(g.abs().sum() > 0) for g in grads)


@pytest.mark.parametrize("name", VOD_VARIANTS)
def test_every_ablation_variant_trains_with_an_empty_frame(name, vod_root):
    torch.manual_seed(0)
    cfg = load_config(name, SMALL)
    model = build_model(cfg)
    batch = make_batch(cfg, vod_root)
    before = batch.points.points.clone()
    out = model(batch.points)
    assert isinstance(out, ModelOutput)
    assert torch.equal(batch.points.points, before)  # inputs unchanged
    assert out.head.cls_logits.shape[:2] == (3, out.anchors.shape[0])
    assert (out.aux_logits is not None) == cfg.model.positional_map
    loss = model.loss(out, batch)
    for key, value in loss.as_dict().items():
        assert value == value and abs(value) < 1e6, key
    loss.total.backward()
    ok, nonzero = finite_grads(model)
    assert ok and nonzero > 10
    model.eval()
    with torch.no_grad():
        out_eval = model(batch.points)
    assert type(out_eval) is type(out)
    dets = model.decode(out_eval, batch.frame_ids)
    assert [d.frame_id for d in dets] == list(batch.frame_ids)


@pytest.mark.parametrize("name", ["astyx_pointpillars", "astyx_mvfan"])
def test_astyx_variants(name, astyx_sim):
    cfg = load_config(name, ASTYX_SMALL)
    model = build_model(cfg)
    batch = make_batch(cfg, astyx_sim, n=2, empty_index=None)
    loss = model.loss(model(batch.points), batch)
    loss.total.backward()
    assert torch.isfinite(loss.total)


def test_box_losses_are_exactly_zero_without_ground_truth(vod_root):
    cfg = load_config("vod_mvfan", SMALL)
    model = build_model(cfg)
    ds = build_dataset(cfg, "train", train=False, root=str(vod_root))
    frames = [ds[i].select_boxes(torch.zeros(len(ds[i].boxes), dtype=torch.bool)) for i in range(2)]
    batch = collate(frames)
    loss = model.loss(model(batch.points), batch)
    assert loss.loc.item() == 0.0 and loss.dir.item() == 0.0 and loss.dir_cls.item() == 0.0
    assert loss.cls.item() > 0 and torch.isfinite(loss.ax)  # background still trains; L_ax has no foreground


def test_seeded_builds_and_runs_are_reproducible(vod_root):
    cfg = load_config("vod_mvfan", SMALL)
    batch = make_batch(cfg, vod_root)
    losses = []
    for _ in range(2):
        torch.manual_seed(7)
        model = build_model(cfg)
        losses.append(model.loss(model(batch.points), batch).as_dict())
    assert losses[0] == losses[1]


def test_bf16_autocast_on_cpu(vod_root):
    cfg = load_config("vod_mvfan", SMALL)
    model = build_model(cfg)
    batch = make_batch(cfg, vod_root)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(batch.points)
        loss = model.loss(out, batch)
    assert torch.isfinite(loss.total) and loss.total.dtype == torch.float32
    loss.total.backward()
    assert finite_grads(model)[0]
    model.eval()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        dets = model.decode(model(batch.points), batch.frame_ids)
    assert all(bool(torch.isfinite(d.boxes.tensor).all()) for d in dets)


@pytest.mark.parametrize("bev,cyl", [("[0.32,0.32,5]", "[72.4,pi/1600,0.04]"), ("[0.08,0.08,5]", "[72.4,pi/1000,0.0625]")])
def test_grid_study_runs_with_set_alone(bev, cyl, vod_root):
    cfg = load_config("vod_mvfan", [f"grid.bev_cell_m={bev}", f"grid.cylinder_cell={cyl}", "model.view_channels=8",
                                    "model.pfn_channels=8", "model.backbone_filters=[8,8,8]",
                                    "model.backbone_upsample_filters=[8,8,8]", "model.backbone_layer_nums=[0,0,0]"])
    assert cfg.cylinder_grid.shape[1:] in ((1600, 125), (1000, 80))
    model = build_model(cfg)
    batch = make_batch(cfg, vod_root, n=1, empty_index=None)
    with torch.no_grad():
        out = model(batch.points)
    nx, ny, _ = cfg.bev_grid.shape
    assert out.anchors.shape[0] == (nx // 2) * (ny // 2) * 3 * 2


def test_data_only_config_has_no_model():
    with pytest.raises(ConfigError, match="no model section"):
        build_model(load_config("vod"))


def test_a_seeded_mvfan_overfits_a_few_frames(vod_root):
    torch.manual_seed(0)
    cfg = load_config("vod_mvfan", SMALL[:3] + ["model.view_channels=32", "model.pfn_channels=32",
                                                "model.backbone_filters=[32,64,128]", "model.backbone_layer_nums=[1,2,2]",
                                                "model.backbone_upsample_filters=[64,64,64]"])
    model = build_model(cfg)
    batch = make_batch(cfg, vod_root, n=2, empty_index=None)
    assert int((batch.labels >= 0).sum()) >= 2
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.01)
    losses = []
    for _ in range(100):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(batch.points)
        loss = model.loss(out, batch)
        opt.zero_grad()
        loss.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        losses.append(loss.total.item())
    assert losses[-1] < 0.5 * losses[0]
    recompute_batchnorm_stats(model, [batch], lambda m, b: m(b.points))
    model.eval()
    with torch.no_grad():
        dets = model.decode(model(batch.points), batch.frame_ids)
    for b, det in enumerate(dets):
        keep = batch.labels_of(b) >= 0
        gt = batch.boxes_of(b).tensor[keep]
        assert len(det) >= len(gt)
        iou = bev_iou(gt[:, [0, 1, 3, 4, 6]].double(), det.boxes.tensor[:, [0, 1, 3, 4, 6]].double())
        assert bool((iou.max(dim=1).values > 0.5).all()), iou.max(dim=1).values
        # and with the right class
        best = iou.argmax(dim=1)
        assert torch.equal(det.labels[best], batch.labels_of(b)[keep])
