"""The pillar encoder against a brute-force loop over pillars (values and gradients), and its edge cases:
points on cell edges, pillars of one point, empty pillars, the per-pillar cap."""

from __future__ import annotations

import math

import pytest
import torch

from laptnet_cli.model.pillars import PillarEncoder, capped_order, pillar_index

XB, YB, ZB = (-4.0, 4.0, 1.0), (-3.0, 3.0, 0.5), (-2.0, 2.0)  # H = 8, W = 12


def _points(n: int, batch_size: int, seed: int = 0, point_features: str = "xyzi") -> tuple:
    g = torch.Generator().manual_seed(seed)
    xyz = torch.rand(n, 3, generator=g) * torch.tensor([10.0, 8.0, 5.0]) - torch.tensor([5.0, 4.0, 2.5])
    intensity = torch.rand(n, 1, generator=g)
    batch = torch.randint(0, batch_size, (n,), generator=g)
    columns = [xyz, intensity]
    if point_features == "xyzit":  # time lags of four sweeps ~50 ms apart
        columns.append(0.05 * torch.randint(0, 4, (n, 1), generator=g) + 0.001 * torch.rand(n, 1, generator=g))
    return torch.cat(columns, 1), batch


def _brute_force(enc: PillarEncoder, points, batch, batch_size) -> torch.Tensor:
    """One pillar at a time: its points (the first max_points in input order), decorated, through the
    PFN with BatchNorm statistics over every kept point of the batch, then the max."""
    xmin, _, dx = XB
    ymin, _, dy = YB
    kept = []  # (index, b, i, j)
    seen = {}
    for p in range(len(points)):
        x, y, z = (float(v) for v in points[p, :3].detach())
        i, j = math.floor((x - xmin) / dx), math.floor((y - ymin) / dy)
        if not (0 <= i < enc.H and 0 <= j < enc.W and ZB[0] <= z < ZB[1]):
            continue
        key = (int(batch[p]), i, j)
        seen[key] = seen.get(key, 0) + 1
        if seen[key] <= enc.max_points:
            kept.append((p, *key))
    groups = {}
    for p, b, i, j in kept:
        groups.setdefault((b, i, j), []).append(p)
    rows, owner = [], []
    for (b, i, j), members in groups.items():
        pts = points[members]
        mean = pts[:, :3].mean(0)
        for k in range(len(members)):
            cx, cy = xmin + (i + 0.5) * dx, ymin + (j + 0.5) * dy
            rows.append(torch.cat([pts[k], pts[k, :3] - mean, torch.stack([pts[k, 0] - cx, pts[k, 1] - cy])]))
            owner.append((b, i, j))
    out = torch.zeros(batch_size, enc.channels, enc.H, enc.W, dtype=points.dtype)
    if not rows:
        return out
    y = torch.relu(enc.norm(enc.linear(torch.stack(rows))))  # BatchNorm over all kept points, as the encoder
    for key in groups:
        b, i, j = key
        mine = torch.stack([y[r] for r in range(len(owner)) if owner[r] == key])
        out[b, :, i, j] = mine.amax(0)
    return out


@pytest.mark.parametrize("max_points,point_features", [(32, "xyzi"), (2, "xyzi"), (32, "xyzit")])
def test_values_and_gradients_equal_a_loop_over_pillars(max_points, point_features):
    torch.manual_seed(0)
    enc = PillarEncoder(6, XB, YB, ZB, max_points=max_points, point_features=point_features).double()
    points, batch = _points(300, 3, point_features=point_features)
    points = points.double().requires_grad_(True)
    got = enc(points, batch, 3)
    assert got.shape == (3, 6, 8, 12)
    weight = torch.randn_like(got)
    (got * weight).sum().backward()
    grads = points.grad.clone(), enc.linear.weight.grad.clone()
    points.grad = None
    enc.zero_grad()
    want = _brute_force(enc, points, batch, 3)
    (want * weight).sum().backward()
    assert torch.allclose(got, want, atol=1e-12)
    assert torch.allclose(grads[0], points.grad, atol=1e-10)
    assert torch.allclose(grads[1], enc.linear.weight.grad, atol=1e-10)


def test_points_on_cell_edges_fall_in_the_cell_above():
    # x = xmin + i dx belongs to cell i; x = xmax, y = ymax and z = zmax are outside (half-open cells)
    pts = torch.tensor([[-4.0, -3.0, 0.0, 1], [-3.0, -2.5, 0.0, 1], [4.0, 0.0, 0.0, 1], [0.0, 3.0, 0.0, 1],
                        [0.0, 0.0, 2.0, 1], [0.0, 0.0, -2.0, 1], [3.999, 2.999, 1.999, 1]])
    keep, i, j = pillar_index(pts, torch.zeros(7, dtype=torch.long), XB, YB, ZB)
    assert keep.tolist() == [True, True, False, False, False, True, True]
    assert (i[keep].tolist(), j[keep].tolist()) == ([0, 1, 4, 7], [0, 1, 6, 11])


def test_one_point_pillars_empty_pillars_and_the_decoration():
    enc = PillarEncoder(4, XB, YB, ZB, max_points=32, point_features="xyzi").eval()
    pts = torch.tensor([[-3.7, -2.9, 0.5, 0.2]])  # alone in cell (0, 0), whose centre is (-3.5, -2.75)
    features, pillar = enc.decorate(pts, torch.zeros(1, dtype=torch.long))
    want = torch.tensor([[-3.7, -2.9, 0.5, 0.2, 0.0, 0.0, 0.0, -0.2, -0.15]])
    assert pillar.tolist() == [0] and torch.allclose(features, want, atol=1e-6)
    out = enc(pts, torch.zeros(1, dtype=torch.long), 2)  # a second sample with no points at all
    assert out.shape == (2, 4, 8, 12)
    assert out[1].abs().sum() == 0 and out[0, :, 1:, :].abs().sum() == 0 and out[0, :, 0, 1:].abs().sum() == 0
    enc.train()
    assert enc(pts, torch.zeros(1, dtype=torch.long), 1).shape == (1, 4, 8, 12)  # one point in training
    assert enc(pts[:0], torch.zeros(0, dtype=torch.long), 1).abs().sum() == 0  # no point at all


def test_the_cap_keeps_the_first_points_of_each_cell_in_order():
    cell = torch.tensor([5, 3, 5, 5, 3, 9, 5, 3])
    assert capped_order(cell, 2).tolist() == [0, 1, 2, 4, 5]
    assert capped_order(cell, 1).tolist() == [0, 1, 5]
    assert capped_order(cell, 10).tolist() == list(range(8))
