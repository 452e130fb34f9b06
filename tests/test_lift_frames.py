"""The LiDAR-aided lift end to end on hand-made tables: frames.grid_from_cam (float64) then the
model's lift (float32), against BEV cells worked out by hand, with and without ego motion."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pyquaternion import Quaternion

from handmade import VERSION, make_dataset, set_ego_pose
from laptnet_cli.frames import camera_geometry, grid_from_cam
from laptnet_cli.model.lift import lidar_lift_indices
from laptnet_cli.nuscenes import NuScenesDataset
from laptnet_cli.preprocessing import ImagePreprocessing

SAMPLE = "scene-0001_k0"
GRID = ((-50.0, 50.0, 0.5), (-50.0, 50.0, 0.5))
# 800 x 450 images cropped to 448 x 800 at scale 1: K' = K (fx = fy = 800, cx = 400, cy = 225).
PREP = ImagePreprocessing((800, 450), (448, 800), 1.0, (0, 0, 800, 448))


def _lift_one_cell(dataset, depth_value=10.1, row=13, col=24, factor=16):
    sample = dataset.sample(SAMPLE)
    _, k = camera_geometry(dataset, sample, PREP, cameras=["CAM_FRONT"])
    to_grid = grid_from_cam(dataset, sample, cameras=["CAM_FRONT"])
    depth = torch.zeros(1, 1, 448 // factor, 800 // factor)
    depth[0, 0, row, col] = depth_value
    lift = lidar_lift_indices(
        depth, torch.from_numpy(np.linalg.inv(k)).float()[None], torch.from_numpy(to_grid).float()[None], factor, *GRID
    )
    assert lift.feature_index.tolist() == [row * (800 // factor) + col]
    flat = int(lift.bev_index[0])
    return divmod(flat, 200), lift.points[0].double().numpy()


def test_without_ego_motion(tmp_path):
    # LiDAR-time and camera-time ego poses equal (heading 180 deg, no pitch/roll): grid_from_cam is
    # ego_from_cam. Cell (13, 24) has centre (u, v) = (392, 216): ray (-0.01, -0.01125, 1); at 10.1 m
    # p_cam = (-0.101, -0.113625, 10.1). CAM_FRONT sits at ego (1.5, 0, 1.5) looking along +x with
    # image x along -y and image y along -z: p = (11.6, 0.101, 1.613625), cell (123, 100).
    root = make_dataset(tmp_path / "data")
    pose = Quaternion(axis=[0, 0, 1], degrees=180).elements
    set_ego_pose(root, "ep_scene-0001_lk0", (4000.0, 3000.0, 0.5), pose)
    set_ego_pose(root, "ep_scene-0001_k0_cam", (4000.0, 3000.0, 0.5), pose)
    (i, j), point = _lift_one_cell(NuScenesDataset(root, VERSION, use_cache=False))
    np.testing.assert_allclose(point, [11.6, 0.101, 1.613625], atol=1e-4)
    assert (i, j) == (123, 100)


def test_with_ego_motion_between_camera_and_lidar_time(tmp_path):
    # LiDAR pose: heading 90 deg with pitch 10 and roll 5 (dropped by the grid frame); camera-time
    # pose 2 m further along the heading and turned 90 deg more (tests/test_frames.py works out the
    # matrix): the camera sits at grid (2, 1.5, 1.5), image x -> +x, optical axis -> +y, image y -> -z.
    # p = (2 - 0.101, 1.5 + 10.1, 1.5 + 0.113625) = (1.899, 11.6, 1.613625): cell (103, 123).
    root = make_dataset(tmp_path / "data")
    lidar_q = (
        Quaternion(axis=[0, 0, 1], degrees=90)
        * Quaternion(axis=[0, 1, 0], degrees=10)
        * Quaternion(axis=[1, 0, 0], degrees=5)
    )
    set_ego_pose(root, "ep_scene-0001_lk0", (4000.0, 3000.0, 0.5), lidar_q.elements)
    set_ego_pose(root, "ep_scene-0001_k0_cam", (4000.0, 3002.0, 0.5), Quaternion(axis=[0, 0, 1], degrees=180).elements)
    (i, j), point = _lift_one_cell(NuScenesDataset(root, VERSION, use_cache=False))
    np.testing.assert_allclose(point, [1.899, 11.6, 1.613625], atol=1e-4)
    assert (i, j) == (103, 123)
    # Ignoring the ego motion (the paper's E_k alone) would put it 2 m and a quarter turn away.
    assert (i, j) != (123, 100)


@pytest.mark.parametrize("depth_value", [0.0])
def test_a_cell_without_depth_is_dropped(tmp_path, depth_value):
    root = make_dataset(tmp_path / "data")
    dataset = NuScenesDataset(root, VERSION, use_cache=False)
    sample = dataset.sample(SAMPLE)
    _, k = camera_geometry(dataset, sample, PREP, cameras=["CAM_FRONT"])
    depth = torch.full((1, 1, 28, 50), depth_value)
    lift = lidar_lift_indices(
        depth,
        torch.from_numpy(np.linalg.inv(k)).float()[None],
        torch.from_numpy(grid_from_cam(dataset, sample, ["CAM_FRONT"])).float()[None],
        16,
        *GRID,
    )
    assert lift.feature_index.numel() == 0


def _dilate(mask: np.ndarray) -> np.ndarray:
    """Cells within Chebyshev distance 1 of a True cell."""
    out = mask.copy()
    padded = np.pad(mask, 1)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            out |= padded[1 + di : 1 + di + mask.shape[0], 1 + dj : 1 + dj + mask.shape[1]]
    return out


def test_lifted_cells_of_visible_boxes_fall_in_or_next_to_their_footprints(train_inputs):
    """On the synthetic world: the feature cells that look at a nearby vehicle (centre inside the
    box's projected image rectangle, pooled depth within the box's depth range; boxes and chain from
    the raw tables with pyquaternion) lift into vehicle GT cells or their 8 neighbours."""
    import json

    from laptnet_cli.batches.reader import SampleReader
    from laptnet_cli.conventions import CAMERA_CHANNELS
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.gt.format import GroundTruth

    root = train_inputs["root"] / "v1.0-synth"
    tables = {
        n: {r["token"]: r for r in json.loads((root / f"{n}.json").read_text())}
        for n in ("sample_data", "ego_pose", "calibrated_sensor", "sensor", "sample_annotation", "instance", "category")
    }
    channel = {c["token"]: tables["sensor"][c["sensor_token"]]["channel"] for c in tables["calibrated_sensor"].values()}
    gt, depth = GroundTruth.open(train_inputs["gt"]), DepthMaps.open(train_inputs["depth"])
    reader = SampleReader(
        NuScenesDataset(train_inputs["root"], "v1.0-synth"),
        gt.out,
        depth.out,
        ("vehicle",),
        (16, 8),
        depth.preprocessing,
        gt.grid,
    )
    prep = depth.preprocessing
    r, (x0, y0) = prep.resize, prep.crop[:2]
    scale = np.array([[r, 0, -x0], [0, r, -y0], [0, 0, 1.0]])
    grid = gt.grid
    checked = inside = 0
    for token in gt.tokens:
        inputs, _, _ = reader.lift_inputs(token)
        near = _dilate(gt.grids(token)["vehicle"])
        sds = {
            channel[sd["calibrated_sensor_token"]]: sd
            for sd in tables["sample_data"].values()
            if sd["sample_token"] == token and sd["is_key_frame"]
        }
        boxes = [
            a
            for a in tables["sample_annotation"].values()
            if a["sample_token"] == token
            and tables["category"][tables["instance"][a["instance_token"]]["category_token"]]["name"].startswith(
                "vehicle."
            )
        ]
        for d in (16, 8):
            lift = lidar_lift_indices(
                torch.from_numpy(inputs[f"depth_{d}"])[None],
                torch.from_numpy(inputs["inv_intrinsics"])[None],
                torch.from_numpy(inputs["grid_from_cam"])[None],
                d,
                grid.xbound,
                grid.ybound,
            )
            bev_of = dict(zip(lift.feature_index.tolist(), lift.bev_index.tolist(), strict=True))
            h, w = prep.final_dim[0] // d, prep.final_dim[1] // d
            for k, cam in enumerate(CAMERA_CHANNELS):
                sd = sds[cam]
                calib = tables["calibrated_sensor"][sd["calibrated_sensor_token"]]
                pose = tables["ego_pose"][sd["ego_pose_token"]]
                k_prime = scale @ np.array(calib["camera_intrinsic"])
                for box in boxes:
                    wdt, lng, hgt = box["size"]
                    corners = np.array(
                        [
                            [sx * lng / 2, sy * wdt / 2, sz * hgt / 2]
                            for sx in (-1, 1)
                            for sy in (-1, 1)
                            for sz in (-1, 1)
                        ]
                    )
                    pts = (
                        Quaternion(box["rotation"]).rotation_matrix @ corners.T + np.array(box["translation"])[:, None]
                    )
                    pts = Quaternion(pose["rotation"]).rotation_matrix.T @ (
                        pts - np.array(pose["translation"])[:, None]
                    )
                    pts = Quaternion(calib["rotation"]).rotation_matrix.T @ (
                        pts - np.array(calib["translation"])[:, None]
                    )
                    if pts[2].min() <= 1.0 or pts[2].max() > 25.0:
                        continue
                    uv = k_prime @ pts
                    u, v = uv[0] / uv[2], uv[1] / uv[2]
                    cu, cv = (u.min() + u.max()) / 2, (v.min() + v.max()) / 2
                    hu, hv = (u.max() - u.min()) * 0.25, (v.max() - v.min()) * 0.25  # the middle half
                    for rr in range(h):
                        for cc in range(w):
                            uc, vc = (cc + 0.5) * d, (rr + 0.5) * d
                            z = inputs[f"depth_{d}"][k, rr, cc]
                            if (
                                abs(uc - cu) > hu
                                or abs(vc - cv) > hv
                                or not (pts[2].min() - 0.5 <= z <= pts[2].max() + 0.5)
                            ):
                                continue
                            flat = (k * h + rr) * w + cc
                            if flat not in bev_of:
                                continue
                            checked += 1
                            i, j = divmod(bev_of[flat], grid.W)
                            inside += bool(near[i, j])
    assert checked > 50
    assert inside / checked > 0.95, (inside, checked)
