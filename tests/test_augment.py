"""The image flip (images, depth maps and K' together) and warp_grid (the GT under the BEV augmentation).

The flip must keep every feature cell on its 3D point: cell (r, c) of a flipped sample shows the pixels
of cell (r, w - 1 - c) of the unflipped one, so its lifted point must be that cell's point, which is
computed here by hand from the unflipped sample (spec §6: ``p = grid_from_cam (depth inv(K') (u, v, 1))``
through the cell centre ``u = (c + 0.5) d``, ``v = (r + 0.5) d``).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from laptnet_cli.batches.augment import Augment, bev_augmentation, warp_grid
from laptnet_cli.batches.reader import SampleReader
from laptnet_cli.conventions import GridConfig

VERSION = "v1.0-synth"
FLIP = Augment(image_flip=1.0, bev_rotation=0.0, bev_flip=0.0)


@pytest.fixture(scope="module")
def reader_and_tokens(train_inputs):
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.runtime import load_dataset

    gt, depth = GroundTruth.open(train_inputs["gt"]), DepthMaps.open(train_inputs["depth"])
    dataset = load_dataset(train_inputs["root"], VERSION, None, False)
    reader = SampleReader(dataset, gt.out, depth.out, ["vehicle"], (16, 8), depth.preprocessing, gt.grid,
                          reads=("images", "depth"))
    return reader, gt.tokens[:2]


def _points_by_hand(depth, inv_k, to_grid, d):
    """(N, h, w, 3) float64 grid-frame points of every feature cell (NaN where the depth is 0)."""
    n, h, w = depth.shape
    u, v = (np.arange(w) + 0.5) * d, (np.arange(h) + 0.5) * d
    pix = np.stack(np.broadcast_arrays(u[None, :], v[:, None], 1.0), -1)  # (h, w, 3)
    cam = depth.astype(np.float64)[..., None] * np.einsum("nab,hwb->nhwa", inv_k.astype(np.float64), pix)
    grid = np.einsum("nab,nhwb->nhwa", to_grid[:, :3, :3].astype(np.float64), cam) + to_grid[:, None, None, :3, 3]
    grid[depth == 0] = np.nan
    return grid


def test_a_flipped_samples_lifted_features_land_on_the_mirrored_cells_points(reader_and_tokens):
    from laptnet_cli.model.lift import lidar_lift_indices

    reader, tokens = reader_and_tokens
    grid = reader.grid
    for token in tokens:
        plain, flipped = reader.read(token), reader.read(token, np.random.default_rng(0), FLIP)
        # the image columns and the depth maps mirrored together; the grid frame untouched
        np.testing.assert_array_equal(flipped["images"], plain["images"][..., ::-1])
        np.testing.assert_array_equal(flipped["grid_from_cam"], plain["grid_from_cam"])
        np.testing.assert_array_equal(flipped["target"], plain["target"])
        for d in (16, 8):
            depth_f, depth_p = flipped[f"depth_{d}"], plain[f"depth_{d}"]
            np.testing.assert_array_equal(depth_f, depth_p[..., ::-1])
            n, h, w = depth_f.shape
            expected = _points_by_hand(depth_p, plain["inv_intrinsics"], plain["grid_from_cam"], d)[..., ::-1, :]
            inputs = [torch.from_numpy(flipped[key][None]) for key in (f"depth_{d}", "inv_intrinsics", "grid_from_cam")]
            lift = lidar_lift_indices(*inputs, d, grid.xbound, grid.ybound)  # the model's lift, of the flipped sample
            cells = lift.feature_index.numpy()  # into (1 * N * h * w)
            assert len(cells) > 100
            got = lift.points.double().numpy()
            want = expected.reshape(-1, 3)[cells]
            scale = np.abs(want).max(axis=1, keepdims=True)  # float32 geometry: micrometres at tens of metres
            assert np.all(np.abs(got - want) <= 1e-5 * scale + 1e-5), f"factor {d}: {np.abs(got - want).max()} m"
            # and the flipped K' itself: the ray of flipped cell (r, c) is the unflipped ray of (r, w - 1 - c)
            unit, cam = np.ones((n, h, w), np.float32), np.eye(4)[None].repeat(n, 0)
            rays_f = _points_by_hand(unit, flipped["inv_intrinsics"], cam, d)
            rays_p = _points_by_hand(unit, plain["inv_intrinsics"], cam, d)
            np.testing.assert_allclose(rays_f, rays_p[:, :, ::-1], rtol=0, atol=1e-6)


# --- warp_grid on hand-made cases: a 4 x 4 grid of 1 m cells, centres -1.5, -0.5, 0.5, 1.5 ---------------
SMALL = GridConfig(xbound=(-2.0, 2.0, 1.0), ybound=(-2.0, 2.0, 1.0))
SOURCE = np.arange(1, 17, dtype=np.float32).reshape(1, 4, 4)  # cell (i, j) holds 4 i + j + 1


def test_warp_grid_moves_one_cell_where_the_hand_worked_augmentation_sends_its_centre():
    one = np.zeros((1, 4, 4), np.float32)
    one[0, 3, 2] = 1  # centre (1.5, 0.5)
    # +90 degrees about z: (x, y) -> (-y, x) = (-0.5, 1.5): cell (1, 3)
    out = warp_grid(one, bev_augmentation(90.0, False), SMALL)
    assert np.argwhere(out[0]).tolist() == [[1, 3]]
    # mirror y then +90 degrees: (1.5, -0.5) -> (0.5, 1.5): cell (2, 3)
    out = warp_grid(one, bev_augmentation(90.0, True), SMALL)
    assert np.argwhere(out[0]).tolist() == [[2, 3]]
    # mirror y alone: (1.5, -0.5): cell (3, 1)
    assert np.argwhere(warp_grid(one, bev_augmentation(0.0, True), SMALL)[0]).tolist() == [[3, 1]]


def test_warp_grid_under_45_degrees_takes_the_source_cell_of_each_rotated_back_centre():
    out = warp_grid(SOURCE, bev_augmentation(45.0, False), SMALL)[0]
    # The four corner centres (+-1.5, +-1.5) rotate back by -45 degrees to (+-2.12, 0) or (0, +-2.12): off the grid.
    assert out[0, 0] == out[0, 3] == out[3, 0] == out[3, 3] == 0
    # (1.5, 0.5) -> ((1.5 + 0.5) / sqrt 2, (0.5 - 1.5) / sqrt 2) = (1.41, -0.71): source cell (3, 1), value 14
    assert out[3, 2] == 14
    # (0.5, 0.5) -> (0.71, 0): source (2, 2), value 11;  (-0.5, 1.5) -> (0.71, 1.41): source (2, 3), value 12
    assert out[2, 2] == 11 and out[1, 3] == 12
    assert np.count_nonzero(out) == 12


def test_warp_grid_keeps_each_class_and_dtype_and_the_identity_is_exact():
    two = np.stack([SOURCE[0], SOURCE[0][::-1]]).astype(np.uint8)  # (2, 4, 4)
    out = warp_grid(two, bev_augmentation(90.0, False), SMALL)
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out[0], np.rot90(SOURCE[0]))  # +90 about z: out[i, j] = src[j, 3 - i]
    np.testing.assert_array_equal(out[1], np.rot90(SOURCE[0][::-1]))
    np.testing.assert_array_equal(warp_grid(two, np.eye(4), SMALL), two)


def test_warp_grid_equals_a_cell_by_cell_loop_under_random_augmentations():
    """Every cell of the result against a plain loop: rotate its centre back by inv(A), take the
    source cell holding it, 0 off the grid (a 16 x 12 grid of 0.5 m cells, off-centre, 3 classes)."""
    grid = GridConfig(xbound=(-3.0, 5.0, 0.5), ybound=(-2.0, 4.0, 0.5))
    rng = np.random.default_rng(3)
    src = rng.integers(1, 100, (3, 16, 12)).astype(np.float32)
    for _ in range(5):
        aug = bev_augmentation(rng.uniform(-180.0, 180.0), bool(rng.random() < 0.5))
        inv = np.linalg.inv(aug)
        want = np.zeros_like(src)
        for i in range(16):
            for j in range(12):
                x, y = -3.0 + (i + 0.5) * 0.5, -2.0 + (j + 0.5) * 0.5
                sx, sy = inv[0, 0] * x + inv[0, 1] * y + inv[0, 3], inv[1, 0] * x + inv[1, 1] * y + inv[1, 3]
                si, sj = int(np.floor((sx + 3.0) / 0.5)), int(np.floor((sy + 2.0) / 0.5))
                if 0 <= si < 16 and 0 <= sj < 12:
                    want[:, i, j] = src[:, si, sj]
        np.testing.assert_array_equal(warp_grid(src, aug, grid), want)
