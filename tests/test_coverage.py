"""laptnet coverage: counts equal the model's own lift, and an independent float64 lift from the
raw JSON tables (pyquaternion, spec §6 written out again)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from pyquaternion import Quaternion

from laptnet_cli.cli import main
from laptnet_cli.errors import LaptnetError
from stage_args import stage_args

VERSION = "v1.0-synth"


def _coverage(train_inputs, out):
    main(stage_args("coverage", train_inputs, "--out", str(out)))
    manifest = json.loads((out / "manifest.json").read_text())
    table = pd.concat([pd.read_parquet(out / s["file"]) for s in manifest["shards"]])
    return manifest, table


def test_coverage_counts_are_the_models_pooled_point_indices(train_inputs, tmp_path, monkeypatch):
    from laptnet_cli.batches.collate import collate
    from laptnet_cli.batches.reader import SampleReader
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.model import ModelConfig, build_model
    from laptnet_cli.model import laptnet as laptnet_module
    from laptnet_cli.nuscenes import NuScenesDataset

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


def _reached_by_loop(out, gt_dir, bands=((0, 20), (20, 35), (35, 50))):
    """GT cells and reached GT cells per class and region ("all", then each band), counted sample by
    sample from the count shards (pyarrow) and the GT shards, with no einsum / matmul."""
    import pyarrow.parquet as pq

    from laptnet_cli.gt.format import GroundTruth

    manifest = json.loads((out / "manifest.json").read_text())
    gt = GroundTruth.open(gt_dir)
    g = manifest["grid"]
    (xmin, _, dx), (ymin, _, dy), h, w = g["xbound"], g["ybound"], g["H"], g["W"]
    dist = np.array([[np.hypot(xmin + (i + 0.5) * dx, ymin + (j + 0.5) * dy) for j in range(w)] for i in range(h)])
    regions = [np.ones((h, w), bool)] + [(dist >= lo) & (dist < hi) for lo, hi in bands]
    totals = {c: [0] * len(regions) for c in gt.classes}
    reached = {d: {c: [0] * len(regions) for c in gt.classes} for d in manifest["downsample"]}
    rows = 0
    for shard in manifest["shards"]:
        table = pq.read_table(out / shard["file"]).to_pylist()
        for row in table:
            rows += 1
            grids = gt.grids(row["sample_token"])
            for c in gt.classes:
                for k, region in enumerate(regions):
                    totals[c][k] += int((grids[c] & region).sum())
                    for d in manifest["downsample"]:
                        count = np.frombuffer(row[f"count_{d}"], "<u2").reshape(h, w)
                        reached[d][c][k] += int((grids[c] & region & (count > 0)).sum())
    assert rows == manifest["rows"]
    return manifest, totals, reached


def test_coverage_reached_is_the_fraction_of_gt_cells_counted_sample_by_sample(train_inputs, tmp_path):
    from laptnet_cli.coverage.stage import coverage

    out = tmp_path / "cov"
    summary = coverage(train_inputs["root"], VERSION, train_inputs["depth"], train_inputs["gt"], out, shard_size=5,
                       progress=False)
    manifest, totals, reached = _reached_by_loop(out, train_inputs["gt"])
    assert len(manifest["shards"]) == 3 and summary["counted"] == 12
    expect = {c: {str(d): reached[d][c][0] / totals[c][0] for d in (16, 8)} for c in totals if totals[c][0]}
    assert manifest["reached"] == expect  # exact: the same integer ratios
    names = ["all", "0-20m", "20-35m", "35-50m"]
    for d in (16, 8):
        for c in totals:
            got = summary["fractions"][d][c]
            assert list(got) == names
            for k, name in enumerate(names):
                assert got[name] == (reached[d][c][k] / totals[c][k] if totals[c][k] else None), (d, c, name)
    # Issue 23: a bool einsum gave the fraction of samples with any reached cell (100 % here).
    vehicle = manifest["reached"]["vehicle"]
    assert 0 < vehicle["16"] < 0.5 and 0 < vehicle["8"] < 0.5
    assert all(0 <= f <= 1 for per_class in manifest["reached"].values() for f in per_class.values())


def test_coverage_resumed_run_gives_the_full_dataset_fractions(train_inputs, tmp_path):
    from laptnet_cli.coverage.stage import coverage

    out = tmp_path / "cov"

    def run():
        return coverage(train_inputs["root"], VERSION, train_inputs["depth"], train_inputs["gt"], out, shard_size=5,
                        progress=False)

    first = run()
    data = (out / "manifest.json").read_bytes()
    (out / "manifest.json").unlink()
    (out / "part-00001.parquet").unlink()
    resumed = run()
    assert resumed["computed"] == 5 and resumed["counted"] == 12  # two shards kept, counted again from disk
    assert (out / "manifest.json").read_bytes() == data
    assert resumed["fractions"] == first["fractions"]
    finished = run()  # a finished folder: nothing computed, the same figures, the manifest untouched
    assert finished["computed"] == 0 and finished["fractions"] == first["fractions"]
    assert (out / "manifest.json").read_bytes() == data and not finished["wrote_manifest"]
    manifest, totals, reached = _reached_by_loop(out, train_inputs["gt"])
    assert manifest["reached"]["vehicle"]["16"] == reached[16]["vehicle"][0] / totals["vehicle"][0]


# --- the sharded-stage runner: workers, job arrays, --on-error (issue 21) ------------------------------
def _files(out):
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}


def test_coverage_workers_and_job_arrays_write_the_same_bytes(train_inputs, tmp_path, capsys):
    def run(out, *extra):
        main(stage_args("coverage", train_inputs, "--out", str(out), "--shard-size", "5", *extra))
        return " ".join(capsys.readouterr().err.split())  # rich wraps its lines

    run(tmp_path / "one", "--workers", "1")
    one = _files(tmp_path / "one")
    assert sorted(one) == ["manifest.json", "part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]
    run(tmp_path / "two", "--workers", "2")
    assert _files(tmp_path / "two") == one
    first = run(tmp_path / "array", "--shard-index", "0", "--num-shards", "2", "--workers", "1")
    assert "shards of other jobs are still missing" in first and not (tmp_path / "array" / "manifest.json").exists()
    last = run(tmp_path / "array", "--shard-index", "1", "--num-shards", "2", "--workers", "2")
    assert "wrote" in last and "(12 samples)" in last  # the last job's table covers the other job's shards too
    assert _files(tmp_path / "array") == one  # its "reached" too: counted from every shard


def test_coverage_on_error_skip_leaves_out_an_unreadable_sample(train_inputs, tmp_path, monkeypatch, capsys):
    from laptnet_cli.coverage.stage import coverage
    from laptnet_cli.depth.format import DepthMaps

    clean = tmp_path / "clean"
    coverage(train_inputs["root"], VERSION, train_inputs["depth"], train_inputs["gt"], clean, shard_size=5,
             progress=False)
    bad = json.loads((clean / "manifest.json").read_text())["shards"]
    bad = pd.read_parquet(clean / bad[1]["file"])["sample_token"][2]
    real = DepthMaps.get

    def get(self, token):
        if token == bad:
            raise LaptnetError(f"{self.out}/part-00000.parquet: cannot read shard (damaged row)")
        return real(self, token)

    monkeypatch.setattr(DepthMaps, "get", get)
    out, args = tmp_path / "cov", stage_args("coverage", train_inputs, "--out", str(tmp_path / "cov"),
                                             "--shard-size", "5", "--workers", "1")
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 2 and "damaged row" in " ".join(capsys.readouterr().err.split())
    main([*args, "--on-error", "skip"])
    assert f"{bad}: " in " ".join(capsys.readouterr().err.split())
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["rows"] == 11 and [e["sample_token"] for e in manifest["skipped"]] == [bad]
    _, totals, reached = _reached_by_loop(out, train_inputs["gt"])  # over the 11 samples written
    assert manifest["reached"]["vehicle"]["16"] == reached[16]["vehicle"][0] / totals["vehicle"][0]
    monkeypatch.undo()
    main(args)  # a run that may not skip computes the shard again: the folder of a clean run
    assert _files(out) == _files(clean)
