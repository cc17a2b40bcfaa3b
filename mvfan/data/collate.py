"""Collate frames into a :class:`Batch`: packed points, boxes frame by frame, empty frames kept.

Works as ``torch.utils.data.DataLoader(dataset, collate_fn=collate)``. The batch size is
the number of frames given, never guessed from the data, so a frame with no points or no
boxes (first, middle or last) keeps its place.
"""

from __future__ import annotations

from typing import Sequence

import torch

from mvfan.structures import Batch, Boxes3D, Frame, PointBatch


def _check_agree(frames: Sequence[Frame]) -> None:
    first = frames[0]
    for i, frame in enumerate(frames):
        if not isinstance(frame, Frame):
            raise ValueError(f"collate: item {i} is a {type(frame).__name__}, expected a Frame")
        if frame.feature_names != first.feature_names:
            raise ValueError(
                f"collate: frame {frame.frame_id!r} (item {i}) has point features {frame.feature_names}, "
                f"but frame {first.frame_id!r} (item 0) has {first.feature_names}"
            )
        if frame.classes != first.classes:
            raise ValueError(
                f"collate: frame {frame.frame_id!r} (item {i}) has classes {frame.classes}, "
                f"but frame {first.frame_id!r} (item 0) has {first.classes}"
            )
        if frame.points.dtype != first.points.dtype:
            raise ValueError(
                f"collate: frame {frame.frame_id!r} (item {i}) has {frame.points.dtype} points, "
                f"but frame {first.frame_id!r} (item 0) has {first.points.dtype}"
            )


def collate(frames: Sequence[Frame]) -> Batch:
    """Pack B frames into one :class:`Batch`.

    Args:
        frames: B >= 1 frames with the same ``feature_names``, ``classes`` and point dtype.
            Any of them may have zero points and/or zero boxes.

    Returns:
        A Batch whose ``points.offsets`` and ``box_offsets`` are (B+1,) int64 and whose
        frame b holds exactly frame b's points, boxes and labels, in their original order.

    Raises:
        ValueError: when ``frames`` is empty or the frames disagree on features, classes or dtype.
    """
    frames = list(frames)
    if not frames:
        raise ValueError("collate: got no frames; a batch needs at least one")
    _check_agree(frames)
    points = PointBatch.from_frames([f.points for f in frames], frames[0].feature_names)
    counts = torch.tensor([len(f.boxes) for f in frames], dtype=torch.int64)  # (B,)
    box_offsets = torch.zeros(len(frames) + 1, dtype=torch.int64)  # (B+1,)
    box_offsets[1:] = torch.cumsum(counts, 0)
    boxes = Boxes3D.cat([f.boxes for f in frames])
    labels = torch.cat([f.labels.to(boxes.tensor.device) for f in frames])  # (M,)
    return Batch(
        frame_ids=tuple(f.frame_id for f in frames),
        points=points,
        boxes=boxes,
        box_offsets=box_offsets,
        labels=labels,
        classes=frames[0].classes,
    )
