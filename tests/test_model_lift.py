"""The lift of spec §6: analytic cases, a float64 loop over cells, the LSS frustum on its rays."""

import math

import numpy as np
import pytest
import torch

from laptnet_cli.model.lift import depth_bin_values, frustum_lift_indices, lidar_lift_indices, num_depth_bins

# A forward camera: cam z (optical axis) -> ego x, cam x (right) -> ego -y, cam y (down) -> ego -z.
EGO_FROM_CAM_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def yaw(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rigid(rot, trans):
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, trans
    return m


def intrinsics(f, cx, cy):
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def single_camera(depth_map, k, grid_from_cam):
    """(h, w) depth, 3x3 K', 4x4 pose -> the lift's batched float32 inputs (B = N = 1)."""
    depth = torch.tensor(depth_map, dtype=torch.float16)[None, None]  # float16 as stored (spec §4)
    inv_k = torch.tensor(np.linalg.inv(k), dtype=torch.float32)[None, None]
    pose = torch.tensor(grid_from_cam, dtype=torch.float32)[None, None]
    return depth, inv_k, pose


XB, YB, ZB = (-20.0, 20.0, 0.5), (-20.0, 20.0, 0.5), (-1.0, 3.0)


def test_one_cell_lands_in_the_hand_computed_cell():
    # Camera 1.5 m up, at (2, -1.3) in the grid, turned 90 degrees left (looking along grid +y).
    k = intrinsics(100.0, 88.0, 32.0)
    pose = rigid(yaw(math.pi / 2) @ EGO_FROM_CAM_AXES, [2.0, -1.3, 1.5])
    depth = np.zeros((4, 11))
    depth[1, 7] = 10.0
    lift = lidar_lift_indices(*single_camera(depth, k, pose), 16, XB, YB, ZB)
    # u, v = 7.5*16, 1.5*16 = 120, 24 -> p_cam = 10 * (0.32, -0.08, 1) = (3.2, -0.8, 10)
    # camera axes -> (10, -3.2, 0.8); yaw 90 -> (3.2, 10, 0.8); + t -> (5.2, 8.7, 2.3)
    # i = floor(25.2 / 0.5) = 50, j = floor(28.7 / 0.5) = 57
    assert lift.feature_index.tolist() == [1 * 11 + 7]
    assert lift.bev_index.tolist() == [50 * 80 + 57]
    assert (lift.batch, lift.H, lift.W) == (1, 80, 80)
    torch.testing.assert_close(lift.points, torch.tensor([[5.2, 8.7, 2.3]]), atol=1e-5, rtol=0)
    assert lift.counts().sum() == 1 and lift.counts()[0, 50, 57] == 1


def test_zero_depth_outside_grid_and_outside_zbound_are_dropped():
    k = intrinsics(100.0, 88.0, 32.0)
    pose = rigid(EGO_FROM_CAM_AXES, [0.0, 0.0, 1.5])
    depth = np.zeros((4, 11))
    depth[1, 5] = 10.0  # v = 24: z = 1.5 + 0.8 = 2.3, kept
    depth[0, 5] = 10.0  # v = 8: z = 1.5 + 2.4 = 3.9 >= zmax 3, dropped
    depth[3, 5] = 40.0  # v = 56: z = 1.5 - 9.6, below zmin, dropped
    depth[2, 5] = 25.0  # x = 25 > xmax 20, dropped
    depth[2, 6] = 19.9  # x = 19.9: last row of the grid, kept; u = 104 -> y = -19.9*0.16 = -3.184
    lift = lidar_lift_indices(*single_camera(depth, k, pose), 16, XB, YB, ZB)
    i_kept = [int(b) // 80 for b in lift.bev_index]
    assert sorted(lift.feature_index.tolist()) == [1 * 11 + 5, 2 * 11 + 6]
    assert sorted(i_kept) == [60, 79]
    # zbound is [zmin, zmax) on the point's z (1.26 here), not on the camera's height.
    depth = np.zeros((4, 11))
    depth[3, 5] = 1.0  # v = 56: z = 1.5 - 0.24 = 1.26
    assert len(lidar_lift_indices(*single_camera(depth, k, pose), 16, XB, YB, (1.25, 3.0)).bev_index) == 1
    assert len(lidar_lift_indices(*single_camera(depth, k, pose), 16, XB, YB, (-1.0, 1.25)).bev_index) == 0


def reference_lift(depth, inv_k, pose, factor, xb, yb, zb, margin=1e-4):
    """float64 loop over every cell -> ({flat cell: bev index}, set of cells too near a boundary)."""
    B, N, h, w = depth.shape
    H, W = round((xb[1] - xb[0]) / xb[2]), round((yb[1] - yb[0]) / yb[2])
    kept, ambiguous = {}, set()
    for b in range(B):
        for n in range(N):
            for r in range(h):
                for c in range(w):
                    flat = ((b * N + n) * h + r) * w + c
                    delta = float(depth[b, n, r, c])
                    if delta <= 0:
                        continue
                    p = delta * inv_k[b, n] @ np.array([(c + 0.5) * factor, (r + 0.5) * factor, 1.0])
                    x, y, z = pose[b, n, :3, :3] @ p + pose[b, n, :3, 3]
                    fi, fj = (x - xb[0]) / xb[2], (y - yb[0]) / yb[2]
                    near = [abs(v - round(v)) < margin for v in (fi, fj)] + [
                        abs(z - zb[0]) < margin,
                        abs(z - zb[1]) < margin,
                    ]
                    if any(near):
                        ambiguous.add(flat)
                        continue
                    i, j = math.floor(fi), math.floor(fj)
                    if 0 <= i < H and 0 <= j < W and zb[0] <= z < zb[1]:
                        kept[flat] = b * H * W + i * W + j
    return kept, ambiguous


def random_rig(seed, B=2, N=3, h=4, w=11, factor=16):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.5, 45.0, size=(B, N, h, w))
    depth[rng.random(depth.shape) < 0.3] = 0.0
    depth = depth.astype(np.float16).astype(np.float64)  # the stored precision (spec §4)
    ks = np.empty((B, N, 3, 3))
    poses = np.empty((B, N, 4, 4))
    for b in range(B):
        for n in range(N):
            ks[b, n] = intrinsics(rng.uniform(80, 300), rng.uniform(60, 110), rng.uniform(20, 40))
            pitch = rng.uniform(-0.1, 0.1)
            tilt = np.array([[1, 0, 0], [0, math.cos(pitch), -math.sin(pitch)], [0, math.sin(pitch), math.cos(pitch)]])
            rot = yaw(rng.uniform(-math.pi, math.pi)) @ EGO_FROM_CAM_AXES @ tilt
            poses[b, n] = rigid(rot, [rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(1.4, 1.9)])
    return depth, np.linalg.inv(ks), poses


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_a_float64_loop_over_cells(seed):
    depth, inv_k, poses = random_rig(seed)
    xb, yb, zb = (-30.0, 30.0, 0.5), (-25.0, 35.0, 0.25), (-1.0, 2.5)
    lift = lidar_lift_indices(
        torch.tensor(depth, dtype=torch.float16),
        torch.tensor(inv_k, dtype=torch.float32),
        torch.tensor(poses, dtype=torch.float32),
        16,
        xb,
        yb,
        zb,
    )
    kept, ambiguous = reference_lift(depth, inv_k, poses, 16, xb, yb, zb)
    pairs = zip(lift.feature_index.tolist(), lift.bev_index.tolist(), strict=True)
    got = {f: b for f, b in pairs if f not in ambiguous}
    assert len(kept) > 20 and len(kept) < (depth > 0).sum()  # the case keeps some and drops some
    assert got == kept
    assert lift.feature_index.dtype == lift.bev_index.dtype == torch.int64


def test_float64_inputs_stay_float64_and_autocast_does_not_touch_the_geometry():
    depth, inv_k, poses = random_rig(4)
    args = (torch.tensor(depth), torch.tensor(inv_k), torch.tensor(poses), 16, (-30, 30, 0.5), (-30, 30, 0.5))
    assert lidar_lift_indices(*args).points.dtype == torch.float64
    f32 = [a.float() if isinstance(a, torch.Tensor) else a for a in args]
    plain = lidar_lift_indices(*f32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        auto = lidar_lift_indices(*f32)
    assert auto.points.dtype == torch.float32
    assert torch.equal(plain.bev_index, auto.bev_index) and torch.equal(plain.points, auto.points)


def test_bev_aug_equals_folding_it_into_grid_from_cam():
    depth, inv_k, poses = random_rig(5)
    aug = np.stack([rigid(yaw(0.4), [0, 0, 0]), np.diag([1.0, -1.0, 1.0, 1.0]) @ rigid(yaw(-1.1), [0, 0, 0])])
    def t(a):
        return torch.tensor(a, dtype=torch.float32)
    bounds = ((-30, 30, 0.5), (-30, 30, 0.5))
    a = lidar_lift_indices(t(depth), t(inv_k), t(poses), 16, *bounds, bev_aug=t(aug))
    b = lidar_lift_indices(t(depth), t(inv_k), t(aug[:, None] @ poses), 16, *bounds)
    assert torch.equal(a.feature_index, b.feature_index) and torch.equal(a.bev_index, b.bev_index)


def test_frustum_points_lie_on_the_cell_rays_at_the_bin_depths():
    assert num_depth_bins((4.0, 45.0, 1.0)) == 41
    assert depth_bin_values((4.0, 45.0, 1.0)).tolist() == [float(v) for v in range(4, 45)]
    assert num_depth_bins((4.0, 45.0, 0.5)) == 82
    _, inv_k, poses = random_rig(6, B=2, N=2)
    h, w, factor, bins = 4, 11, 16, (4.0, 45.0, 1.0)
    xb, yb, zb = (-30.0, 30.0, 0.5), (-30.0, 30.0, 0.5), (-1.0, 2.5)
    lift = frustum_lift_indices(
        torch.tensor(inv_k, dtype=torch.float32),
        torch.tensor(poses, dtype=torch.float32),
        factor,
        (h, w),
        xb,
        yb,
        zb,
        bins,
    )
    D = 41
    f = lift.feature_index.numpy()
    b, n, k, r, c = f // (2 * D * h * w), f // (D * h * w) % 2, f // (h * w) % D, f // w % h, f % w
    assert 0 < len(f) < 2 * 2 * D * h * w
    p = lift.points.double().numpy()
    for q in range(0, len(f), 7):
        m = poses[b[q], n[q]]
        p_cam = m[:3, :3].T @ (p[q] - m[:3, 3])  # back to the camera frame
        ray = inv_k[b[q], n[q]] @ [(c[q] + 0.5) * factor, (r[q] + 0.5) * factor, 1.0]
        np.testing.assert_allclose(p_cam, (4.0 + k[q]) * ray, atol=1e-4)
        i, j = math.floor((p[q, 0] + 30) / 0.5), math.floor((p[q, 1] + 30) / 0.5)
        assert lift.bev_index[q] == b[q] * 120 * 120 + i * 120 + j
    # Every (cell, bin) the loop keeps is in the lift, and nothing else.
    full_depth = np.broadcast_to(np.arange(4.0, 45.0)[:, None, None], (D, h, w))
    for kk in range(D):
        plane = np.broadcast_to(full_depth[kk], (2, 2, h, w))
        kept, ambiguous = reference_lift(plane, inv_k, poses, factor, xb, yb, zb)
        cells = zip(b, n, k, r, c, strict=True)
        mine = {(bb * 2 + nn) * h * w + rr * w + cc for bb, nn, kb, rr, cc in cells if kb == kk}
        assert {x for x in mine if x not in ambiguous} == set(kept)


def test_shape_checks():
    with pytest.raises(ValueError, match="grid_from_cam"):
        lidar_lift_indices(torch.ones(1, 2, 4, 11), torch.eye(3).expand(1, 2, 3, 3), torch.eye(4)[None], 16, XB, YB)
    with pytest.raises(ValueError, match="bev_aug"):
        lidar_lift_indices(
            torch.ones(1, 1, 4, 11),
            torch.eye(3)[None, None],
            torch.eye(4)[None, None],
            16,
            XB,
            YB,
            bev_aug=torch.eye(4),
        )
