"""BEV backbone, anchors, box coding, target assignment, head, losses and decoding."""

from __future__ import annotations

import math

import pytest
import torch

from mvfan.model.anchor_head import AnchorHead, HeadOutput
from mvfan.model.anchors import AnchorGenerator
from mvfan.model.assigner import assign_batch, assign_targets, nearest_bev_iou
from mvfan.model.bev_backbone import BevBackbone
from mvfan.model.box_coder import ResidualCoder, apply_direction, direction_target
from mvfan.model.losses import anchor_head_loss, sigmoid_focal_loss
from mvfan.structures import Batch, Boxes3D, GridSpec, PointBatch, wrap_angle

CAR, PED = (3.9, 1.6, 1.56), (0.8, 0.6, 1.73)
MATCHED, UNMATCHED = (0.60, 0.50), (0.45, 0.35)


def small_grid() -> GridSpec:
    # 8 x 8 cells of 0.5 m: x in [0, 4), y in [-2, 2)
    return GridSpec(lower=(0.0, -2.0, -3.0), upper=(4.0, 2.0, 2.0), cell_size=(0.5, 0.5, 5.0))


def car_anchor(x: float, y: float = 0.0, yaw: float = 0.0) -> list:
    return [x, y, -1.0, *CAR, yaw]


def assign(anchors, classes, gt, labels):
    return assign_targets(
        anchors=torch.tensor(anchors, dtype=torch.float32),
        anchor_classes=torch.tensor(classes, dtype=torch.int64),
        gt_boxes=torch.tensor(gt, dtype=torch.float32).reshape(-1, 7),
        gt_labels=torch.tensor(labels, dtype=torch.int64),
        matched_thresholds=MATCHED,
        unmatched_thresholds=UNMATCHED,
    )


# --------------------------------------------------------------------------- anchors


def test_anchor_count_layout_and_centres():
    gen = AnchorGenerator(grid=small_grid(), feature_stride=2, sizes=[CAR, PED], z_centres=[-1.0, -0.5])
    assert gen.feature_hw == (4, 4) and gen.num_anchors_per_location == 4
    anchors = gen.anchors((4, 4))
    classes = gen.anchor_classes((4, 4))
    assert anchors.shape == (4 * 4 * 4, 7) and anchors.dtype == torch.float32
    assert classes.tolist()[:8] == [0, 0, 1, 1, 0, 0, 1, 1]
    grid = anchors.reshape(4, 4, 2, 2, 7)  # (row = x, col = y, class, rotation, 7)
    assert torch.allclose(grid[:, 0, 0, 0, 0], torch.tensor([0.5, 1.5, 2.5, 3.5]))  # x cell = 1 m (0.5 m x 2)
    assert torch.allclose(grid[0, :, 0, 0, 1], torch.tensor([-1.5, -0.5, 0.5, 1.5]))
    assert torch.allclose(grid[2, 3, 1, 1], torch.tensor([2.5, 1.5, -0.5, *PED, math.pi / 2]))
    assert torch.allclose(grid[1, 2, 0, 0], torch.tensor([1.5, 0.5, -1.0, *CAR, 0.0]))
    assert torch.equal(anchors.reshape(4, 4, 4, 7)[3, 1, :, 6], torch.tensor([0.0, math.pi / 2] * 2))


def test_anchor_feature_size_checked_and_rounded_up():
    grid = GridSpec(lower=(0.0, 0.0, -3.0), upper=(4.5, 3.0, 2.0), cell_size=(0.5, 0.5, 5.0))  # 9 x 6 cells
    gen = AnchorGenerator(grid=grid, feature_stride=2, sizes=[CAR], z_centres=[-1.0], rotations=(0.0,))
    assert gen.feature_hw == (5, 3)
    assert gen.anchors((5, 3), dtype=torch.float64).dtype == torch.float64
    with pytest.raises(ValueError, match="does not match"):
        gen.anchors((4, 3))
    with pytest.raises(ValueError, match="z_centres"):
        AnchorGenerator(grid=grid, feature_stride=2, sizes=[CAR, PED], z_centres=[-1.0])


# --------------------------------------------------------------------------- box coding


def test_box_coder_matches_formula_and_round_trips():
    coder = ResidualCoder()
    anchor = torch.tensor([[10.0, 2.0, -1.0, 3.9, 1.6, 1.56, math.pi / 2]])
    gt = torch.tensor([[11.0, 1.0, -0.5, 4.2, 1.8, 1.5, -3.0]])
    d = math.hypot(3.9, 1.6)
    expected = [1.0 / d, -1.0 / d, 0.5 / 1.56, math.log(4.2 / 3.9), math.log(1.8 / 1.6), math.log(1.5 / 1.56), -3.0 - math.pi / 2]
    assert torch.allclose(coder.encode(gt, anchor), torch.tensor([expected]), atol=1e-6)

    g = torch.Generator().manual_seed(0)
    n = 2000
    centres = torch.rand(n, 3, generator=g) * torch.tensor([51.2, 51.2, 5.0]) - torch.tensor([0.0, 25.6, 3.0])
    sizes = torch.rand(n, 3, generator=g) * 4.5 + 0.3
    yaws = torch.cat([torch.rand(n - 6, generator=g) * 2 * math.pi - math.pi, torch.tensor([math.pi, -math.pi + 1e-6, math.pi - 1e-6, 0.0, math.pi / 2, -math.pi / 2])])
    boxes = torch.cat([centres, sizes, yaws[:, None]], dim=1)
    anchors = torch.cat([centres + torch.randn(n, 3, generator=g), torch.tensor([CAR]).expand(n, 3), (torch.rand(n, 1, generator=g) > 0.5) * (math.pi / 2)], dim=1)
    back = coder.decode(coder.encode(boxes, anchors), anchors)
    assert torch.allclose(back[:, :6], boxes[:, :6], atol=1e-5, rtol=1e-5)
    assert torch.allclose(wrap_angle(back[:, 6] - boxes[:, 6]), torch.zeros(n), atol=1e-5)


def test_direction_bins_resolve_the_half_turn():
    g = torch.Generator().manual_seed(1)
    yaw_gt = torch.rand(500, generator=g) * 2 * math.pi - math.pi
    assert direction_target(torch.tensor([0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4])).tolist() == [1, 0, 0, 1, 0]
    flips = torch.randint(-2, 3, (500,), generator=g).float() * math.pi
    yaw_pred = yaw_gt + flips + 1e-3  # the sine cannot tell these apart
    fixed = apply_direction(yaw_pred, direction_target(yaw_gt))
    assert torch.allclose(wrap_angle(fixed - yaw_gt), torch.full((500,), 1e-3), atol=1e-4)


# --------------------------------------------------------------------------- assignment


def test_nearest_bev_iou_folds_rotation():
    a = torch.tensor([car_anchor(0.0)])
    b = torch.tensor([[0.0, 0.0, 5.0, 1.6, 3.9, 1.0, math.pi / 2], [0.0, 0.0, 0.0, *CAR, math.pi - 0.1], car_anchor(1.3)])
    iou = nearest_bev_iou(a, b)
    assert torch.allclose(iou, torch.tensor([[1.0, 1.0, (3.9 - 1.3) / (3.9 + 1.3)]]), atol=1e-6)


def test_assign_exact_best_and_ignore_band():
    anchors = [car_anchor(0.0), car_anchor(0.0, yaw=math.pi / 2), car_anchor(1.3), car_anchor(20.0)]
    r = assign(anchors, [0, 0, 0, 0], [car_anchor(0.0)], [0])
    # exact -> positive; rotated anchor IoU 0.26 -> background; IoU 0.5 -> ignored; far -> background
    assert r.cls_target.tolist() == [1, 0, -1, 0]
    assert r.positive.tolist() == [True, False, False, False]
    assert r.matched_gt.tolist() == [0, -1, -1, -1]
    assert torch.equal(r.matched_boxes[0], torch.tensor(car_anchor(0.0))) and not r.matched_boxes[1:].any()


def test_assign_gt_far_from_anchors_takes_its_best_anchor():
    anchors = [car_anchor(0.0), car_anchor(10.0), car_anchor(30.0)]
    r = assign(anchors, [0, 0, 0], [car_anchor(3.5), car_anchor(50.0)], [0, 0])  # IoU 0.05 with anchor 0; none for the 2nd
    assert r.cls_target.tolist() == [1, 0, 0]
    assert r.matched_gt.tolist() == [0, -1, -1]


def test_assign_classes_separate_and_other_class_ignored():
    anchors = [car_anchor(0.0), [0.0, 0.0, -1.0, *PED, 0.0], car_anchor(10.0)]
    classes = [0, 1, 0]
    # a pedestrian on the car anchor, and an "other class" box (-1) exactly on anchor 2
    r = assign(anchors, classes, [[0.0, 0.0, -1.0, *PED, 0.0], car_anchor(10.0)], [1, -1])
    assert r.cls_target.tolist() == [0, 2, 0]
    assert r.matched_gt.tolist() == [-1, 0, -1]


def test_assign_zero_gt_and_zero_anchors():
    r = assign([car_anchor(0.0), car_anchor(5.0)], [0, 0], [], [])
    assert r.cls_target.tolist() == [0, 0] and r.matched_gt.tolist() == [-1, -1] and r.num_positive == 0
    empty = assign_targets(
        anchors=torch.zeros(0, 7), anchor_classes=torch.zeros(0, dtype=torch.int64), gt_boxes=torch.tensor([car_anchor(0.0)]),
        gt_labels=torch.tensor([0]), matched_thresholds=MATCHED, unmatched_thresholds=UNMATCHED,
    )
    assert empty.cls_target.shape == (0,) and empty.matched_boxes.shape == (0, 7)


def make_batch(boxes_per_frame, labels_per_frame) -> Batch:
    n = len(boxes_per_frame)
    counts = [len(b) for b in boxes_per_frame]
    offsets = [0]
    for c in counts:
        offsets.append(offsets[-1] + c)
    flat = [box for frame in boxes_per_frame for box in frame]
    return Batch(
        frame_ids=tuple(f"{i:05d}" for i in range(n)),
        points=PointBatch.from_frames([torch.zeros(0, 3)] * n, ("x", "y", "z")),
        boxes=Boxes3D(torch.tensor(flat, dtype=torch.float32).reshape(-1, 7)),
        box_offsets=offsets,
        labels=[label for frame in labels_per_frame for label in frame],
        classes=("Car", "Pedestrian"),
    )


def grid_setup():
    gen = AnchorGenerator(grid=small_grid(), feature_stride=2, sizes=[CAR, PED], z_centres=[-1.0, -0.5])
    return gen, gen.anchors((4, 4)), gen.anchor_classes((4, 4))


def test_assign_batch_stacks_frames_with_an_empty_frame():
    gen, anchors, classes = grid_setup()
    gt = [[1.5, 0.5, -1.0, *CAR, 0.2], [2.5, -1.5, -0.5, *PED, 1.0]]
    batch = make_batch([gt, []], [[0, 1], []])
    t = assign_batch(anchors=anchors, anchor_classes=classes, batch=batch, matched_thresholds=MATCHED, unmatched_thresholds=UNMATCHED)
    assert t.cls_target.shape == (2, anchors.shape[0]) and t.matched_boxes.shape == (2, anchors.shape[0], 7)
    assert bool((t.cls_target[1] == 0).all())
    car_index = (1 * 4 + 2) * 4 + 0  # row 1, col 2, class 0, rotation 0: the anchor under the car
    assert t.cls_target[0, car_index] == 1 and t.matched_gt[0, car_index] == 0
    assert set(t.cls_target[0][t.positive[0]].tolist()) == {1, 2}
    assert bool((classes[t.cls_target[0] == 2] == 1).all())


def test_assign_with_the_anchor_layout_equals_scoring_every_anchor():
    """Scoring only the anchors near a gt (candidate_anchors) changes no target."""
    grid = GridSpec(lower=(0.0, -8.0, -3.0), upper=(16.0, 8.0, 2.0), cell_size=(0.25, 0.25, 5.0))
    gen = AnchorGenerator(grid=grid, feature_stride=2, sizes=[CAR, PED], z_centres=[-1.0, -0.5])
    hw = (32, 32)
    anchors, classes = gen.anchors(hw), gen.anchor_classes(hw)
    layout = (*hw, gen.num_anchors_per_location)
    g = torch.Generator().manual_seed(7)
    for trial in range(12):
        m = int(torch.randint(0, 9, (1,), generator=g))
        centres = torch.rand(m, 2, generator=g) * torch.tensor([18.0, 18.0]) - torch.tensor([1.0, 9.0])  # some beyond the grid
        sizes = torch.tensor([CAR if i % 2 == 0 else PED for i in range(m)]).reshape(-1, 3)
        yaw = (torch.rand(m, 1, generator=g) - 0.5) * 2 * math.pi
        boxes = torch.cat([centres, torch.full((m, 1), -1.0), sizes, yaw], dim=1)
        labels = torch.tensor([(i % 2) if i % 3 else -1 for i in range(m)], dtype=torch.int64)  # some not targets
        batch = make_batch([boxes.tolist(), []], [labels.tolist(), []])
        kw = dict(anchors=anchors, anchor_classes=classes, batch=batch, matched_thresholds=MATCHED, unmatched_thresholds=UNMATCHED)
        fast, full = assign_batch(**kw, layout=layout), assign_batch(**kw)
        for field in ("cls_target", "positive", "matched_gt", "matched_boxes"):
            assert torch.equal(getattr(fast, field), getattr(full, field)), (trial, field)
    # A threshold of 0 makes IoU 0 a match: then every anchor is scored, and the layout changes nothing either.
    batch = make_batch([[[4.0, 0.0, -1.0, *CAR, 0.3], [9.0, 3.0, -1.0, *PED, 1.0]], []], [[0, 1], []])
    zero = dict(kw, batch=batch, unmatched_thresholds=(0.0, 0.35))
    assert torch.equal(assign_batch(**zero, layout=layout).cls_target, assign_batch(**zero).cls_target)


# --------------------------------------------------------------------------- head and losses


def test_fused_head_on_channels_last_maps_equals_the_three_convs():
    torch.manual_seed(0)
    head = AnchorHead(in_channels=8, num_classes=3, num_anchors_per_location=6).to(memory_format=torch.channels_last)
    x = torch.randn(2, 8, 5, 4, dtype=torch.float64)
    head = head.double()
    fused = head(x.contiguous(memory_format=torch.channels_last))
    convs = head(x.contiguous())
    for a, b in zip((fused.cls_logits, fused.box_deltas, fused.dir_logits), (convs.cls_logits, convs.box_deltas, convs.dir_logits)):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_head_layout_matches_anchors_and_prior():
    torch.manual_seed(0)
    head = AnchorHead(in_channels=8, num_classes=3, num_anchors_per_location=6)
    feature = torch.randn(2, 8, 4, 5)
    out = head(feature)
    assert out.cls_logits.shape == (2, 120, 3) and out.box_deltas.shape == (2, 120, 7) and out.dir_logits.shape == (2, 120, 2)
    raw_cls, raw_box = head.conv_cls(feature), head.conv_box(feature)
    r, c, k = 3, 1, 4
    i = (r * 5 + c) * 6 + k
    assert torch.allclose(out.cls_logits[1, i], raw_cls[1, k * 3 : k * 3 + 3, r, c])
    assert torch.allclose(out.box_deltas[0, i], raw_box[0, k * 7 : k * 7 + 7, r, c])
    assert torch.allclose(head.conv_cls.bias, torch.full((18,), -math.log(99.0)))


def head_and_targets(gt_frames, label_frames, seed=0):
    gen, anchors, classes = grid_setup()
    batch = make_batch(gt_frames, label_frames)
    targets = assign_batch(anchors=anchors, anchor_classes=classes, batch=batch, matched_thresholds=MATCHED, unmatched_thresholds=UNMATCHED)
    torch.manual_seed(seed)
    head = AnchorHead(in_channels=8, num_classes=2, num_anchors_per_location=gen.num_anchors_per_location)
    return head, torch.randn(len(gt_frames), 8, 4, 4), anchors, targets


def test_losses_finite_and_backward():
    head, feature, anchors, targets = head_and_targets([[[1.5, 0.5, -1.0, *CAR, 3.0]], []], [[0], []])
    losses = anchor_head_loss(head_output=head(feature), anchors=anchors, targets=targets)
    for name in ("total", "cls", "loc", "dir", "dir_cls"):
        value = getattr(losses, name)
        assert value.dim() == 0 and value.dtype == torch.float32 and torch.isfinite(value)
    assert losses.loc > 0 and losses.dir_cls > 0
    expected = losses.cls + 2 * losses.loc + 0.2 * losses.dir + 0.2 * losses.dir_cls
    assert torch.allclose(losses.total, expected)
    losses.total.backward()
    assert torch.isfinite(head.conv_box.weight.grad).all() and head.conv_box.weight.grad.abs().sum() > 0


def test_losses_without_gt_are_exactly_zero_for_boxes():
    head, feature, anchors, targets = head_and_targets([[], []], [[], []])
    losses = anchor_head_loss(head_output=head(feature), anchors=anchors, targets=targets)
    assert losses.loc.item() == 0.0 and losses.dir.item() == 0.0 and losses.dir_cls.item() == 0.0
    assert losses.cls > 0 and torch.isfinite(losses.total)
    losses.total.backward()
    assert head.conv_cls.bias.grad.abs().sum() > 0 and head.conv_box.weight.grad.abs().sum() == 0


def test_perfect_prediction_has_zero_box_loss_and_ignored_anchors_do_not_count():
    _, _, anchors, targets = head_and_targets([[[1.5, 0.5, -1.0, *CAR, 0.1]]], [[0]])
    a = anchors.shape[0]
    deltas = torch.zeros(1, a, 7)
    pos = targets.positive[0]
    deltas[0, pos] = ResidualCoder().encode(targets.matched_boxes[0, pos], anchors[pos])
    deltas[0, pos, 6] += math.pi  # the sine term is blind to a half turn; the direction bins are not
    cls = torch.randn(1, a, 2)
    out = HeadOutput(cls_logits=cls, box_deltas=deltas, dir_logits=torch.zeros(1, a, 2))
    losses = anchor_head_loss(head_output=out, anchors=anchors, targets=targets)
    assert losses.loc.item() < 1e-10 and losses.dir.item() < 1e-10 and losses.dir_cls.item() == pytest.approx(math.log(2))
    ignored = targets.cls_target[0] == -1
    assert ignored.any()
    cls2 = cls.clone()
    cls2[0, ignored] = 50.0
    losses2 = anchor_head_loss(head_output=HeadOutput(cls_logits=cls2, box_deltas=deltas, dir_logits=out.dir_logits), anchors=anchors, targets=targets)
    assert torch.equal(losses.cls, losses2.cls)


def test_focal_loss_value():
    logits, target = torch.tensor([0.3, -1.2]), torch.tensor([1.0, 0.0])
    p = torch.sigmoid(logits)
    expected = torch.stack([-0.25 * (1 - p[0]) ** 2 * torch.log(p[0]), -0.75 * p[1] ** 2 * torch.log(1 - p[1])])
    assert torch.allclose(sigmoid_focal_loss(logits, target), expected, atol=1e-6)


def test_losses_under_bf16_autocast():
    head, feature, anchors, targets = head_and_targets([[[1.5, 0.5, -1.0, *CAR, 3.0]]], [[0]])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = head(feature)
        losses = anchor_head_loss(head_output=out, anchors=anchors, targets=targets)
    assert out.cls_logits.dtype == torch.bfloat16
    assert losses.total.dtype == torch.float32 and torch.isfinite(losses.total) and losses.loc > 0
    losses.total.backward()


# --------------------------------------------------------------------------- backbone


def tiny_backbone(extra: int) -> BevBackbone:
    return BevBackbone(in_channels=4, layer_nums=(1, 1, 1), filters=(8, 8, 8), upsample_filters=(4, 4, 4), extra_channels=extra)


@pytest.mark.parametrize("hw, out_hw", [((320, 320), (160, 160)), ((624, 496), (312, 248)), ((101, 90), (51, 45))])
def test_backbone_shapes_with_and_without_radar_maps(hw, out_hw):
    torch.manual_seed(0)
    plain, radar = tiny_backbone(0).eval(), tiny_backbone(2).eval()
    assert plain.out_stride == 2 and plain.out_channels == 12
    assert radar.blocks[1][0].in_channels == 8 + 2
    canvas = torch.randn(1, 4, *hw)
    with torch.no_grad():
        assert plain(canvas).shape == (1, 12, *out_hw)
        radar_map = torch.randn(1, 2, *hw)
        y = radar(canvas, radar_map)
        assert y.shape == (1, 12, *out_hw)
        assert not torch.equal(y, radar(canvas, radar_map * 2))  # the radar map is used
    assert torch.equal(canvas, canvas.clone())


def test_backbone_on_pillar_canvases_equals_the_dense_canvases():
    from mvfan.ops.pillar_conv import PillarCanvas
    from mvfan.ops.pillarize import pillarize, scatter_to_canvas

    torch.manual_seed(0)
    net = tiny_backbone(2).double()
    grid = GridSpec(lower=(0.0, -4.0, -3.0), upper=(8.0, 4.0, 2.0), cell_size=(0.25, 0.25, 5.0))
    xyz = torch.rand(90, 3) * torch.tensor([8.0, 8.0, 5.0]) + torch.tensor([0.0, -4.0, -3.0])
    pillars = pillarize(xyz, torch.tensor([0, 50, 90]), grid)
    values = torch.randn(pillars.num_pillars, 4, dtype=torch.float64, requires_grad=True)
    radar = torch.randn(pillars.num_pillars, 2, dtype=torch.float64)
    for channels_last in (False, True):
        dense = net(scatter_to_canvas(values, pillars, channels_last), scatter_to_canvas(radar, pillars, channels_last))
        sparse = net(PillarCanvas(values, pillars, channels_last), PillarCanvas(radar, pillars, channels_last))
        torch.testing.assert_close(sparse, dense, rtol=1e-10, atol=1e-10)
        g = torch.randn_like(dense)
        (gd,) = torch.autograd.grad(dense, values, g)
        (gs,) = torch.autograd.grad(sparse, values, g)
        torch.testing.assert_close(gs, gd, rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="both"):
        net(PillarCanvas(values, pillars), scatter_to_canvas(radar, pillars))


def test_backbone_defaults_and_input_errors():
    net = BevBackbone(in_channels=64).eval()
    assert net.out_channels == 384 and net.out_stride == 2
    with torch.no_grad():
        assert net(torch.randn(1, 64, 40, 24)).shape == (1, 384, 20, 12)
    with pytest.raises(ValueError, match="radar map"):
        tiny_backbone(2)(torch.randn(1, 4, 16, 16))
    with pytest.raises(ValueError, match="extra_channels=0"):
        tiny_backbone(0)(torch.randn(1, 4, 16, 16), torch.randn(1, 2, 16, 16))
    with pytest.raises(ValueError, match="one integer stride"):
        BevBackbone(in_channels=4, upsample_strides=(1, 2, 2))


# --------------------------------------------------------------------------- decoding (needs mvfan.ops.nms)


def planted_output(anchors, boxes, labels, anchor_indices, flip=False, num_classes=2):
    """Head outputs that predict ``boxes`` perfectly at ``anchor_indices`` (logit 8), nothing elsewhere."""
    a = anchors.shape[0]
    cls = torch.full((1, a, num_classes), -8.0)
    deltas = torch.zeros(1, a, 7)
    dirs = torch.zeros(1, a, 2)
    for box, label, i in zip(boxes, labels, anchor_indices):
        cls[0, i, label] = 8.0
        deltas[0, i] = ResidualCoder().encode(box, anchors[i])
        if flip:
            deltas[0, i, 6] += math.pi
        dirs[0, i, direction_target(box[6])] = 3.0
    return HeadOutput(cls_logits=cls, box_deltas=deltas, dir_logits=dirs)


def test_decode_recovers_a_planted_box():
    postprocess = pytest.importorskip("mvfan.model.postprocess", reason="waits for mvfan/ops/nms.py")
    _, anchors, classes = grid_setup()
    gt = torch.tensor([1.7, 0.4, -0.9, 4.1, 1.7, 1.5, -3.05])  # yaw near -pi
    best = int(nearest_bev_iou(anchors[classes == 0], gt[None]).argmax())
    index = int(torch.nonzero(classes == 0)[best])
    for flip in (False, True):
        out = planted_output(anchors, [gt], [0], [index], flip=flip)
        (det,) = postprocess.decode_detections(out, anchors, ["00001"], ("Car", "Pedestrian"))
        assert len(det) == 1 and det.labels.tolist() == [0] and det.frame_id == "00001"
        assert det.scores[0].item() == pytest.approx(torch.sigmoid(torch.tensor(8.0)).item(), abs=1e-6)
        box = det.boxes.tensor[0]
        assert box.dtype == torch.float32 and -math.pi < box[6] <= math.pi
        assert torch.allclose(box[:6], gt[:6], atol=1e-5) and abs(float(wrap_angle(box[6] - gt[6]))) < 1e-5


def test_decode_empty_frame_and_class_aware_nms():
    postprocess = pytest.importorskip("mvfan.model.postprocess", reason="waits for mvfan/ops/nms.py")
    _, anchors, classes = grid_setup()
    quiet = HeadOutput(cls_logits=torch.full((2, anchors.shape[0], 2), -8.0), box_deltas=torch.zeros(2, anchors.shape[0], 7), dir_logits=torch.zeros(2, anchors.shape[0], 2))
    dets = postprocess.decode_detections(quiet, anchors, ["a", "b"], ("Car", "Pedestrian"))
    assert [len(d) for d in dets] == [0, 0] and dets[1].frame_id == "b" and dets[0].boxes.tensor.shape == (0, 7)
    # two overlapping cars (one suppressed) and a pedestrian inside the first car (kept: another class)
    car_idx = torch.nonzero(classes == 0).reshape(-1)
    ped_idx = torch.nonzero(classes == 1).reshape(-1)
    boxes = [torch.tensor([1.5, 0.5, -1.0, *CAR, 0.0]), torch.tensor([1.6, 0.5, -1.0, *CAR, 0.0]), torch.tensor([1.5, 0.5, -0.5, *PED, 0.0])]
    out = planted_output(anchors, boxes, [0, 0, 1], [int(car_idx[0]), int(car_idx[5]), int(ped_idx[0])])
    out = HeadOutput(cls_logits=out.cls_logits.clone(), box_deltas=out.box_deltas, dir_logits=out.dir_logits)
    out.cls_logits[0, int(car_idx[5]), 0] = 6.0  # the second car scores lower
    (det,) = postprocess.decode_detections(out, anchors, ["c"], ("Car", "Pedestrian"))
    assert sorted(det.labels.tolist()) == [0, 1]
    assert torch.allclose(det.boxes.tensor[det.labels == 0][0, :2], torch.tensor([1.5, 0.5]), atol=1e-5)
    assert bool((det.scores[:-1] >= det.scores[1:]).all())
    (capped,) = postprocess.decode_detections(out, anchors, ["c"], ("Car", "Pedestrian"), max_detections=1)
    assert len(capped) == 1


def test_overfit_one_frame_end_to_end():
    """Assign -> head -> loss -> Adam -> decode recovers two boxes (one with yaw needing the direction bin)."""
    postprocess = pytest.importorskip("mvfan.model.postprocess", reason="waits for mvfan/ops/nms.py")
    torch.manual_seed(0)
    grid = GridSpec(lower=(0.0, -4.0, -3.0), upper=(8.0, 4.0, 2.0), cell_size=(0.5, 0.5, 5.0))
    gen = AnchorGenerator(grid=grid, feature_stride=2, sizes=[CAR, PED], z_centres=[-1.0, -0.5])
    hw = gen.feature_hw
    anchors, classes = gen.anchors(hw), gen.anchor_classes(hw)
    gt = [[3.3, 1.1, -0.8, 4.2, 1.8, 1.5, 2.9], [6.1, -2.2, -0.4, 0.7, 0.5, 1.7, -1.2]]
    targets = assign_batch(anchors=anchors, anchor_classes=classes, batch=make_batch([gt], [[0, 1]]), matched_thresholds=MATCHED, unmatched_thresholds=UNMATCHED)
    head = AnchorHead(in_channels=16, num_classes=2, num_anchors_per_location=gen.num_anchors_per_location)
    feature = torch.nn.Parameter(torch.randn(1, 16, *hw))  # a learnable map: the 1x1 head alone cannot localise
    opt = torch.optim.Adam(list(head.parameters()) + [feature], lr=0.02)
    for _ in range(120):
        losses = anchor_head_loss(head_output=head(feature), anchors=anchors, targets=targets)
        opt.zero_grad()
        losses.total.backward()
        opt.step()
    with torch.no_grad():
        (det,) = postprocess.decode_detections(head(feature), anchors, ["0"], ("Car", "Pedestrian"), score_threshold=0.5)
    assert det.labels.tolist() == [0, 1] or det.labels.tolist() == [1, 0]
    found = det.boxes.tensor[torch.argsort(det.labels)]
    assert torch.allclose(found[:, :6], torch.tensor(gt)[:, :6], atol=0.02)
    assert torch.allclose(wrap_angle(found[:, 6] - torch.tensor(gt)[:, 6]), torch.zeros(2), atol=0.02)
