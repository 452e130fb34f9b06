"""laptnet coverage: counts equal the model's own lift, and an independent float64 lift from the
raw JSON tables (pyquaternion, spec §6 written out again)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from pyquaternion import Quaternion

from laptnet_cli.cli import main
from stage_args import stage_args

VERSION = "v1.0-synth"


def _coverage(train_inputs, out):
    main(stage_args("coverage", train_inputs, "--out", str(out)))
    manifest = json.loads((out / "manifest.json").read_text())
    table = pd.concat([pd.read_parquet(out / s["file"]) for s in manifest["shards"]])
    return manifest, table


def test_coverage_counts_are_the_models_pooled_point_indices(train_inputs, tmp_path, monkeypatch):
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.model import ModelConfig, build_model
    from laptnet_cli.model import laptnet as laptnet_module
    from laptnet_cli.nuscenes import NuScenesDataset
    from laptnet_cli.train.batches import SampleReader, collate

    manifest, table = _coverage(train_inputs, tmp_path / "cov")
    assert manifest["format"] == "laptnet-coverage" and manifest["downsample"] == [16, 8]
    assert manifest["grid"]["zbound"] == [-10.0, 10.0] and manifest["rows"] == 12
    depth_manifest = json.loads((train_inputs["depth"] / "manifest.json").read_text())
    assert manifest["preprocessing"] == depth_manifest["preprocessing"] and manifest["lidar"] == depth_manifest["lidar"]
    h, w = manifest["grid"]["H"], manifest["grid"]["W"]

    captured = []
    real = laptnet_module.lidar_lift_indices

    def spy(*args, **kwargs):
        lift = real(*args, **kwargs)
        captured.append(lift)
        return lift

    monkeypatch.setattr(laptnet_module, "lidar_lift_indices", spy)
    gt, depth = GroundTruth.open(train_inputs["gt"]), DepthMaps.open(train_inputs["depth"])
    reader = SampleReader(
        NuScenesDataset(train_inputs["root"], VERSION),
        gt.out,
        depth.out,
        gt.classes,
        (16, 8),
        depth.preprocessing,
        gt.grid,
    )
    model = build_model(
        ModelConfig(
            encoder="resnet18",
            encoder_base_width=8,
            channels=8,
            decoder_width=8,
            factors=(16, 8),
            xbound=gt.grid.xbound,
            ybound=gt.grid.ybound,
        )
    )
    tokens = list(table["sample_token"][:3])
    batch = collate([reader.read(t) for t in tokens])
    with torch.no_grad():
        model.eval()(
            batch["images"].float(),
            {d: batch[f"depth_{d}"] for d in (16, 8)},
            batch["inv_intrinsics"],
            batch["grid_from_cam"],
        )
    assert len(captured) == 2  # one lift per factor
    for lift, d in zip(captured, (16, 8), strict=True):
        counts = lift.counts().numpy()  # (B, H, W)
        for b, token in enumerate(tokens):
            row = table[table["sample_token"] == token].iloc[0]
            stored = np.frombuffer(row[f"count_{d}"], "<u2").reshape(h, w)
            assert np.array_equal(stored, counts[b]), (token, d)
            assert stored.sum() > 0


def test_coverage_counts_match_an_independent_float64_lift(train_inputs, tmp_path):
    manifest, table = _coverage(train_inputs, tmp_path / "cov")
    root = Path(train_inputs["root"]) / VERSION
    tables = {
        n: {r["token"]: r for r in json.loads((root / f"{n}.json").read_text())}
        for n in ("sample_data", "ego_pose", "calibrated_sensor", "sensor")
    }
    channel = {c["token"]: tables["sensor"][c["sensor_token"]]["channel"] for c in tables["calibrated_sensor"].values()}
    prep = manifest["preprocessing"]
    r, (x0, y0) = prep["resize"], prep["crop"][:2]
    S = np.array([[r, 0, -x0], [0, r, -y0], [0, 0, 1.0]])
    (xmin, _, dx), (ymin, _, dy) = manifest["grid"]["xbound"], manifest["grid"]["ybound"]
    h, w = manifest["grid"]["H"], manifest["grid"]["W"]
    depth_manifest = json.loads((train_inputs["depth"] / "manifest.json").read_text())
    depth = pd.concat([pd.read_parquet(train_inputs["depth"] / s["file"]) for s in depth_manifest["shards"]])
    cams = depth_manifest["cameras"]
    fh, fw = prep["final_dim"]

    def pose(record):
        return Quaternion(record["rotation"]).rotation_matrix, np.array(record["translation"])

    checked = 0
    for token in table["sample_token"][:4]:
        sds = [sd for sd in tables["sample_data"].values() if sd["sample_token"] == token and sd["is_key_frame"]]
        by_channel = {channel[sd["calibrated_sensor_token"]]: sd for sd in sds}
        lidar_pose = tables["ego_pose"][by_channel["LIDAR_TOP"]["ego_pose_token"]]
        yaw = Quaternion(lidar_pose["rotation"]).yaw_pitch_roll[0]
        rg = Quaternion(axis=[0, 0, 1], radians=yaw).rotation_matrix
        tg = np.array(lidar_pose["translation"])
        for d in (16, 8):
            expect = np.zeros((h, w), np.int64)
            near_edge = np.zeros((h, w), bool)
            for cam in cams:
                sd = by_channel[cam]
                calib = tables["calibrated_sensor"][sd["calibrated_sensor_token"]]
                re_, te = pose(tables["ego_pose"][sd["ego_pose_token"]])
                rc, tc = pose(calib)
                Kp = S @ np.array(calib["camera_intrinsic"])
                row = depth[(depth["sample_token"] == token) & (depth["camera"] == cam)].iloc[0]
                delta = np.frombuffer(row[f"depth_{d}"], "<f2").astype(np.float64).reshape(fh // d, fw // d)
                for rr, cc in zip(*np.nonzero(delta > 0), strict=True):
                    p_cam = delta[rr, cc] * np.linalg.solve(Kp, [(cc + 0.5) * d, (rr + 0.5) * d, 1.0])
                    p_ego = rc @ p_cam + tc
                    p_glob = re_ @ p_ego + te
                    x, y, z = rg.T @ (p_glob - tg)
                    fi, fj = (x - xmin) / dx, (y - ymin) / dy
                    i, j = int(np.floor(fi)), int(np.floor(fj))
                    if 0 <= i < h and 0 <= j < w and -10 <= z < 10:
                        expect[i, j] += 1
                        if min(abs(fi - round(fi)), abs(fj - round(fj))) < 1e-3:
                            near_edge[i, j] = True
            got = np.frombuffer(table[table["sample_token"] == token].iloc[0][f"count_{d}"], "<u2").reshape(h, w)
            differ = got != expect
            assert not (differ & ~near_edge).any(), (token, d, int(differ.sum()))
            checked += int(expect.sum())
    assert checked > 1000
