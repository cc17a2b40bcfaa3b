"""Tests of mvfan.data.collate: offsets with empty frames, per-frame access, mismatches, DataLoader."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from mvfan.data.collate import collate
from mvfan.data.transforms import build_train_transforms
from mvfan.structures import Batch, Boxes3D, Frame

FEATURES = ("x", "y", "z", "rcs", "v_r", "v_r_comp", "time")
CLASSES = ("Car", "Pedestrian", "Cyclist")


def make_frame(frame_id: str, num_points: int, num_boxes: int, seed: int = 0, features=FEATURES, classes=CLASSES) -> Frame:
    gen = torch.Generator().manual_seed(seed)
    points = torch.rand(num_points, len(features), generator=gen) * 20
    boxes = torch.rand(num_boxes, 7, generator=gen) + torch.tensor([5.0, -2.0, -1.0, 1.0, 0.5, 1.0, 0.0])
    labels = torch.arange(num_boxes) % (len(classes) + 1) - 1  # -1, 0, 1, 2, -1, ...
    names = tuple("other" if int(label) < 0 else classes[int(label)] for label in labels)
    return Frame(
        frame_id=frame_id,
        points=points,
        feature_names=features,
        boxes=Boxes3D(boxes),
        class_names=names,
        labels=labels,
        classes=classes,
        occlusion=torch.zeros(num_boxes, dtype=torch.int64),
    )


def check_batch_matches(batch: Batch, frames) -> None:
    assert batch.batch_size == len(frames)
    assert batch.points.batch_size == len(frames)
    assert batch.frame_ids == tuple(f.frame_id for f in frames)
    assert batch.points.feature_names == frames[0].feature_names
    assert batch.classes == frames[0].classes
    for b, frame in enumerate(frames):
        assert torch.equal(batch.points.frame(b), frame.points)
        assert torch.equal(batch.boxes_of(b).tensor, frame.boxes.tensor)
        assert torch.equal(batch.labels_of(b), frame.labels)
    # batch_index agrees with the offsets, and no point is assigned to a missing frame
    index = batch.points.batch_index
    assert index.tolist() == [b for b, f in enumerate(frames) for _ in range(f.num_points)]


@pytest.mark.parametrize(
    "layout",
    [
        [(0, 0), (5, 2), (3, 1)],  # empty first
        [(5, 2), (0, 0), (3, 1)],  # empty middle
        [(5, 2), (3, 1), (0, 0)],  # empty last: OpenPCDet's coords.max() + 1 would say batch 2
        [(0, 0), (0, 0), (0, 0)],  # all empty
        [(4, 0), (0, 3), (2, 2)],  # points without boxes, boxes without points
    ],
    ids=["first", "middle", "last", "all", "mixed"],
)
def test_collate_with_empty_frames(layout):
    frames = [make_frame(f"{i:05d}", n, m, seed=i) for i, (n, m) in enumerate(layout)]
    batch = collate(frames)
    counts = [n for n, _ in layout]
    box_counts = [m for _, m in layout]
    assert batch.batch_size == 3
    assert batch.points.offsets.tolist() == [0] + np.cumsum(counts).tolist()
    assert batch.box_offsets.tolist() == [0] + np.cumsum(box_counts).tolist()
    assert batch.points.num_points_per_frame.tolist() == counts
    assert len(batch.boxes) == sum(box_counts) and batch.labels.numel() == sum(box_counts)
    check_batch_matches(batch, frames)


def test_collate_single_frame():
    frame = make_frame("a", 7, 2)
    batch = collate([frame])
    assert batch.points.offsets.tolist() == [0, 7]
    assert batch.box_offsets.tolist() == [0, 2]
    check_batch_matches(batch, [frame])


def test_collate_accepts_a_tuple_and_keeps_order():
    frames = (make_frame("b", 3, 1, seed=1), make_frame("a", 2, 2, seed=2))
    batch = collate(frames)
    assert batch.frame_ids == ("b", "a")
    check_batch_matches(batch, list(frames))


def test_collate_leaves_inputs_unchanged():
    frames = [make_frame("a", 4, 2, seed=1), make_frame("b", 3, 1, seed=2)]
    before = [(f.points.clone(), f.boxes.tensor.clone(), f.labels.clone()) for f in frames]
    batch = collate(frames)
    batch.points.points.add_(1.0)
    batch.boxes.tensor.add_(1.0)
    for f, (p, b, l) in zip(frames, before):
        assert torch.equal(f.points, p) and torch.equal(f.boxes.tensor, b) and torch.equal(f.labels, l)


def test_collate_empty_list_raises():
    with pytest.raises(ValueError, match="no frames"):
        collate([])


def test_collate_mismatched_features_raise():
    a = make_frame("a", 3, 1)
    b = make_frame("b", 3, 1, features=("x", "y", "z", "v_r", "mag"))
    with pytest.raises(ValueError, match="point features") as info:
        collate([a, b])
    assert "'b'" in str(info.value) and "mag" in str(info.value)


def test_collate_mismatched_feature_order_raises():
    a = make_frame("a", 3, 1)
    swapped = ("x", "y", "z", "v_r", "rcs", "v_r_comp", "time")
    b = make_frame("b", 3, 1, features=swapped)
    with pytest.raises(ValueError, match="point features"):
        collate([a, b])


def test_collate_mismatched_classes_raise():
    a = make_frame("a", 3, 1)
    b = make_frame("b", 3, 1, classes=("Car",))
    with pytest.raises(ValueError, match="classes"):
        collate([a, b])


def test_collate_mismatched_dtype_raises():
    a = make_frame("a", 3, 1)
    b = make_frame("b", 3, 1)
    with pytest.raises(ValueError, match="float64"):
        collate([a, b.replace(points=b.points.double())])


def test_collate_rejects_non_frames():
    with pytest.raises(ValueError, match="expected a Frame"):
        collate([make_frame("a", 3, 1), {"points": torch.zeros(3, 7)}])


class _FrameDataset(Dataset):
    """Frames of varied size, some empty, with the train augmentations and a seed per item."""

    def __init__(self, layout, transforms=None):
        self.layout = layout
        self.transforms = transforms

    def __len__(self):
        return len(self.layout)

    def __getitem__(self, i):
        n, m = self.layout[i]
        frame = make_frame(f"{i:05d}", n, m, seed=i)
        if self.transforms is not None:
            frame = self.transforms(frame, np.random.default_rng([0, i]))
        return frame


LAYOUT = [(5, 2), (0, 0), (8, 3), (3, 0), (0, 1), (6, 2), (2, 2)]


def test_dataloader_with_collate():
    dataset = _FrameDataset(LAYOUT)
    loader = DataLoader(dataset, batch_size=3, shuffle=False, collate_fn=collate)
    batches = list(loader)
    assert [b.batch_size for b in batches] == [3, 3, 1]
    assert sum(b.points.num_points for b in batches) == sum(n for n, _ in LAYOUT)
    for k, batch in enumerate(batches):
        check_batch_matches(batch, [dataset[i] for i in range(3 * k, min(3 * k + 3, len(LAYOUT)))])


def test_dataloader_with_worker_and_augmentations():
    # A worker process pickles the frames and batches; augmentations are seeded per item,
    # so the batches match the ones built in this process.
    transforms = build_train_transforms(point_range_m=(0.0, -25.6, -3.0, 51.2, 25.6, 2.0))
    dataset = _FrameDataset(LAYOUT, transforms)
    loader = DataLoader(dataset, batch_size=4, shuffle=False, collate_fn=collate, num_workers=1)
    batches = list(loader)
    assert [b.batch_size for b in batches] == [4, 3]
    check_batch_matches(batches[0], [dataset[i] for i in range(4)])
    check_batch_matches(batches[1], [dataset[i] for i in range(4, 7)])
