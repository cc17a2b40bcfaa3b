"""Point ops (scatter, pillarize, knn, fps, interpolation) against brute-force references.

Every random batch holds an empty frame, a one-point frame and a frame with fewer points than
k; frames overlap in space, so any op that mixed frames would pick up foreign neighbours.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mvfan.ops.interpolate import three_nn_interpolate
from mvfan.ops.knn import knn, knn_between, knn_centres
from mvfan.ops.pillarize import (
    canvas_axes,
    pillar_centres,
    pillar_to_points,
    pillarize,
    scatter_to_canvas,
)
from mvfan.ops.sampling import farthest_point_sample, num_samples
from mvfan.ops.scatter import batch_index_from_offsets, scatter_max, scatter_mean, segment_counts
from mvfan.structures import GridSpec
from support.pillars import gather_from_canvas

BEV = GridSpec((0, -25.6, -3), (51.2, 25.6, 2), (0.16, 0.16, 5.0), ("x", "y", "z"))
CYL = GridSpec((0, 0, -3), (72.4, math.pi, 2), (72.4, math.pi / 1280, 0.05), ("rho", "phi", "z"))
SIZES = (40, 0, 1, 5, 23)  # a big frame, an empty one, a single point, fewer than k, another


def packed(sizes=SIZES, seed=0, scale=(4.0, 4.0, 1.0), integer=False):
    """(N, 3) float32 points of frames with the given sizes (all in the same region) and offsets."""
    gen = torch.Generator().manual_seed(seed)
    n = sum(sizes)
    if integer:
        xyz = torch.randint(0, 4, (n, 3), generator=gen).float()
    else:
        xyz = torch.rand(n, 3, generator=gen) * torch.tensor(scale)
    offsets = torch.zeros(len(sizes) + 1, dtype=torch.int64)
    offsets[1:] = torch.cumsum(torch.tensor(sizes), 0)
    return xyz, offsets


def frame_slices(offsets):
    off = offsets.tolist()
    return [(off[b], off[b + 1]) for b in range(len(off) - 1)]


# --------------------------------------------------------------------------- scatter


def test_scatter_reductions_match_reference():
    gen = torch.Generator().manual_seed(1)
    values = torch.randn(50, 4, generator=gen)
    index = torch.randint(0, 9, (50,), generator=gen)
    index[index == 3] = 4  # segment 3 empty; segment 9 (the last) empty too
    out_max, out_mean = scatter_max(values, index, 10), scatter_mean(values, index, 10)
    counts = segment_counts(index, 10)
    for s in range(10):
        rows = values[index == s]
        assert counts[s] == rows.shape[0]
        expect_max = rows.max(0).values if len(rows) else torch.zeros(4)
        expect_mean = rows.mean(0) if len(rows) else torch.zeros(4)
        torch.testing.assert_close(out_max[s], expect_max)
        torch.testing.assert_close(out_mean[s], expect_mean)
    assert counts.dtype == torch.int64 and out_max.shape == (10, 4)
    # All-negative segments keep their (negative) max rather than the zero initial value.
    neg = scatter_max(-torch.ones(3, 2), torch.tensor([0, 0, 1]), 3)
    assert neg.tolist() == [[-1, -1], [-1, -1], [0, 0]]


def test_scatter_gradcheck():
    gen = torch.Generator().manual_seed(2)
    values = torch.randn(12, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    index = torch.tensor([0, 0, 1, 3, 3, 3, 0, 1, 4, 4, 0, 3])  # segment 2 and 5 empty
    assert torch.autograd.gradcheck(lambda v: scatter_max(v, index, 6), (values,))
    assert torch.autograd.gradcheck(lambda v: scatter_mean(v, index, 6), (values,))


def test_scatter_empty_input_and_batch_index():
    assert scatter_max(torch.zeros(0, 2), torch.zeros(0, dtype=torch.int64), 3).tolist() == [[0, 0]] * 3
    assert scatter_mean(torch.zeros(0, 2), torch.zeros(0, dtype=torch.int64), 2).shape == (2, 2)
    assert batch_index_from_offsets(torch.tensor([0, 2, 2, 3, 3]), 3).tolist() == [0, 0, 2]
    with pytest.raises(ValueError):
        batch_index_from_offsets(torch.tensor([0, 2, 1]), 1)
    with pytest.raises(ValueError):
        batch_index_from_offsets(torch.tensor([0, 2]), 3)


# --------------------------------------------------------------------------- pillarize


def bev_points(sizes=SIZES, seed=3):
    """Points clustered in a few BEV cells so that pillars hold several points."""
    gen = torch.Generator().manual_seed(seed)
    n = sum(sizes)
    cells = torch.randint(0, 6, (n, 2), generator=gen).float()
    xy = torch.tensor([10.0, -1.0]) + (cells + torch.rand(n, 2, generator=gen)) * 0.16
    xyz = torch.cat([xy, torch.rand(n, 1, generator=gen) * 5 - 3], dim=1)
    _, offsets = packed(sizes)
    return xyz, offsets


def test_pillarize_matches_reference():
    xyz, offsets = bev_points()
    pillars = pillarize(xyz, offsets, BEV, max_points_per_pillar=3)
    cells = np.floor((xyz.double().numpy() - np.array(BEV.lower)) / np.array(BEV.cell_size)).astype(int)
    frame = batch_index_from_offsets(offsets, xyz.shape[0]).numpy()
    keys = sorted({(int(frame[i]), tuple(cells[i])) for i in range(len(xyz))})
    assert pillars.num_pillars == len(keys) and pillars.batch_size == 5
    for p, (b, cell) in enumerate(keys):
        assert pillars.pillar_batch[p] == b and tuple(pillars.pillar_cell[p].tolist()) == cell
    seen = {}
    for i in range(len(xyz)):
        p = keys.index((int(frame[i]), tuple(cells[i])))
        assert pillars.point_pillar[i] == p
        seen[p] = seen.get(p, 0) + 1
        assert bool(pillars.point_keep[i]) == (seen[p] <= 3)
    torch.testing.assert_close(pillar_centres(pillars), BEV.cell_centres(pillars.pillar_cell))


def test_pillar_cap_keeps_first_points_in_packed_order():
    inside = torch.tensor([5.05, 0.05, 0.0])  # cell (31, 160, 0)
    other = torch.tensor([20.05, 3.05, 0.0])
    rows = [other if i % 3 == 0 else inside for i in range(40)]  # interleave two pillars
    xyz = torch.stack(rows)
    pillars = pillarize(xyz, torch.tensor([0, 40]), BEV)  # default cap 10
    for pid in range(2):
        members = torch.nonzero(pillars.point_pillar == pid)[:, 0]
        assert pillars.point_keep[members].tolist() == [True] * 10 + [False] * (len(members) - 10)
    assert int(pillars.point_keep.sum()) == 20


def test_cylinder_upper_bounds_take_last_cell():
    pi_up = float(np.nextafter(np.float32(math.pi), np.float32(4.0)))  # a float step beyond pi
    coords = torch.tensor([[10.0, math.pi, 0.0], [72.4, pi_up, 2.0], [0.0, 0.0, -3.0]])
    pillars = pillarize(coords, torch.tensor([0, 3]), CYL)
    cells = pillars.pillar_cell[pillars.point_pillar]
    assert cells[0].tolist() == [0, 1279, 60]
    assert cells[1].tolist() == [0, 1279, 99]
    assert cells[2].tolist() == [0, 0, 0]
    assert pillars.canvas_hw == (1280, 100)
    assert pillars.pillar_rc[pillars.point_pillar[0]].tolist() == [1279, 60]


def test_canvas_axes():
    assert canvas_axes(BEV) == (0, 1) and canvas_axes(CYL) == (1, 2)
    xyz, offsets = bev_points()
    assert pillarize(xyz, offsets, BEV).canvas_hw == (320, 320)
    with pytest.raises(ValueError, match="single-cell"):
        canvas_axes(GridSpec((0, 0, 0), (2, 2, 2), (1, 1, 1)))


def test_canvas_round_trip_and_gradients():
    xyz, offsets = bev_points()
    pillars = pillarize(xyz, offsets, BEV)
    feats = torch.randn(pillars.num_pillars, 6, dtype=torch.float64, requires_grad=True)
    canvas = scatter_to_canvas(feats, pillars)
    assert canvas.shape == (5, 6, 320, 320) and canvas.dtype == torch.float64
    rc = pillars.pillar_rc
    for p in range(pillars.num_pillars):  # each pillar sits at its own frame's pixel
        torch.testing.assert_close(canvas[pillars.pillar_batch[p], :, rc[p, 0], rc[p, 1]], feats[p])
    assert int((canvas != 0).any(dim=1).sum()) == pillars.num_pillars  # zeros elsewhere
    assert canvas[1].abs().sum() == 0  # the empty frame
    back = gather_from_canvas(canvas, pillars)
    torch.testing.assert_close(back, feats)
    (back * torch.arange(6.0, dtype=torch.float64)).sum().backward()
    torch.testing.assert_close(feats.grad, torch.arange(6.0, dtype=torch.float64).expand_as(feats))
    points = pillar_to_points(feats, pillars)
    torch.testing.assert_close(points, feats[pillars.point_pillar])


def test_pillarize_empty_and_deterministic():
    empty = pillarize(torch.zeros(0, 3), torch.tensor([0, 0, 0]), BEV)
    assert empty.num_pillars == 0 and empty.batch_size == 2
    assert scatter_to_canvas(torch.zeros(0, 4), empty).shape == (2, 4, 320, 320)
    xyz, offsets = bev_points()
    a, b = pillarize(xyz, offsets, BEV), pillarize(xyz, offsets, BEV)
    for name in ("point_pillar", "pillar_batch", "pillar_cell", "point_keep"):
        assert torch.equal(getattr(a, name), getattr(b, name))


# --------------------------------------------------------------------------- knn


def knn_reference(query, q_off, ref, r_off, k, self_first):
    """Brute force in float64: per frame, sort by (distance, index); self first if asked."""
    n = query.shape[0]
    idx, valid = np.zeros((n, k), dtype=np.int64), np.zeros((n, k), dtype=bool)
    q, r = query.double().numpy(), ref.double().numpy()
    for (q0, q1), (r0, r1) in zip(frame_slices(q_off), frame_slices(r_off)):
        for i in range(q0, q1):
            d = ((r[r0:r1] - q[i]) ** 2).sum(1)
            if self_first:
                d[i - q0] = -1.0
            order = np.lexsort((np.arange(r1 - r0), d))[:k] + r0
            idx[i, : len(order)] = order
            valid[i, : len(order)] = True
    return idx, valid


@pytest.mark.parametrize("integer", [False, True])  # integer coordinates: many exact ties
@pytest.mark.parametrize("block_size", [2048, 7])
def test_knn_matches_bruteforce(integer, block_size):
    xyz, offsets = packed(integer=integer)
    idx, valid = knn(xyz, offsets, 8, block_size=block_size)
    ref_idx, ref_valid = knn_reference(xyz, offsets, xyz, offsets, 8, self_first=True)
    assert np.array_equal(valid.numpy(), ref_valid)
    assert np.array_equal(np.where(ref_valid, idx.numpy(), -1), np.where(ref_valid, ref_idx, -1))
    assert torch.equal(idx[:, 0], torch.arange(xyz.shape[0]))  # the point itself first
    for b, (s, e) in enumerate(frame_slices(offsets)):
        assert bool(((idx[s:e] >= s) & (idx[s:e] < e)).all())  # never another frame
        if e - s < 8:  # padding holds the point's own index
            assert torch.equal(idx[s:e, e - s :], torch.arange(s, e)[:, None].expand(-1, 8 - (e - s)))
    again = knn(xyz, offsets, 8, block_size=block_size)
    assert torch.equal(again[0], idx) and torch.equal(again[1], valid)


def test_knn_ties_and_duplicates():
    # Query 0 at the origin; points 1..6 all at distance 1; k=4 must take the lowest indices.
    pts = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]).float()
    idx, _ = knn(pts, torch.tensor([0, 7]), 4)
    assert idx[0].tolist() == [0, 1, 2, 3]
    dup = torch.tensor([[1.0, 2.0, 3.0]] * 3 + [[1.0, 2.0, 4.0]])  # exact duplicates: self still first
    idx, _ = knn(dup, torch.tensor([0, 4]), 3)
    assert idx.tolist() == [[0, 1, 2], [1, 0, 2], [2, 0, 1], [3, 0, 1]]


def test_knn_between_and_centres():
    ref, r_off = packed(sizes=(30, 4, 0, 2, 9), seed=5)
    query, q_off = packed(sizes=(11, 6, 3, 0, 1), seed=6)
    idx, sqdist, valid = knn_between(query, q_off, ref, r_off, 5, block_size=4)
    ref_idx, ref_valid = knn_reference(query, q_off, ref, r_off, 5, self_first=False)
    assert np.array_equal(valid.numpy(), ref_valid) and np.array_equal(idx.numpy()[ref_valid], ref_idx[ref_valid])
    expect = ((query[:, None, :].double() - ref[idx].double()) ** 2).sum(-1).float()
    torch.testing.assert_close(sqdist[valid], expect[valid])
    assert not bool(valid[17:20].any())  # frame 2 has no reference point
    xyz, offsets = packed()
    k_idx, k_valid = knn(xyz, offsets, 8)
    xyz64 = xyz.double().requires_grad_(True)
    centres = knn_centres(xyz64, k_idx, k_valid)
    for i in range(xyz.shape[0]):
        torch.testing.assert_close(centres[i], xyz64[k_idx[i][k_valid[i]]].mean(0))
    centres.sum().backward()  # every point's gradient: how many centres it enters, divided
    assert xyz64.grad is not None and bool((xyz64.grad > 0).all())


# --------------------------------------------------------------------------- farthest point sampling


def fps_reference(xyz, offsets, ratio):
    out, new = [], [0]
    p = xyz.double().numpy()
    for s, e in frame_slices(offsets):
        m = num_samples(e - s, ratio)
        chosen, dist = [], np.full(e - s, np.inf)
        for step in range(m):
            cur = 0 if step == 0 else int(np.argmax(np.where(np.isin(np.arange(e - s), chosen), -1.0, dist)))
            chosen.append(cur)
            dist = np.minimum(dist, ((p[s:e] - p[s + cur]) ** 2).sum(1))
        out += [s + c for c in chosen]
        new.append(new[-1] + m)
    return out, new


def test_fps_line_order():
    line = torch.tensor([[float(i), 0.0, 0.0] for i in range(5)])
    idx, off = farthest_point_sample(line, torch.tensor([0, 5]), ratio=1.0)
    assert idx.tolist() == [0, 4, 2, 1, 3] and off.tolist() == [0, 5]
    idx, off = farthest_point_sample(line, torch.tensor([0, 5]), ratio=0.5)
    assert idx.tolist() == [0, 4, 2] and off.tolist() == [0, 3]


@pytest.mark.parametrize("ratio", [0.5, 0.3, 1.0])
def test_fps_matches_bruteforce(ratio):
    xyz, offsets = packed(integer=True)  # integer points: ties and duplicates
    idx, new = farthest_point_sample(xyz, offsets, ratio)
    ref_idx, ref_new = fps_reference(xyz, offsets, ratio)
    assert idx.tolist() == ref_idx and new.tolist() == ref_new
    for (s, e), (m0, m1) in zip(frame_slices(offsets), frame_slices(new)):
        assert bool(((idx[m0:m1] >= s) & (idx[m0:m1] < e)).all()) and len(set(idx[m0:m1].tolist())) == m1 - m0
    assert torch.equal(farthest_point_sample(xyz, offsets, ratio)[0], idx)
    assert num_samples(10, 0.3) == 3 and num_samples(0, 0.5) == 0 and num_samples(1, 0.5) == 1


@pytest.mark.parametrize("integer", [True, False])
def test_fps_cpu_numpy_loop_equals_the_padded_torch_loop(integer):
    """The CPU path (NumPy, a frame at a time) and the other devices' path (torch, padded) agree exactly."""
    from mvfan.ops.sampling import _fps_padded
    from mvfan.ops.scatter import batch_index_from_offsets

    xyz, offsets = packed(integer=integer)
    for ratio in (0.5, 0.25, 1.0):
        idx, new = farthest_point_sample(xyz, offsets, ratio)
        counts = (offsets[1:] - offsets[:-1]).tolist()
        keep = torch.tensor([num_samples(n, ratio) for n in counts])
        batch = batch_index_from_offsets(offsets, xyz.shape[0])
        local = torch.arange(xyz.shape[0]) - offsets[batch]
        selected = _fps_padded(xyz, batch * max(counts) + local, len(counts), max(counts), int(keep.max()))
        taken = torch.arange(int(keep.max()))[None, :] < keep[:, None]
        assert idx.tolist() == (selected + offsets[:-1, None])[taken].tolist()


def test_fps_empty_batch():
    idx, off = farthest_point_sample(torch.zeros(0, 3), torch.tensor([0, 0, 0]))
    assert idx.numel() == 0 and off.tolist() == [0, 0, 0]


# --------------------------------------------------------------------------- interpolation


def interpolate_reference(query, q_off, ref, r_off, feats, k, eps):
    out = np.zeros((query.shape[0], feats.shape[1]))
    q, r, f = query.double().numpy(), ref.double().numpy(), feats.double().detach().numpy()
    for (q0, q1), (r0, r1) in zip(frame_slices(q_off), frame_slices(r_off)):
        for i in range(q0, q1):
            d = ((r[r0:r1] - q[i]) ** 2).sum(1)
            near = np.lexsort((np.arange(r1 - r0), d))[:k]
            if len(near):
                w = 1.0 / (d[near] + eps)
                out[i] = (w[:, None] * f[r0:r1][near]).sum(0) / w.sum()
    return out


def test_three_nn_interpolate_matches_reference_and_gradcheck():
    ref, r_off = packed(sizes=(30, 4, 0, 2, 9), seed=7)
    query, q_off = packed(sizes=(11, 6, 3, 0, 1), seed=8)
    feats = torch.randn(ref.shape[0], 5, dtype=torch.float64, requires_grad=True)
    out = three_nn_interpolate(query, q_off, ref, r_off, feats)
    expect = interpolate_reference(query, q_off, ref, r_off, feats, 3, 1e-8)
    np.testing.assert_allclose(out.detach().numpy(), expect, rtol=1e-5, atol=1e-7)
    assert out.dtype == torch.float64 and bool((out[17:20] == 0).all())  # frame without references
    small_ref, small_r_off = packed(sizes=(6, 2, 0, 1), seed=9)  # a small case keeps gradcheck fast
    small_query, small_q_off = packed(sizes=(4, 3, 2, 1), seed=10)
    small_feats = torch.randn(9, 2, dtype=torch.float64, requires_grad=True)
    fn = lambda f: three_nn_interpolate(small_query, small_q_off, small_ref, small_r_off, f)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (small_feats,))
    # A query on a reference point takes (almost) that point's feature.
    on = three_nn_interpolate(ref[:1], torch.tensor([0, 1, 1, 1, 1, 1]), ref, r_off, feats)
    torch.testing.assert_close(on[0], feats[0].detach(), rtol=1e-4, atol=1e-4)
    blocked = three_nn_interpolate(query, q_off, ref, r_off, feats, block_size=3)
    torch.testing.assert_close(blocked, out)


def test_three_nn_interpolate_no_references():
    query, q_off = packed(sizes=(3, 2))
    out = three_nn_interpolate(query, q_off, torch.zeros(0, 3), torch.tensor([0, 0, 0]), torch.zeros(0, 4))
    assert out.shape == (5, 4) and bool((out == 0).all())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_ops_follow_the_device():
    xyz, offsets = packed()
    cpu = (knn(xyz, offsets, 8)[0], farthest_point_sample(xyz, offsets)[0])
    gpu = (knn(xyz.cuda(), offsets.cuda(), 8)[0], farthest_point_sample(xyz.cuda(), offsets.cuda())[0])
    assert all(g.device.type == "cuda" and torch.equal(g.cpu(), c) for g, c in zip(gpu, cpu))
