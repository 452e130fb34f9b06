"""precompute-depth on the synthetic world (fixture ``synth_root``): depths agree with the placed objects.

Expected values come from the dataset's own tables (annotation boxes, poses, calibrations) via
pyquaternion, not from laptnet code; the maps are read back from the command's output.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from laptnet_cli.cli import main
from laptnet_cli.depth import DepthMaps
from oracles import require

VERSION = "v1.0-synth"


@pytest.fixture(scope="module")
def synth_depth(synth_root, tmp_path_factory):
    """Reader per nsweeps setting, factors 16 and 8."""
    cache = {}

    def run(nsweeps):
        if nsweeps not in cache:
            out = tmp_path_factory.mktemp(f"synth_depth_{nsweeps}")
            main(["precompute-depth", "--dataroot", str(synth_root), "--version", VERSION, "--out", str(out),
                  "--nsweeps", str(nsweeps), "--downsample", "16", "--downsample", "8", "--workers", "1"])
            cache[nsweeps] = DepthMaps.open(out)
        return cache[nsweeps]

    return run


def _tables(root):
    vdir = Path(root) / VERSION
    names = ("sample_data", "ego_pose", "calibrated_sensor", "sample_annotation", "sensor", "attribute", "instance",
             "category")
    return {n: {r["token"]: r for r in json.loads((vdir / f"{n}.json").read_text())} for n in names}


def car_views(root, cameras):
    """Unoccluded cars 3-15 m in front of a camera: (sample, camera index, cell r, c, near z, centre z, attrs).

    Camera frame at the camera's own time (devkit chain with pyquaternion); K' = S K by hand with
    the LSS eval transform for the dataset's image size. A car counts as occluded when another
    box nearer than its centre projects within one cell of its centre.
    """
    from pyquaternion import Quaternion

    t = _tables(root)
    channel = {c["token"]: t["sensor"][c["sensor_token"]]["channel"] for c in t["calibrated_sensor"].values()}
    anns_of = {}
    for a in t["sample_annotation"].values():
        anns_of.setdefault(a["sample_token"], []).append(a)
    key_sd = {}
    for sd in t["sample_data"].values():
        if sd["is_key_frame"]:
            key_sd[(sd["sample_token"], channel[sd["calibrated_sensor_token"]])] = sd
    views = []
    for sample_token, anns in anns_of.items():
        for ci, cam in enumerate(cameras):
            sd = key_sd[(sample_token, cam)]
            ep, cs = t["ego_pose"][sd["ego_pose_token"]], t["calibrated_sensor"][sd["calibrated_sensor_token"]]
            W, H = sd["width"], sd["height"]
            r = max(128 / H, 352 / W)
            y0, x0 = int(0.89 * int(H * r)) - 128, int(max(0, int(W * r) - 352) / 2)
            Kp = np.array([[r, 0, -x0], [0, r, -y0], [0, 0, 1]]) @ np.array(cs["camera_intrinsic"])
            r_ego, r_cam = Quaternion(ep["rotation"]).rotation_matrix, Quaternion(cs["rotation"]).rotation_matrix

            def to_cam(p, r_cam=r_cam, r_ego=r_ego, ep=ep, cs=cs):
                return (r_cam.T @ (r_ego.T @ (np.asarray(p).T - np.c_[ep["translation"]]) - np.c_[cs["translation"]])).T

            boxes = []
            for a in anns:
                w, length, h = a["size"]
                local = np.array([[sx * length / 2, sy * w / 2, sz * h / 2]
                                  for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
                corners = to_cam(local @ Quaternion(a["rotation"]).rotation_matrix.T + a["translation"])
                boxes.append((a, to_cam(np.array([a["translation"]]))[0], corners))
            for a, centre, corners in boxes:
                category = t["category"][t["instance"][a["instance_token"]]["category_token"]]["name"]
                if category != "vehicle.car" or not 3 < centre[2] < 15:
                    continue
                u, v = (Kp @ (centre / centre[2]))[:2]
                if not (0 <= u < 352 and 0 <= v < 128):
                    continue
                occluded = False
                for b, _, other in boxes:
                    if b is a or other[:, 2].min() >= centre[2] or (other[:, 2] <= 0.1).any():
                        continue
                    pu = Kp @ (other / other[:, 2:3]).T
                    if pu[0].min() - 16 <= u <= pu[0].max() + 16 and pu[1].min() - 16 <= v <= pu[1].max() + 16:
                        occluded = True
                if not occluded:
                    attrs = {t["attribute"][x]["name"] for x in a["attribute_tokens"]}
                    views.append((sample_token, ci, int(v // 16), int(u // 16), corners[:, 2].min(), centre[2], attrs))
    return views


def test_car_depth_is_its_near_face(synth_root, synth_depth):
    """At a car's projected centre, the pooled depth lies between its nearest corner and its centre,
    close to the near face."""
    depth = synth_depth(1)
    views = car_views(synth_root, depth.cameras)
    assert len(views) >= 10
    got = np.array([depth.get(s).maps[16][ci, r, c] for s, ci, r, c, *_ in views])
    near = np.array([v[4] for v in views])
    centre = np.array([v[5] for v in views])
    inside = (got >= near - 0.15) & (got <= centre)
    assert inside.mean() >= 0.9, list(zip(near, got, centre, strict=True))
    # Nearer to the near face than to the centre for most cars.
    frac = (got[inside] - near[inside]) / (centre[inside] - near[inside])
    assert np.median(frac) < 0.5


def test_more_sweeps_raise_coverage_and_static_cars_stay_put(synth_root, synth_depth):
    one, three = synth_depth(1), synth_depth(3)
    assert one.tokens == three.tokens
    cells1 = cells3 = 0
    for (_, a), (_, b) in zip(one, three, strict=True):
        for d in (16, 8):
            # The key-frame points are a subset of the three sweeps: never deeper, never emptier.
            assert ((b.maps[d] <= a.maps[d]) | (a.maps[d] == 0)).all()
            assert ((b.maps[d] > 0) | (a.maps[d] == 0)).all()
        cells1 += int((a.maps[8] > 0).sum())
        cells3 += int((b.maps[8] > 0).sum())
        assert (b.n_points >= a.n_points).all()
    assert cells3 > cells1
    # Parked cars: the earlier sweeps, motion compensated, hit the same near face.
    parked = [v for v in car_views(synth_root, one.cameras) if "vehicle.parked" in v[6]]
    assert len(parked) >= 10
    diffs = np.array([float(one.get(s).maps[16][ci, r, c]) - float(three.get(s).maps[16][ci, r, c])
                      for s, ci, r, c, *_ in parked])
    # (A moving actor seen in an earlier sweep may still sit in front of one: allow a few.)
    assert np.mean(np.abs(diffs) < 0.2) >= 0.93, diffs


@pytest.mark.oracle
def test_synth_point_sets_match_the_devkit(synth_root):
    """The devkit's map_pointcloud_to_image on the synthetic dataset keeps the points our chain keeps."""
    nuscenes = require("nuscenes.nuscenes")
    from laptnet_cli.frames import camera_geometry
    from laptnet_cli.nuscenes import NuScenesDataset, lidar_sweeps
    from laptnet_cli.preprocessing import ImagePreprocessing

    nusc = nuscenes.NuScenes(version=VERSION, dataroot=str(synth_root), verbose=False)
    ds = NuScenesDataset(synth_root, VERSION)
    sample = ds.samples()[5]
    cam0 = ds.channel_data(sample.token, "CAM_FRONT")
    W, H = cam0.width, cam0.height
    identity = ImagePreprocessing((W, H), (H, W), 1.0, (0, 0, W, H))  # K' = K: raw image pixels
    (points, global_from_lidar, _), = lidar_sweeps(ds, sample.data["LIDAR_TOP"], 1)
    cam_from_global, Ks = camera_geometry(ds, sample, identity)
    for c, cam in enumerate(("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK",
                             "CAM_BACK_RIGHT")):
        dk_pts, dk_depth, _ = nusc.explorer.map_pointcloud_to_image(sample.data["LIDAR_TOP"], sample.data[cam])
        mat = cam_from_global[c] @ global_from_lidar
        p = points[:, :3].astype(np.float64) @ mat[:3, :3].T + mat[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = Ks[c, 0, 0] * p[:, 0] / p[:, 2] + Ks[c, 0, 1] * p[:, 1] / p[:, 2] + Ks[c, 0, 2]
            v = Ks[c, 1, 1] * p[:, 1] / p[:, 2] + Ks[c, 1, 2]
        mask = (p[:, 2] > 1) & (u > 1) & (u < W - 1) & (v > 1) & (v < H - 1)
        assert mask.sum() > 100 and mask.sum() == dk_pts.shape[1]
        np.testing.assert_allclose(np.column_stack([u[mask], v[mask], p[mask, 2]]),
                                   np.column_stack([dk_pts[0], dk_pts[1], dk_depth]), atol=0.05)
