"""`laptnet precompute-depth`: output format, errors, resume, job arrays, workers, the reader."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from depth_world import CAMS, VERSION, make_world
from laptnet_cli.cli import main
from laptnet_cli.depth import DepthMaps, LidarSettings
from laptnet_cli.depth.stage import precompute_depth
from laptnet_cli.errors import LaptnetError
from laptnet_cli.preprocessing import ImagePreprocessing
from laptnet_cli.shards import ShardWriter


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return make_world(tmp_path_factory.mktemp("depthworld"), n_ground=3000, n_wall=3000)


@pytest.fixture(scope="module")
def reference_run(world, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "depth"
    precompute_depth(world, VERSION, out, factors=(16, 8), shard_size=2, progress=False)
    return out


def shard_bytes(out):
    return {p.name: p.read_bytes() for p in sorted(out.glob("part-*.parquet"))}


def run_cli(args, capsys):
    with pytest.raises(SystemExit) as exc:
        main(args)
    err = capsys.readouterr().err
    return exc.value.code, err


def test_manifest_and_columns_follow_the_spec(world, reference_run):
    manifest = json.loads((reference_run / "manifest.json").read_text())
    assert manifest["format"] == "laptnet-depth" and manifest["format_version"] == 1
    assert manifest["tool_version"] == "0.1.0"
    assert manifest["dataset"] == {"dataroot": str(world.resolve()), "version": VERSION}
    assert manifest["preprocessing"] == {"image_size": [1600, 900], "final_dim": [128, 352], "resize": 0.22,
                                         "crop": [0, 48, 352, 176]}
    assert manifest["downsample"] == [16, 8]
    assert manifest["lidar"] == {"nsweeps": 1, "min_distance": 0.0, "min_depth": 1.0}
    assert manifest["cameras"] == list(CAMS) and manifest["dtype"] == "float16-le"
    assert manifest["rows"] == 36 and [s["rows"] for s in manifest["shards"]] == [12, 12, 12]
    assert [s["file"] for s in manifest["shards"]] == ["part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]

    table = pq.read_table(reference_run / "part-00000.parquet")
    assert table.column_names == ["sample_token", "camera", "n_points", "depth_16", "depth_8"]
    assert str(table.schema.field("depth_16").type) == "binary"
    rows = [pq.read_table(reference_run / s["file"]).to_pylist() for s in manifest["shards"]]
    rows = [r for shard in rows for r in shard]
    # GT order: scene name, then timestamp; cameras in spec order within a sample.
    expected_samples = [f"scene-000{s}_k{k}" for s in (1, 2) for k in range(3)]
    assert [r["sample_token"] for r in rows] == [t for t in expected_samples for _ in CAMS]
    assert [r["camera"] for r in rows] == list(CAMS) * 6
    # The binary is little-endian float16 of the row-major (fH/d, fW/d) map.
    r = rows[7]
    assert len(r["depth_16"]) == 8 * 22 * 2 and len(r["depth_8"]) == 16 * 44 * 2
    m16 = np.frombuffer(r["depth_16"], "<f2").reshape(8, 22)
    m8 = np.frombuffer(r["depth_8"], "<f2").reshape(16, 44)
    # Min-pool consistency between factors: a 16-cell is the min over its four non-empty 8-cells.
    blocks = m8.reshape(8, 2, 22, 2).transpose(0, 2, 1, 3).reshape(8, 22, 4).astype(np.float64)
    blocks[blocks == 0] = np.inf
    pooled = blocks.min(axis=2)
    pooled[np.isinf(pooled)] = 0
    np.testing.assert_array_equal(m16, pooled.astype(np.float16))
    assert r["n_points"] > 0 and (m16 > 0).any()


def test_pandas_reads_a_shard(reference_run):
    """pandas + numpy alone (docs/reading-shards.md) get every value the reader gets."""
    df = pq.read_table(reference_run / "part-00001.parquet").to_pandas()
    assert list(df.columns) == ["sample_token", "camera", "n_points", "depth_16", "depth_8"] and len(df) == 12
    assert list(df["sample_token"]) == [t for t in ("scene-0001_k2", "scene-0002_k0") for _ in CAMS]
    assert list(df["camera"]) == list(CAMS) * 2 and df["n_points"].dtype == np.int64
    depth = DepthMaps.open(reference_run)
    for (token, camera), row in df.set_index(["sample_token", "camera"]).iterrows():
        sample, k = depth.get(token), CAMS.index(camera)
        assert row["n_points"] == sample.n_points[k] > 0
        for d, shape in ((16, (8, 22)), (8, (16, 44))):
            got = np.frombuffer(row[f"depth_{d}"], dtype="<f2").reshape(shape)
            np.testing.assert_array_equal(got, sample.maps[d][k])
            assert (got > 0).any() and (got[got > 0] > 1.0).all()  # depths beyond min_depth, 0 = no point


def test_reader_returns_float_arrays_and_streams_in_order(reference_run):
    prep = ImagePreprocessing.lss_eval((1600, 900))
    depth = DepthMaps.open(reference_run, preprocessing=prep, verify=True)
    assert len(depth) == 6 and depth.factors == (16, 8)
    samples = list(depth)
    assert [token for token, _ in samples] == depth.tokens and all(s.token == t for t, s in samples)
    s = depth.get("scene-0002_k1")
    assert s.maps[16].shape == (6, 8, 22) and s.maps[16].dtype == np.float32 and s.maps[8].shape == (6, 16, 44)
    raw = pq.read_table(reference_run / "part-00002.parquet").to_pylist()
    row = [r for r in raw if r["sample_token"] == "scene-0002_k1" and r["camera"] == "CAM_BACK"][0]
    np.testing.assert_array_equal(s.maps[8][CAMS.index("CAM_BACK")],
                                  np.frombuffer(row["depth_8"], "<f2").reshape(16, 44))
    assert s.n_points[CAMS.index("CAM_BACK")] == row["n_points"]
    only8 = DepthMaps.open(reference_run, factors=[8])
    assert set(only8.get("scene-0001_k0").maps) == {8}


def test_reader_refuses_a_mismatched_preprocessing(reference_run):
    other = ImagePreprocessing.lss_eval((1600, 900), (256, 704))
    with pytest.raises(LaptnetError, match=r"manifest.json: recorded image preprocessing differs.*final_dim \[256, "
                                           r"704\] vs \[128, 352\]"):
        DepthMaps.open(reference_run, preprocessing=other)
    with pytest.raises(LaptnetError, match="no depth maps for --downsample 4"):
        DepthMaps.open(reference_run, factors=[4])
    with pytest.raises(LaptnetError, match="no depth maps for sample nope"):
        DepthMaps.open(reference_run).get("nope")


def test_reader_detects_a_corrupt_shard(reference_run, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(reference_run, copy)
    data = bytearray((copy / "part-00001.parquet").read_bytes())
    data[100] ^= 0xFF
    (copy / "part-00001.parquet").write_bytes(bytes(data))
    with pytest.raises(LaptnetError, match="part-00001.parquet: checksum"):
        DepthMaps.open(copy, verify=True)
    with pytest.raises(LaptnetError, match="part-00001.parquet: checksum"):
        DepthMaps.open(copy)  # verified by default, as GroundTruth.open
    assert len(DepthMaps.open(copy, verify=False)) == 6
    (copy / "manifest.json").unlink()
    with pytest.raises(LaptnetError, match="not a finished output folder"):
        DepthMaps.open(copy)


def test_cli_bad_factor_writes_nothing(world, tmp_path, capsys):
    out = tmp_path / "o"
    code, err = run_cli(["precompute-depth", "--dataroot", str(world), "--version", VERSION, "--out", str(out),
                         "--downsample", "16", "--downsample", "5"], capsys)
    assert code == 2 and err.strip().count("\n") == 0
    assert "error: --downsample: factor 5 does not divide the final size 128 x 352" in err
    assert not out.exists()
    code, err = run_cli(["precompute-depth", "--dataroot", str(world), "--version", VERSION, "--out", str(out),
                         "--final-dim", "120", "352"], capsys)
    assert code == 2 and "factor 16 does not divide the final size 120 x 352" in err and not out.exists()


def test_cli_missing_dataroot_and_version(world, tmp_path, capsys):
    code, err = run_cli(["precompute-depth", "--dataroot", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")],
                        capsys)
    assert code == 2 and "nowhere: no such dataset folder" in err and "Traceback" not in err
    code, err = run_cli(["precompute-depth", "--dataroot", str(world), "--version", "v1.0-mini", "--out",
                         str(tmp_path / "o")], capsys)
    assert code == 2 and "v1.0-mini: no such version folder" in err
    assert not (tmp_path / "o").exists()


def test_cli_bad_options(world, tmp_path, capsys):
    base = ["precompute-depth", "--dataroot", str(world), "--version", VERSION, "--out", str(tmp_path / "o")]
    for extra, msg in [
        (["--crop", "0", "0", "100", "100"], "--crop: box [0, 0, 100, 100] is 100 x 100 pixels"),
        (["--nsweeps", "0"], "--nsweeps: must be a whole number >= 1"),
        (["--min-distance", "-1"], "--min-distance"),
        (["--split", "mini_val"], "--split: unknown split 'mini_val'"),
        (["--num-shards", "2", "--shard-index", "2"], "--shard-index"),
        (["--workers", "0"], "--workers"),
    ]:
        code, err = run_cli(base + extra, capsys)
        assert code == 2 and msg in err, (extra, err)
    assert not (tmp_path / "o").exists()


def test_cli_rerun_with_other_settings_needs_overwrite(world, tmp_path, capsys):
    out = tmp_path / "o"
    base = ["precompute-depth", "--dataroot", str(world), "--version", VERSION, "--out", str(out), "--workers", "1",
            "--split", "val"]
    main(base)
    capsys.readouterr()
    code, err = run_cli(base + ["--downsample", "8"], capsys)
    assert code == 2 and "holds a run with other settings (differs in: columns, downsample)" in err
    main(base + ["--downsample", "8", "--overwrite"])
    assert json.loads((out / "manifest.json").read_text())["downsample"] == [8]
    assert DepthMaps.open(out).tokens == ["scene-0002_k0", "scene-0002_k1", "scene-0002_k2"]


def test_cameras_of_another_size_are_refused(tmp_path):
    root = make_world(tmp_path / "w", n_ground=10, n_wall=10)
    path = root / VERSION / "sample_data.json"
    sds = json.loads(path.read_text())
    odd = next(sd for sd in sds if sd["token"] == "scene-0002_k1_CAM_BACK")
    odd["width"] = 1280
    path.write_text(json.dumps(sds))
    with pytest.raises(LaptnetError, match=r"sample_data scene-0002_k1_CAM_BACK \(CAM_BACK, scene scene-0002\): image "
                                           r"is 1280 x 900"):
        precompute_depth(root, VERSION, tmp_path / "o", progress=False)
    assert not (tmp_path / "o").exists()


def test_interrupted_run_resumes_to_identical_bytes(world, reference_run, tmp_path, monkeypatch):
    out = tmp_path / "o"
    real = ShardWriter.write_table
    calls = []

    def flaky(self, i, table):
        calls.append(i)
        if len(calls) == 2:
            raise KeyboardInterrupt  # the user pressed Ctrl-C while the second shard was written
        return real(self, i, table)

    monkeypatch.setattr(ShardWriter, "write_table", flaky)
    with pytest.raises(KeyboardInterrupt):
        precompute_depth(world, VERSION, out, factors=(16, 8), shard_size=2, progress=False)
    monkeypatch.setattr(ShardWriter, "write_table", real)
    assert not (out / "manifest.json").exists() and sorted(shard_bytes(out)) == ["part-00000.parquet"]
    summary = precompute_depth(world, VERSION, out, factors=(16, 8), shard_size=2, progress=False)
    assert summary["computed"] == 4 and summary["kept"] == 2
    assert shard_bytes(out) == shard_bytes(reference_run)
    assert (out / "manifest.json").read_bytes() == (reference_run / "manifest.json").read_bytes()
    # A third run finds everything done and computes nothing.
    again = precompute_depth(world, VERSION, out, factors=(16, 8), shard_size=2, progress=False)
    assert again["computed"] == 0 and shard_bytes(out) == shard_bytes(reference_run)


def test_job_array_and_workers_give_the_same_bytes(world, reference_run, tmp_path):
    out = tmp_path / "o"
    first = precompute_depth(world, VERSION, out, factors=(16, 8), shard_size=2, shard_index=1, num_shards=2,
                             workers=2, progress=False)
    assert first["manifest"] is None and sorted(shard_bytes(out)) == ["part-00001.parquet"]
    second = precompute_depth(world, VERSION, out, factors=(16, 8), shard_size=2, shard_index=0, num_shards=2,
                              workers=2, progress=False)
    assert second["manifest"] is not None and second["computed"] == 4
    assert shard_bytes(out) == shard_bytes(reference_run)


def test_a_worker_killed_in_the_pool_is_a_clear_error_then_resume(world, reference_run, tmp_path, monkeypatch):
    """A worker that dies (kill -9, out of memory) must stop the run with a message, not hang it."""
    import os
    import signal

    import laptnet_cli.depth.stage as depth

    parent, real = os.getpid(), depth.sample_depth

    def die_in_a_worker(*args):
        if os.getpid() != parent:
            os.kill(os.getpid(), signal.SIGKILL)
        return real(*args)

    out = tmp_path / "o"
    monkeypatch.setattr(depth, "sample_depth", die_in_a_worker)  # forked workers inherit the patch
    with pytest.raises(LaptnetError, match="a worker process died"):
        precompute_depth(world, VERSION, out, factors=(16, 8), shard_size=2, workers=2, progress=False)
    assert not (out / "manifest.json").exists()
    monkeypatch.setattr(depth, "sample_depth", real)
    precompute_depth(world, VERSION, out, factors=(16, 8), shard_size=2, workers=2, progress=False)
    assert shard_bytes(out) == shard_bytes(reference_run)


def test_summary_reports_coverage_per_camera_and_factor(world, tmp_path, capsys):
    main(["precompute-depth", "--dataroot", str(world), "--version", VERSION, "--out", str(tmp_path / "o"),
          "--workers", "1", "--downsample", "16", "--downsample", "4", "--min-distance", "2.5"])
    err = capsys.readouterr().err
    assert "6 samples in 1 shard(s): 6 computed" in err and "samples/s" in err
    assert "d=16" in err and "d=4" in err and all(cam in err for cam in CAMS)
    depth = DepthMaps.open(tmp_path / "o")
    assert depth.manifest["lidar"] == {"nsweeps": 1, "min_distance": 2.5, "min_depth": 1.0}


def test_lidar_settings_validation():
    assert LidarSettings(3, 1).to_dict() == {"nsweeps": 3, "min_distance": 1.0, "min_depth": 1.0}
    with pytest.raises(LaptnetError, match="--nsweeps"):
        LidarSettings(1.5)


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("preprocessing",
         {"image_size": [1600, 900], "final_dim": [128, 352], "resize": 0.22, "crop": [0, 0, 100, 100]},
         "key 'preprocessing.crop': box [0, 0, 100, 100] is 100 x 100 pixels"),
        ("preprocessing", {"image_size": [1600, 900], "final_dim": [128, 352], "resize": -1, "crop": [0, 48, 352, 176]},
         "key 'preprocessing.resize': must be a positive finite number"),
        ("preprocessing", {"image_size": [1600, 900], "final_dim": [0, 352], "resize": 0.22, "crop": [0, 48, 352, 176]},
         "key 'preprocessing.final_dim': must be positive"),
        ("downsample", [16, 5], "key 'downsample': factor 5 does not divide the final size 128 x 352"),
        ("downsample", 16, "key 'downsample' must be a list"),
        ("cameras", "CAM_FRONT", "key 'cameras' must be a non-empty list"),
        ("dtype", "float32", "key 'dtype': 'float32' is not supported"),
    ],
)
def test_a_bad_manifest_names_its_file_and_key_not_an_option(reference_run, tmp_path, key, value, message):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(reference_run, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest[key] = value
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(LaptnetError) as err:
        DepthMaps.open(copy)
    text = str(err.value)
    assert text.startswith(f"{copy / 'manifest.json'}: ") and message in text, text
    assert "--" not in text, text  # no option the reader of the folder never typed
