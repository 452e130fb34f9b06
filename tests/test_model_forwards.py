"""Whole forwards of LAPTNet, LSS (its depth-softmax splat), PointPillars and LAPT-PP on tiny
configurations against slow written-out references: a Python loop over every camera, feature cell
(and depth bin, and point) that places it by spec §6's formulas and adds it into its BEV cell,
then the model's own decoder. The trunks are checked against torchvision (tests/test_model_trunks.py),
the lift and the pooling alone in tests/test_model_lift.py and tests/test_model_pool.py; this checks
what the models compose of them (which feature goes to which cell, the scales summed, the softmax,
the fusion)."""

from __future__ import annotations

import math

import pytest
import torch

from laptnet_cli.model import ModelConfig, build_model

XB, YB, ZB = (-8.0, 8.0, 1.0), (-8.0, 8.0, 1.0), (-2.0, 3.0)  # a 16 x 16 grid of 1 m cells
B, N, FH, FW = 2, 2, 64, 96


def _randomise(model: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Random BatchNorm weights, biases and statistics (the init's convolutions kept, so activations stay
    of order 1), eval mode: every module's numbers matter."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                c = module.num_features
                module.weight.copy_(1 + 0.2 * torch.randn(c, generator=gen))
                module.bias.copy_(0.1 * torch.randn(c, generator=gen))
                module.running_mean.copy_(0.1 * torch.randn(c, generator=gen))
                module.running_var.copy_(0.5 + torch.rand(c, generator=gen))
    return model.eval()


def _cameras(seed: int = 0):
    """images (B, N, 3, fH, fW), inv(K') (B, N, 3, 3), grid_from_cam (B, N, 4, 4): cameras 1.5 m up, looking
    forward and backward (yaw 3.7 and 183.7 degrees, 10 degrees more on the second sample), and a bev_aug (B, 4, 4)."""
    gen = torch.Generator().manual_seed(seed)
    images = torch.randn(B, N, 3, FH, FW, generator=gen)
    # no round numbers: a frustum point exactly on a cell edge would fall either way by float32 rounding
    k = torch.tensor([[41.3, 0.0, 47.7], [0.0, 40.9, 31.6], [0.0, 0.0, 1.0]], dtype=torch.float64)
    axes = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)  # cam -> ego
    g = torch.zeros(B, N, 4, 4, dtype=torch.float64)
    for b in range(B):
        for n in range(N):
            yaw = math.radians(180.0 * n + 10.0 * b + 3.7)
            rz = torch.tensor([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0],
                               [0.0, 0.0, 1.0]], dtype=torch.float64)
            g[b, n, :3, :3] = rz @ axes
            g[b, n, :3, 3] = torch.tensor([0.31 * n + 0.013, -0.23 * b + 0.017, 1.53])
            g[b, n, 3, 3] = 1.0
    aug = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    a = math.radians(15.0)
    aug[1, :2, :2] = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return images, torch.linalg.inv(k).float().repeat(B, N, 1, 1), g.float(), aug.float()


def _cell(p, binning="floor"):
    """Spec §6's cell of a grid-frame point (floor; LSS's own trunc), or None outside the grid or zbound."""
    index = math.floor if binning == "floor" else math.trunc
    i, j = index((p[0] - XB[0]) / XB[2]), index((p[1] - YB[0]) / YB[2])
    inside_z = ZB[0] <= p[2] < ZB[1] if binning == "floor" else index((p[2] - ZB[0]) / (ZB[1] - ZB[0])) == 0
    return (i, j) if 0 <= i < 16 and 0 <= j < 16 and inside_z else None


def _place(bev, b, feature, depth, u, v, kinv, g, aug, binning="floor"):
    """Add ``feature`` (C,) at the point ``aug g (depth kinv (u, v, 1))`` into its cell of ``bev`` (B, C, H, W)."""
    cam = depth * (kinv.double() @ torch.tensor([u, v, 1.0], dtype=torch.float64))
    p = (aug.double() @ g.double())[:3] @ torch.cat([cam, torch.ones(1, dtype=torch.float64)])
    cell = _cell(p.tolist(), binning)
    if cell is not None:
        bev[b, :, cell[0], cell[1]] += feature.double()


def _lidar_depth(factor: int, seed: int) -> torch.Tensor:
    """(B, N, fH/d, fW/d) depths of 1 to 12 m, a third of the cells 0 (no LiDAR point)."""
    gen = torch.Generator().manual_seed(seed)
    depth = torch.rand(B, N, FH // factor, FW // factor, generator=gen) * 11 + 1
    return depth * (torch.rand(depth.shape, generator=gen) > 0.33)


def _camera_bev_by_hand(model, images, depth, kinv, g, aug):
    """LAPTNet's camera BEV (B, C, H, W), float64: every feature cell with a depth, of every factor, added
    into the cell its centre's ray reaches at that depth."""
    features = model.encoder(images.flatten(0, 1))  # {d: (B*N, C, h, w)}
    bev = torch.zeros(B, model.C, 16, 16, dtype=torch.float64)
    for d in model.factors:
        for b in range(B):
            for n in range(N):
                for r in range(FH // d):
                    for c in range(FW // d):
                        delta = float(depth[d][b, n, r, c])
                        if delta > 0:
                            _place(bev, b, features[d][b * N + n, :, r, c], delta, (c + 0.5) * d, (r + 0.5) * d,
                                   kinv[b, n], g[b, n], aug[b])
    return bev


def _assert_logits(got, expected):
    assert got.shape == expected.shape and got.dtype == torch.float32
    torch.testing.assert_close(got.double(), expected, rtol=1e-4, atol=1e-4)


def test_laptnet_forward_equals_its_loop_over_cells_and_factors():
    cfg = ModelConfig(model="laptnet", encoder="resnet18", channels=4, factors=(16, 8), decoder_width=8,
                      encoder_base_width=8, n_classes=3, xbound=XB, ybound=YB, zbound=ZB)
    model = _randomise(build_model(cfg), 0)
    images, kinv, g, aug = _cameras()
    depth = {d: _lidar_depth(d, d) for d in (16, 8)}
    with torch.no_grad():
        got = model(images, depth, kinv, g, aug)
        bev = _camera_bev_by_hand(model, images, depth, kinv, g, aug)
        assert int((bev != 0).any(1).sum()) > 40  # a good part of the grid is reached
        _assert_logits(got, model.decoder(bev.float()).double())


@pytest.mark.parametrize("frustum, frames", [("lss", "laptnet"), ("centres", "laptnet"), ("lss", "lss")])
def test_lss_forward_equals_its_loop_over_cells_and_depth_bins(frustum, frames):
    bins = (2.0, 12.0, 2.0)  # depths 2, 4, 6, 8, 10
    cfg = ModelConfig(model="lss", encoder="resnet18", channels=4, decoder_width=8, encoder_base_width=8,
                      n_classes=2, xbound=XB, ybound=YB, zbound=ZB, depth_bins=bins, frustum=frustum, frames=frames)
    model = _randomise(build_model(cfg), 1)
    images, kinv, g, aug = _cameras(1)
    binning = "trunc" if frames == "lss" else "floor"
    with torch.no_grad():
        got = model(images, None, kinv, g, aug)
        x = model.encoder(images.flatten(0, 1))[16].double()  # (B*N, D + C, h, w)
        h, w = x.shape[-2:]
        bev = torch.zeros(B, 4, 16, 16, dtype=torch.float64)
        for b in range(B):
            for n in range(N):
                for r in range(h):
                    for c in range(w):
                        logits = x[b * N + n, :5, r, c]
                        prob = torch.exp(logits - logits.max()) / torch.exp(logits - logits.max()).sum()
                        context = x[b * N + n, 5:, r, c]
                        if frustum == "lss":  # LSS's create_frustum: linspace(0, fW - 1, w) by linspace(0, fH - 1, h)
                            u, v = c * (FW - 1) / (w - 1), r * (FH - 1) / (h - 1)
                        else:
                            u, v = (c + 0.5) * 16, (r + 0.5) * 16
                        for k in range(5):
                            _place(bev, b, prob[k] * context, 2.0 + 2.0 * k, u, v, kinv[b, n], g[b, n], aug[b],
                                   binning)
        assert int((bev != 0).any(1).sum()) > 20
        _assert_logits(got, model.decoder(bev.float()).double())


def _points(seed: int, point_features: str = "xyzit"):
    gen = torch.Generator().manual_seed(seed)
    xyz = torch.rand(300, 3, generator=gen) * torch.tensor([18.0, 18.0, 6.0]) - torch.tensor([9.0, 9.0, 2.5])
    points = torch.cat([xyz, torch.rand(300, 1, generator=gen)], 1)  # (P, 4), some outside the grid and zbound
    batch = torch.randint(0, B, (300,), generator=gen)
    if point_features == "xyzit":  # (P, 5): time lags of three sweeps 50 ms apart
        points = torch.cat([points, 0.05 * torch.randint(0, 3, (300, 1), generator=gen).float()], 1)
    return points, batch


def _pillars_by_hand(enc, points, batch):
    """The pillar pseudo-image (B, C, H, W), float64: each pillar's first max_points points, decorated (x, y, z,
    intensity, the time lag where given, offsets from their mean and from the pillar centre), Linear, BatchNorm
    (eval), ReLU, max."""
    groups = {}
    for p in range(len(points)):
        x, y, z = (float(v) for v in points[p, :3])
        i, j = math.floor((x - XB[0]) / XB[2]), math.floor((y - YB[0]) / YB[2])
        if 0 <= i < 16 and 0 <= j < 16 and ZB[0] <= z < ZB[1]:
            members = groups.setdefault((int(batch[p]), i, j), [])
            if len(members) < enc.max_points:
                members.append(p)
    out = torch.zeros(B, enc.channels, 16, 16, dtype=torch.float64)
    bn = enc.norm
    for (b, i, j), members in groups.items():
        pts = points[members].double()
        mean = pts[:, :3].mean(0)
        centre = torch.tensor([XB[0] + (i + 0.5) * XB[2], YB[0] + (j + 0.5) * YB[2]], dtype=torch.float64)
        for q in pts:
            row = torch.cat([q, q[:3] - mean, q[:2] - centre])  # (F + 5,): 9 (xyzi) or 10 (xyzit)
            y = enc.linear.weight.double() @ row
            y = (y - bn.running_mean.double()) / torch.sqrt(bn.running_var.double() + bn.eps) * bn.weight.double() + \
                bn.bias.double()
            out[b, :, i, j] = torch.maximum(out[b, :, i, j], torch.relu(y))
    return out, len(groups)


@pytest.mark.parametrize("point_features", ["xyzit", "xyzi"])
def test_pointpillars_forward_equals_its_loop_over_points(point_features):
    cfg = ModelConfig(model="pointpillars", channels=4, decoder_width=8, n_classes=2, xbound=XB, ybound=YB,
                      zbound=ZB, max_points=3, point_features=point_features)
    model = _randomise(build_model(cfg), 2)
    points, batch = _points(2, point_features)
    with torch.no_grad():
        got = model(points, batch, B)
        bev, pillars = _pillars_by_hand(model.pillars, points, batch)
        assert pillars > 50
        _assert_logits(got, model.decoder(bev.float()).double())


@pytest.mark.parametrize("fusion", ["add", "concat"])
def test_laptnet_pp_forward_equals_the_camera_and_pillar_loops_fused(fusion):
    cfg = ModelConfig(model="laptnet-pp", encoder="resnet18", channels=4, factors=(16,), decoder_width=8,
                      encoder_base_width=8, n_classes=2, xbound=XB, ybound=YB, zbound=ZB, fusion=fusion, max_points=3)
    model = _randomise(build_model(cfg), 3)
    images, kinv, g, aug = _cameras(3)
    depth = {16: _lidar_depth(16, 3)}
    points, batch = _points(3)
    with torch.no_grad():
        got = model(images, depth, kinv, g, aug, points, batch)
        camera = _camera_bev_by_hand(model.camera, images, depth, kinv, g, aug)
        pillars, _ = _pillars_by_hand(model.pillars, points, batch)
        bev = camera + pillars if fusion == "add" else torch.cat([camera, pillars], 1)
        _assert_logits(got, model.decoder(bev.float()).double())
