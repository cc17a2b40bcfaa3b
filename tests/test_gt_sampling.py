"""Ground-truth database sampling (mvfan.data.gt_sampling): the database, the pasting, the config and the pipeline."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import numpy as np
import pytest
import torch

from mvfan.config import builtin_config_names, load_config
from mvfan.data.collate import collate
from mvfan.data.gt_sampling import GtDatabase, GtSampling, build_gt_database
from mvfan.data.transforms import build_train_transforms
from mvfan.datasets.astyx.loader import AstyxDataset
from mvfan.datasets.build import add_gt_sampling, build_checked_dataset, build_dataset
from mvfan.errors import ConfigError
from mvfan.ops.iou import bev_iou
from mvfan.sim import write_dataset
from mvfan.structures import Boxes3D, Frame

PROJECT = Path(__file__).resolve().parents[1]
FEATURES = ("x", "y", "z", "v_r", "mag")
CLASSES = ("Car",)
CAR = (4.0, 1.8, 1.5)


# --------------------------------------------------------------------------- synthetic frames


def points_in(box: Sequence[float], n: int, gen: torch.Generator) -> torch.Tensor:
    """(n, 5) points strictly inside ``box`` with random v_r and mag."""
    b = torch.tensor(box)
    local = (torch.rand(n, 3, generator=gen) - 0.5) * 0.9 * b[3:6]
    cos, sin = torch.cos(b[6]), torch.sin(b[6])
    xyz = torch.stack([local[:, 0] * cos - local[:, 1] * sin, local[:, 0] * sin + local[:, 1] * cos, local[:, 2]], dim=1) + b[0:3]
    return torch.cat([xyz, torch.randn(n, 2, generator=gen)], dim=1)


def make_frame(frame_id: str, objects: Sequence[Tuple[str, Sequence[float], int]], *, clutter: int = 30, seed: int = 0,
               clutter_area: Tuple[float, float, float, float] = (0.0, -40.0, 80.0, 40.0)) -> Frame:
    """A frame with ``(class name, box, points inside)`` objects and ``clutter`` points spread over ``clutter_area``."""
    gen = torch.Generator().manual_seed(seed)
    parts = [points_in(box, n, gen) for _, box, n in objects]
    x0, y0, x1, y1 = clutter_area
    xyz = torch.rand(clutter, 3, generator=gen) * torch.tensor([x1 - x0, y1 - y0, 3.0]) + torch.tensor([x0, y0, -1.5])
    parts.append(torch.cat([xyz, torch.randn(clutter, 2, generator=gen)], dim=1))
    names = tuple(name for name, _, _ in objects)
    return Frame(
        frame_id=frame_id,
        points=torch.cat(parts),
        feature_names=FEATURES,
        boxes=Boxes3D(torch.tensor([list(box) for _, box, _ in objects]).reshape(-1, 7)),
        class_names=names,
        labels=torch.tensor([CLASSES.index(n) if n in CLASSES else -1 for n in names], dtype=torch.int64),
        classes=CLASSES,
        occlusion=torch.tensor([i % 3 for i in range(len(objects))], dtype=torch.int64),
    )


def car(x: float, y: float, yaw: float = 0.3) -> List[float]:
    return [x, y, 0.0, *CAR, yaw]


def grid_frames(n_frames: int = 10) -> List[Frame]:
    """Frames of two cars each, every car at its own place (none overlaps another); car 1 of frame 0 has 3 points."""
    frames = []
    for i in range(n_frames):
        objects = [("Car", car(10 + 6 * i, -12 + 6 * j), 3 if (i, j) == (0, 1) else 8 + i + j) for j in range(2)]
        frames.append(make_frame(f"{i:06d}", objects, seed=i, clutter=20, clutter_area=(0.0, 10.0, 80.0, 40.0)))
    return frames


def scene() -> Frame:
    """Two cars and a pedestrian (not a detection class) away from the grid, clutter over the grid's area."""
    objects = [("Car", car(12, 20), 10), ("Car", car(20, 26), 12), ("Person", [30, 32, 0, 0.6, 0.6, 1.7, 0], 4)]
    return make_frame("scene", objects, seed=99, clutter=400, clutter_area=(5.0, -16.0, 75.0, 0.0))


def clone(frame: Frame) -> Dict[str, torch.Tensor]:
    return {"points": frame.points.clone(), "boxes": frame.boxes.tensor.clone(), "labels": frame.labels.clone(),
            "occlusion": frame.occlusion.clone()}


def same_frame(a: Frame, b: Frame) -> bool:
    return (a.frame_id == b.frame_id and a.class_names == b.class_names and torch.equal(a.points, b.points)
            and torch.equal(a.boxes.tensor, b.boxes.tensor) and torch.equal(a.labels, b.labels)
            and torch.equal(a.occlusion, b.occlusion))


def check_pasted(frame: Frame, out: Frame, db: GtDatabase, chosen: np.ndarray) -> None:
    """Everything a pasted frame must satisfy, given the input frame and the database indices pasted."""
    m, k = len(frame.boxes), len(chosen)
    assert len(out.boxes) == m + k and torch.equal(out.boxes.tensor[:m], frame.boxes.tensor)
    pasted = Boxes3D(torch.from_numpy(db.boxes[chosen]))
    assert torch.equal(out.boxes.tensor[m:], pasted.tensor)  # where they were recorded
    assert out.class_names == frame.class_names + db.class_names(chosen)
    assert out.labels[m:].tolist() == [frame.classes.index(n) for n in db.class_names(chosen)]
    assert out.occlusion[m:].tolist() == db.occlusion[chosen].tolist()
    assert not set(db.frame_ids[chosen].tolist()) & {frame.frame_id}
    # the objects' points, bit for bit, after the scene's points that lie outside every pasted box
    recorded = np.concatenate([db.points_of(int(i)) for i in chosen] or [np.zeros((0, len(db.feature_names)), np.float32)])
    kept = frame.points[~pasted.points_in_boxes(frame.points[:, :3]).any(dim=1)]
    assert out.num_points == len(kept) + len(recorded)
    assert torch.equal(out.points[: len(kept)], kept)
    assert np.array_equal(out.points[len(kept):].numpy().view(np.uint32), recorded.view(np.uint32))
    # no pasted box overlaps another pasted box or a box of the scene (scene boxes may overlap each other)
    iou = bev_iou(out.boxes.tensor[:, [0, 1, 3, 4, 6]].double(), out.boxes.tensor[:, [0, 1, 3, 4, 6]].double())  # (M+k, M+k)
    iou.fill_diagonal_(0)
    if k:
        assert float(iou[m:].max()) == 0.0


# --------------------------------------------------------------------------- the database


def test_database_holds_each_objects_box_points_and_frame():
    frames = grid_frames()
    db = build_gt_database(frames, classes=("Car",), min_points=5)
    assert len(db) == 19 and db.feature_names == FEATURES and db.classes == ("Car",)
    assert db.points.dtype == np.float32 and db.boxes.dtype == np.float32
    k = 0
    for frame in frames:
        inside = frame.boxes.points_in_boxes(frame.points[:, :3])  # (N, 2)
        for j in range(2):
            if int(inside[:, j].sum()) < 5:
                continue
            assert db.frame_ids[k] == frame.frame_id and db.occlusion[k] == int(frame.occlusion[j])
            assert np.array_equal(db.boxes[k], frame.boxes.tensor[j].numpy())
            assert np.array_equal(db.points_of(k), frame.points[inside[:, j]].numpy())  # every column as measured
            k += 1
    assert k == len(db) and "19 Car objects" in db.summary()


def test_min_points_leaves_sparse_objects_out():
    frames = grid_frames()
    assert len(build_gt_database(frames, classes=("Car",), min_points=3)) == 20
    assert len(build_gt_database(frames, classes=("Car",), min_points=4)) == 19
    assert len(build_gt_database(frames, classes=("Car",), min_points=0)) == 20
    assert len(build_gt_database([scene()], classes=("Car",), min_points=1)) == 2  # the Person is not sampled
    assert len(build_gt_database([], classes=("Car",), min_points=1)) == 0


def test_database_refuses_frames_with_other_columns():
    other = make_frame("x", [("Car", car(10, 0), 6)]).replace(feature_names=("x", "y", "z", "v_r", "rcs"))
    with pytest.raises(ValueError, match="point columns"):
        build_gt_database([grid_frames(1)[0], other], classes=("Car",), min_points=1)


# --------------------------------------------------------------------------- pasting


def test_count_reaches_the_target_when_the_database_is_big_enough():
    db = build_gt_database(grid_frames(), classes=("Car",), min_points=1)
    frame = scene()
    out, chosen = GtSampling(db, num_per_scene=15).apply(frame, np.random.default_rng(0))
    assert len(chosen) == 13 and out.class_names.count("Car") == 15 and len(set(chosen.tolist())) == 13
    check_pasted(frame, out, db, chosen)
    out, chosen = GtSampling(db, num_per_scene=40).apply(frame, np.random.default_rng(0))
    assert sorted(chosen.tolist()) == list(range(20)) and out.class_names.count("Car") == 22
    check_pasted(frame, out, db, chosen)


def test_scene_points_inside_pasted_boxes_are_removed():
    db = build_gt_database(grid_frames(), classes=("Car",), min_points=1)
    frame = scene()
    out, chosen = GtSampling(db, num_per_scene=40).apply(frame, np.random.default_rng(1))
    pasted = Boxes3D(torch.from_numpy(db.boxes[chosen]))
    covered = pasted.points_in_boxes(frame.points[:, :3]).any(dim=1)
    assert int(covered.sum()) > 10  # the clutter lies over the grid: some of it had to go
    assert out.num_points == frame.num_points - int(covered.sum()) + int(db.offsets[-1])
    check_pasted(frame, out, db, chosen)


def test_candidates_overlapping_the_scene_or_each_other_are_dropped():
    frame = scene()
    source = make_frame("other", [
        ("Car", car(12.5, 20.3, 1.0), 6),  # on a scene car
        ("Car", car(30, 32.5, 0.0), 6),  # on the scene's Person, a class not sampled
        ("Car", car(50, 10), 6), ("Car", car(51, 10.5), 6),  # on each other
        ("Car", car(24, 20, 0.0), 6),  # touches nothing: the scene car at (20, 26) is 6 m away
    ])
    db = build_gt_database([source], classes=("Car",), min_points=1)
    for seed in range(8):
        out, chosen = GtSampling(db, num_per_scene=20).apply(frame, np.random.default_rng(seed))
        assert 4 in chosen.tolist() and len(chosen) == 2 and ({2, 3} & set(chosen.tolist()))
        check_pasted(frame, out, db, chosen)


def test_objects_of_the_frame_itself_are_never_pasted():
    frames = grid_frames(2)
    db = build_gt_database(frames, classes=("Car",), min_points=1)
    own = frames[0].replace(boxes=Boxes3D.empty(), class_names=(), labels=torch.zeros(0), occlusion=torch.zeros(0))
    out, chosen = GtSampling(db, num_per_scene=15).apply(own, np.random.default_rng(0))
    assert set(db.frame_ids[chosen].tolist()) == {frames[1].frame_id} and len(chosen) == 2


def test_same_seed_same_frame_and_the_input_is_left_unchanged():
    db = build_gt_database(grid_frames(), classes=("Car",), min_points=1)
    frame = scene()
    before = clone(frame)
    before_db = db.points.copy()
    sampling = GtSampling(db, num_per_scene=15)
    a, b = sampling(frame, np.random.default_rng(7)), sampling(frame, np.random.default_rng(7))
    assert same_frame(a, b) and not same_frame(a, sampling(frame, np.random.default_rng(8)))
    a.points[:] = 0  # the output shares no memory with the input or the database
    for key, value in before.items():
        assert torch.equal(getattr(frame, key) if key != "boxes" else frame.boxes.tensor, value), key
    assert np.array_equal(db.points, before_db)


def test_full_frames_empty_databases_unlabelled_frames_and_prob_zero_pass_through():
    db = build_gt_database(grid_frames(), classes=("Car",), min_points=1)
    frame = scene()
    assert GtSampling(db, num_per_scene=2)(frame, np.random.default_rng(0)) is frame  # two cars already
    assert GtSampling(db, prob=0.0)(frame, np.random.default_rng(0)) is frame
    assert GtSampling(build_gt_database([], classes=("Car",), min_points=1))(frame, np.random.default_rng(0)) is frame
    assert GtSampling(db)(frame.replace(has_labels=False), np.random.default_rng(0)).num_points == frame.num_points
    with pytest.raises(ValueError, match="point columns"):
        GtSampling(db)(frame.replace(feature_names=("x", "y", "z", "v_r", "rcs")), np.random.default_rng(0))
    with pytest.raises(ValueError, match="num_per_scene"):
        GtSampling(db, num_per_scene=0)
    with pytest.raises(ValueError, match="prob"):
        GtSampling(db, prob=1.5)


def test_a_frame_without_points_gets_the_objects():
    db = build_gt_database(grid_frames(), classes=("Car",), min_points=1)
    frame = make_frame("empty", [], clutter=0)
    out, chosen = GtSampling(db, num_per_scene=5).apply(frame, np.random.default_rng(0))
    assert len(chosen) == 5 and out.num_points == sum(len(db.points_of(int(i))) for i in chosen)
    check_pasted(frame, out, db, chosen)


# --------------------------------------------------------------------------- config


@pytest.mark.parametrize("override, expected", [
    ("augment.gt_sampling_num=0", r"augment.gt_sampling_num: must be >= 1"),
    ("augment.gt_sampling_min_points=-1", r"augment.gt_sampling_min_points: must be >= 0"),
    ("augment.gt_sampling_prob=1.5", r"augment.gt_sampling_prob: must be in \[0, 1\]"),
    ("augment.gt_sampling_classes=[]", r"augment.gt_sampling_classes: needs at least one class"),
    ("augment.gt_sampling_classes=[Car, Car]", r"augment.gt_sampling_classes: duplicate names \['Car'\]"),
])
def test_config_field_errors(override, expected):
    with pytest.raises(ConfigError, match=expected):
        load_config("astyx", [override])


def test_sampled_classes_must_be_detection_classes_when_on():
    with pytest.raises(ConfigError, match=r"augment.gt_sampling_classes: \['Person'\] not in data.classes \['Car'\]"):
        load_config("astyx", ["augment.gt_sampling=true", "augment.gt_sampling_classes=[Car, Person]"])
    assert load_config("astyx", ["augment.gt_sampling_classes=[Person]"]).augment.gt_sampling_classes == ("Person",)  # off: unused
    cfg = load_config("vod", ["augment.gt_sampling=true", "augment.gt_sampling_classes=[Car, Cyclist]"])
    assert cfg.augment.gt_sampling_classes == ("Car", "Cyclist")


def test_every_builtin_config_leaves_it_off_and_the_dbs_benchmark_config_turns_it_on():
    for name in builtin_config_names():
        a = load_config(name).augment
        assert not a.gt_sampling and (a.gt_sampling_classes, a.gt_sampling_num, a.gt_sampling_min_points) == (("Car",), 15, 5), name
    configs = PROJECT / "benchmarks" / "astyx_configs"
    assert load_config(str(configs / "astyx_pointpillars_2ep_dbs.yaml")) == load_config(
        str(configs / "astyx_pointpillars_2ep.yaml"), ["augment.gt_sampling=true"])


# --------------------------------------------------------------------------- the training pipeline


@pytest.fixture(scope="module")
def sim_astyx(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sim_astyx")
    write_dataset("astyx", root, 12, seed=1, progress=False, val_fraction=0.25)  # 9 train frames, 3 val
    return root


def test_disabled_leaves_the_pipeline_as_it_was(sim_astyx):
    cfg = load_config("astyx_pointpillars")
    a = cfg.augment
    plain = build_train_transforms(point_range_m=cfg.data.point_range_m, flip_y_prob=a.flip_y_prob, scale_range=a.scale_range,
                                   shuffle_points=a.shuffle_points)
    ds = build_dataset(cfg, "train", train=True, root=str(sim_astyx))
    assert ds.transforms == plain and not any(isinstance(t, GtSampling) for t in ds.transforms.transforms)
    on = build_dataset(load_config("astyx_pointpillars", ["augment.gt_sampling=true"]), "train", train=True, root=str(sim_astyx))
    first, *rest = on.transforms.transforms
    assert isinstance(first, GtSampling) and tuple(rest) == plain.transforms  # first, before flip, scale and crop
    evaluation = build_dataset(load_config("astyx_pointpillars", ["augment.gt_sampling=true"]), "val", train=False, root=str(sim_astyx))
    assert not any(isinstance(t, GtSampling) for t in evaluation.transforms.transforms)


def test_training_dataset_samples_from_its_own_frames(sim_astyx):
    cfg = load_config("astyx_pointpillars", ["augment.gt_sampling=true", "augment.gt_sampling_min_points=3"])
    ds, _ = build_checked_dataset(cfg, "train", train=True, root=str(sim_astyx), seed=4)
    sampling = ds.transforms.transforms[0]
    db = sampling.database
    assert sampling.num_per_scene == 15 and db.classes == ("Car",) and set(db.frame_ids.tolist()) <= set(ds.frame_ids)
    assert len(db) > 20 and all(len(db.points_of(k)) >= 3 for k in range(len(db)))
    pasted_any = False
    for i, frame_id in enumerate(ds.frame_ids):
        frame = ds.load_frame(frame_id)
        out, chosen = sampling.apply(frame, np.random.default_rng(i))
        check_pasted(frame, out, db, chosen)
        pasted_any |= len(chosen) > 0
        assert out.class_names.count("Car") <= max(15, frame.class_names.count("Car"))
    assert pasted_any
    a, b = ds[0], ds[0]  # the whole pipeline, seeded per frame and epoch
    assert same_frame(a, b)


def test_sampling_dataset_pickles_and_runs_in_dataloader_workers(sim_astyx):
    cfg = load_config("astyx_pointpillars", ["augment.gt_sampling=true"])
    ds = build_dataset(cfg, "train", train=True, root=str(sim_astyx), seed=2)
    copy = pickle.loads(pickle.dumps(ds))
    assert same_frame(copy[1], ds[1]) and len(copy.transforms.transforms[0].database) == len(ds.transforms.transforms[0].database)
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate, num_workers=1)
    batch = next(iter(loader))
    expected = collate([ds[0], ds[1]])
    assert torch.equal(batch.points.points, expected.points.points) and torch.equal(batch.boxes.tensor, expected.boxes.tensor)


def test_real_astyx_database_from_twenty_frames(astyx_root):
    cfg = load_config("astyx_pointpillars", ["augment.gt_sampling=true"])
    ds = AstyxDataset(astyx_root, "dev_train", classes=cfg.data.classes, point_features=cfg.data.point_features)
    ds.frame_ids = ds.frame_ids[:20]
    db = add_gt_sampling(ds, cfg)
    assert len(db) > 0 and set(db.frame_ids.tolist()) <= set(ds.frame_ids)
    assert all(len(db.points_of(k)) >= 5 for k in range(len(db)))
    sampling = ds.transforms.transforms[0]
    pasted = 0
    for i, frame_id in enumerate(ds.frame_ids):  # the first frames hold 15 to 22 cars already: nothing to paste there
        frame = ds.load_frame(frame_id)
        out, chosen = sampling.apply(frame, np.random.default_rng(i))
        check_pasted(frame, out, db, chosen)
        pasted += len(chosen)
        assert len(chosen) <= max(0, 15 - frame.class_names.count("Car"))
    assert pasted > 0 and ds[len(ds) - 1].num_points > 0
