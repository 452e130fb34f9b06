"""gen-gt end to end on the hand-made tables (tests/handmade.py) plus a hand-written map expansion.

Expectations are computed independently from the raw JSON tables with pyquaternion, the devkit's
Box and shapely ``covers`` on every cell centre; Parquet shards are also read with plain pyarrow.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from pyquaternion import Quaternion

from gt_oracle import assert_grid_equal, expected_grids
from handmade import VERSION, make_dataset
from laptnet_cli.conventions import GridConfig
from laptnet_cli.errors import LaptnetError
from laptnet_cli.gt.format import GroundTruth
from laptnet_cli.gt.stage import generate_gt

CLASSES = ["vehicle", "human", "movable_object", "drivable_area", "walkway", "carpark_area"]
GRID = GridConfig((-20.0, 20.0, 0.5), (-15.0, 15.0, 0.25))  # H = 80, W = 120: non-square, dx != dy


def _extra_boxes():
    """More boxes (rotated ego in scene-0002, headings, visibility levels) on top of the hand-made three."""
    boxes = []
    specs = [  # sample, instance (-> category), visibility, centre, size [w, l, h], yaw deg
        ("scene-0002_k1", "i_car", "1", (97.3, 207.1, 0.8), (1.9, 4.6, 1.6), 30.0),
        ("scene-0002_k1", "i_car", "3", (110.0, 195.5, 0.8), (2.1, 5.2, 1.7), -75.0),
        ("scene-0002_k1", "i_ped", "4", (101.2, 198.4, 0.9), (0.7, 0.8, 1.8), 10.0),
        ("scene-0002_k1", "i_cone", "", (104.4, 192.6, 0.3), (0.9, 1.3, 0.7), 45.0),
        ("scene-0001_k1", "i_car", "2", (515.0, 196.0, 0.8), (2.0, 4.4, 1.5), 90.0),
        ("scene-0001_k1", "i_cone", "4", (498.6, 203.2, 0.3), (1.1, 1.1, 0.7), 0.0),
    ]
    for k, (sample, inst, vis, centre, size, yaw) in enumerate(specs):
        boxes.append({"token": f"a_extra{k}", "sample_token": sample, "instance_token": inst, "visibility_token": vis,
                      "translation": list(centre), "size": list(size),
                      "rotation": list(Quaternion(axis=[0, 0, 1], degrees=yaw).elements), "attribute_tokens": [],
                      "num_lidar_pts": 0, "num_radar_pts": 0, "prev": "", "next": ""})
    return boxes


def _write_map(root: Path) -> None:
    """Map layers near both egos: a drivable area with a hole, walkways, one self-intersecting carpark."""
    nodes, polygons = [], []

    def polygon(exterior, holes=()):
        token = f"p{len(polygons)}"
        def ids(ring):
            out = []
            for x, y in ring:
                out.append(f"n{len(nodes)}")
                nodes.append({"token": out[-1], "x": float(x), "y": float(y)})
            return out
        polygons.append({"token": token, "exterior_node_tokens": ids(exterior),
                         "holes": [{"node_tokens": ids(h)} for h in holes]})
        return token

    da1 = polygon([(485, 185), (530, 186), (526, 214), (490, 212)], [[(503, 196), (512, 196), (508, 204)]])
    da2 = polygon([(90, 190), (112, 188), (110, 212), (94, 209), (99, 200)])
    far = polygon([(4000, 4000), (4010, 4000), (4010, 4010)])  # never near an ego
    ww1 = polygon([(495, 212.5), (520, 213), (520, 216), (495, 215)])
    ww2 = polygon([(86, 195), (92.5, 195), (92.5, 206), (86, 206)])
    bow = polygon([(505, 188), (515, 198), (515, 188), (505, 198)])  # bowtie: repaired with make_valid
    data = {
        "version": "1.3", "node": nodes, "polygon": polygons, "line": [],
        "drivable_area": [{"token": "da0", "polygon_tokens": [da1, da2]}, {"token": "da1", "polygon_tokens": [far]}],
        "walkway": [{"token": "w0", "polygon_token": ww1}, {"token": "w1", "polygon_token": ww2}],
        "carpark_area": [{"token": "c0", "polygon_token": bow, "orientation": 0.0, "road_block_token": ""}],
        "road_segment": [], "road_block": [], "ped_crossing": [], "stop_line": [],  # no "lane" layer
    }
    path = root / "maps" / "expansion" / "singapore-onenorth.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = make_dataset(tmp_path_factory.mktemp("gt") / "data")
    ann_path = root / VERSION / "sample_annotation.json"
    anns = json.loads(ann_path.read_text()) + _extra_boxes()
    ann_path.write_text(json.dumps(anns))
    _write_map(root)
    return root


@pytest.fixture(autouse=True)
def _no_index_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("LAPTNET_CACHE_DIR", str(tmp_path / "cache"))


def run(world, out, **kw):
    kw.setdefault("classes", CLASSES)
    kw.setdefault("grid", GRID)
    kw.setdefault("progress", False)
    return generate_gt(world, VERSION, out, **kw)


# --- tests ----------------------------------------------------------------------------------------
@pytest.mark.oracle  # expected_grids uses the devkit's Box
def test_grids_match_independent_expectation_incl_rotated_ego(world, tmp_path):
    summary = run(world, tmp_path / "gt", shard_size=3)
    assert summary["repaired_polygons"] == {"drivable_area": 0, "walkway": 0, "carpark_area": 1}
    gt = GroundTruth.open(tmp_path / "gt")
    assert gt.tokens == ["scene-0001_k0", "scene-0001_k1", "scene-0002_k0", "scene-0002_k1"]
    assert gt.classes == tuple(CLASSES) and (gt.H, gt.W) == (80, 120)
    nonempty = {c: 0 for c in CLASSES}
    for token in gt.tokens:
        got, expect = gt.grids(token), expected_grids(world, token, GRID)
        for name in CLASSES:
            assert_grid_equal(got[name], expect, name, token)
            nonempty[name] += bool(expect[name].any())
    assert all(nonempty.values()), nonempty  # every class is exercised somewhere
    # scene-0002 has a 90 deg ego yaw: its boxes and polygons are seen rotated
    assert expected_grids(world, "scene-0002_k1", GRID)["vehicle"].sum() > 50
    frac = summary["positive_fraction"]["vehicle"]
    total = sum(expected_grids(world, tk, GRID)["vehicle"].sum() for tk in gt.tokens)
    assert frac == pytest.approx(total / (4 * 80 * 120))


def test_hand_worked_car_cells(world, tmp_path):
    # a_car: centre (510, 200), ego of scene-0001_k0 at (500, 200) yaw 0, size w=2 l=4: x in [8, 12], y in [-1, 1]
    run(world, tmp_path / "gt", classes=["vehicle"], grid=GridConfig())
    grid = GroundTruth.open(tmp_path / "gt").grids("scene-0001_k0")["vehicle"]
    expect = np.zeros((200, 200), dtype=bool)
    expect[116:124, 98:102] = True  # x centres 8.25..11.75, y centres -0.75..0.75
    np.testing.assert_array_equal(grid, expect)


@pytest.mark.oracle  # expected_grids uses the devkit's Box
def test_min_visibility_removes_exactly_the_boxes_below(world, tmp_path):
    for k in (2, 3):
        run(world, tmp_path / f"v{k}", min_visibility=k, classes=["vehicle", "human", "movable_object"])
        gt = GroundTruth.open(tmp_path / f"v{k}")
        assert gt.manifest["min_visibility"] == k
        for token in gt.tokens:
            expect = expected_grids(world, token, GRID, min_visibility=k)
            for name, grid in gt.grids(token).items():
                assert_grid_equal(grid, expect, name, f"{token} K={k}")
    # scene-0002_k1: the vis-1 car goes at K=2 while the vis-3 car stays; the '' cone goes, the vis-4 ped stays
    full = expected_grids(world, "scene-0002_k1", GRID)
    k2 = GroundTruth.open(tmp_path / "v2").grids("scene-0002_k1")
    assert 0 < k2["vehicle"].sum() < full["vehicle"].sum()
    assert k2["human"].sum() == full["human"].sum() > 0
    assert not k2["movable_object"].any() and full["movable_object"].any()


@pytest.mark.oracle  # expected_grids uses the devkit's Box
def test_parquet_with_plain_pyarrow_and_npz_agree(world, tmp_path):
    run(world, tmp_path / "pq", shard_size=3)
    run(world, tmp_path / "npz", shard_size=3, fmt="npz")
    manifest = json.loads((tmp_path / "pq" / "manifest.json").read_text())
    assert manifest["format"] == "laptnet-gt" and manifest["packing"] == "packbits-msb-row-major"
    assert manifest["grid"] == {"xbound": [-20.0, 20.0, 0.5], "ybound": [-15.0, 15.0, 0.25], "H": 80, "W": 120}
    assert manifest["classes"] == CLASSES and manifest["rows"] == 4 and manifest["min_visibility"] == 0
    assert [s["file"] for s in manifest["shards"]] == ["part-00000.parquet", "part-00001.parquet"]
    assert manifest["dataset"] == {"dataroot": str(Path(world).resolve()), "version": VERSION}
    # plain pyarrow + numpy, following the spec only
    table = pq.read_table([tmp_path / "pq" / s["file"] for s in manifest["shards"]][0])
    boxes = ["vehicle", "human", "movable_object"]
    assert table.column_names == ["sample_token", "scene_token", "scene_name", "scene_description", "location",
                                  "timestamp", "split"] + CLASSES + [f"visibility_{c}" for c in boxes]
    assert manifest["visibility"] == {"classes": boxes, "packing": "u8-row-major"}
    assert str(table.schema.field("timestamp").type) == "int64"
    assert all(str(table.schema.field(c).type) == "binary" for c in CLASSES)
    rows = table.to_pylist()
    assert [r["sample_token"] for r in rows] == ["scene-0001_k0", "scene-0001_k1", "scene-0002_k0"]
    assert rows[2]["scene_description"] == "Night, rain, parking lot" and rows[2]["split"] == "train"
    assert rows[0]["timestamp"] == 11_000_000
    npz_files = sorted((tmp_path / "npz").glob("part-*.npz"))
    assert len(npz_files) == 2
    with np.load(npz_files[0]) as npz:
        assert list(npz["sample_token"]) == [r["sample_token"] for r in rows]
        assert npz["timestamp"].dtype == np.int64
        for r_idx, row in enumerate(rows):
            expect = expected_grids(world, row["sample_token"], GRID)
            for name in CLASSES:
                raw = np.frombuffer(row[name], dtype=np.uint8)
                assert raw.size == (80 * 120 + 7) // 8
                grid = np.unpackbits(raw)[: 80 * 120].reshape(80, 120).astype(bool)
                assert_grid_equal(grid, expect, name, row["sample_token"])
                assert npz[name].dtype == np.uint8 and npz[name].shape == (3, 1200)
                np.testing.assert_array_equal(npz[name][r_idx], raw)
    a, b = GroundTruth.open(tmp_path / "pq"), GroundTruth.open(tmp_path / "npz")
    assert a.tokens == b.tokens
    for (ta, ga), (tb, gb) in zip(a, b, strict=True):
        assert ta == tb and a.meta(ta) == b.meta(tb)
        for name in CLASSES:
            np.testing.assert_array_equal(ga[name], gb[name])


def _shard_bytes(out):
    return {p.name: p.read_bytes() for p in sorted(Path(out).glob("part-*"))}


def test_resume_after_interruption_gives_identical_shards(world, tmp_path, monkeypatch):
    import laptnet_cli.gt.format as gt_mod

    run(world, tmp_path / "ref", shard_size=1)
    reference = _shard_bytes(tmp_path / "ref")
    assert len(reference) == 4

    # An interrupted run: the third shard's table build raises (as Ctrl-C would) after two shards are written.
    real = gt_mod.arrow_table
    calls = {"n": 0}

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(gt_mod, "arrow_table", flaky)
    with pytest.raises(KeyboardInterrupt):
        run(world, tmp_path / "cut", shard_size=1)
    monkeypatch.setattr(gt_mod, "arrow_table", real)
    assert not (tmp_path / "cut" / "manifest.json").exists()
    assert len(_shard_bytes(tmp_path / "cut")) == 2
    with pytest.raises(LaptnetError, match="manifest.json: missing"):
        GroundTruth.open(tmp_path / "cut")

    summary = run(world, tmp_path / "cut", shard_size=1)
    assert summary["shards_kept"] == 2 and summary["shards_written"] == 2
    assert _shard_bytes(tmp_path / "cut") == reference
    assert (tmp_path / "cut" / "manifest.json").read_bytes() == (tmp_path / "ref" / "manifest.json").read_bytes()

    # A corrupted and a deleted shard are redone; the rest kept.
    (tmp_path / "cut" / "part-00001.parquet").write_bytes(b"garbage")
    (tmp_path / "cut" / "part-00003.parquet").unlink()
    with pytest.raises(LaptnetError, match="checksum"):
        GroundTruth.open(tmp_path / "cut")
    summary = run(world, tmp_path / "cut", shard_size=1)
    assert summary["shards_written"] == 2 and summary["shards_kept"] == 2
    assert _shard_bytes(tmp_path / "cut") == reference


def _gen_gt_dying(when: str, where: str = "after a shard") -> str:
    """A ``python -c`` script running ``laptnet gen-gt`` whose process SIGKILLs itself when the
    Python condition ``when`` holds: ``where="after a shard"``: right after writing shard ``i``
    (in the process that writes shards); ``where="in a sample"``: while computing the sample
    ``token`` (in the process that computes it). ``parent`` is the pid of the command."""
    patch = {
        "after a shard": (
            "from laptnet_cli.shards import ShardWriter\n"
            "orig = ShardWriter.write_table\n"
            "def write_then_die(self, i, table):\n"
            "    rec = orig(self, i, table)\n"
            f"    if {when}:\n"
            "        os.kill(os.getpid(), signal.SIGKILL)\n"
            "    return rec\n"
            "ShardWriter.write_table = write_then_die\n"
        ),
        "in a sample": (
            "import laptnet_cli.gt.stage as stage\n"
            "orig = stage.batch_grids\n"
            "def die_in_sample(dataset, samples, *args, **kwargs):\n"
            "    for token in [s.token for s in samples]:\n"
            f"        if {when}:\n"
            "            os.kill(os.getpid(), signal.SIGKILL)\n"
            "    return orig(dataset, samples, *args, **kwargs)\n"
            "stage.batch_grids = die_in_sample\n"
        ),
    }[where]
    return (
        "import os, signal, sys\n"
        "parent = os.getpid()\n"
        + patch +
        "from laptnet_cli.cli import main\n"
        "main(sys.argv[1:])\n"
    )


def _gen_gt_args(world, out, workers):
    return ["gen-gt", "--dataroot", str(world), "--version", VERSION, "--out", str(out),
            "--shard-size", "1", "--xbound", "-20", "20", "0.5", "--ybound", "-15", "15", "0.25",
            "--classes", ",".join(CLASSES), "--workers", str(workers)]


def test_killed_subprocess_then_resume(world, tmp_path):
    """A real kill -9 between shards (the child stops itself right after writing the first shard)."""
    run(world, tmp_path / "ref", shard_size=1)
    args = _gen_gt_args(world, tmp_path / "killed", workers=1)
    proc = subprocess.run([sys.executable, "-c", _gen_gt_dying("True"), *args], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == -9
    assert not (tmp_path / "killed" / "manifest.json").exists()
    assert len(_shard_bytes(tmp_path / "killed")) == 1
    proc = subprocess.run([sys.executable, "-m", "laptnet_cli", *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert _shard_bytes(tmp_path / "killed") == _shard_bytes(tmp_path / "ref")
    assert (tmp_path / "killed" / "manifest.json").read_bytes() == (tmp_path / "ref" / "manifest.json").read_bytes()


def test_a_worker_killed_in_the_pool_is_a_clear_error_then_resume(world, tmp_path):
    """A worker process that dies (kill -9, out of memory) must not hang the pool."""
    run(world, tmp_path / "ref", shard_size=1)
    args = _gen_gt_args(world, tmp_path / "pool", workers=2)
    script = _gen_gt_dying("os.getpid() != parent and token == 'scene-0001_k1'", where="in a sample")
    proc = subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "a worker process died" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "pool" / "manifest.json").exists()
    proc = subprocess.run([sys.executable, "-m", "laptnet_cli", *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert _shard_bytes(tmp_path / "pool") == _shard_bytes(tmp_path / "ref")


def test_job_array_split_and_workers_match_one_run(world, tmp_path):
    run(world, tmp_path / "one", shard_size=1)
    first = run(world, tmp_path / "split", shard_size=1, shard_index=1, num_shards=2)
    assert first["manifest"] is None and not (tmp_path / "split" / "manifest.json").exists()
    assert sorted(_shard_bytes(tmp_path / "split")) == ["part-00001.parquet", "part-00003.parquet"]
    second = run(world, tmp_path / "split", shard_size=1, shard_index=0, num_shards=2)
    assert second["manifest"] is not None
    assert _shard_bytes(tmp_path / "split") == _shard_bytes(tmp_path / "one")
    assert (tmp_path / "split" / "manifest.json").read_bytes() == (tmp_path / "one" / "manifest.json").read_bytes()
    run(world, tmp_path / "pool", shard_size=1, workers=2)
    assert _shard_bytes(tmp_path / "pool") == _shard_bytes(tmp_path / "one")


def test_other_settings_in_out_need_overwrite(world, tmp_path):
    run(world, tmp_path / "gt", classes=["vehicle"])
    with pytest.raises(LaptnetError, match="other settings"):
        run(world, tmp_path / "gt", classes=["human"])
    run(world, tmp_path / "gt", classes=["human"], overwrite=True)
    assert GroundTruth.open(tmp_path / "gt").classes == ("human",)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "laptnet_cli", "gen-gt", *args], capture_output=True, text=True,
                          timeout=120)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--classes", "vehicle,cars"], "--classes: unknown class or map layer 'cars'"),
        (["--classes", "vehicle,x=car+lane"], "--classes: 'x=car+lane' mixes box classes and map layers"),
        (["--classes", "vehicle,vehicle"], "--classes: duplicate class 'vehicle'"),
        (["--line-width", "0"], "--line-width: expected metres > 0"),
        (["--xbound", "50", "-50", "0.5"], "--xbound: need MIN < MAX"),
        (["--xbound", "-50", "50", "0.3"], "--xbound: (MAX - MIN) / STEP must be a whole number"),
        (["--format", "csv"], "--format: expected parquet or npz"),
        (["--classes", "lane"], "map has no polygon layer 'lane'"),
        (["--split", "nope"], "--split: unknown split 'nope'"),
    ],
)
def test_cli_errors_are_one_line_and_write_nothing(world, tmp_path, extra, message):
    out = tmp_path / "gt"
    proc = _cli("--dataroot", str(world), "--version", VERSION, "--out", str(out), *extra)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], proc.stderr
    assert not out.exists()


def test_cli_missing_dataroot(tmp_path):
    out = tmp_path / "gt"
    proc = _cli("--dataroot", str(tmp_path / "missing"), "--version", VERSION, "--out", str(out))
    assert proc.returncode == 2 and proc.stderr.strip().count("\n") == 0 and "no such dataset folder" in proc.stderr
    assert not out.exists()


def test_predictions_are_written_in_the_gt_format_through_the_same_code(world, tmp_path):
    """spec §7: eval --save-predictions writes the GT format ("laptnet-pred" plus checkpoint and
    condition); the public writer (manifest_header + build_shard + write_shard) reproduces gen-gt's
    shards byte for byte from the grids it wrote, and the reader opens them by format name."""
    from laptnet_cli.gt.format import PRED_FORMAT, build_shard, manifest_header, write_shard
    from laptnet_cli.nuscenes import NuScenesDataset
    from laptnet_cli.shards import ShardWriter, plan_shards

    run(world, tmp_path / "gt", shard_size=3)
    gt = GroundTruth.open(tmp_path / "gt")
    dataset = NuScenesDataset(world, VERSION)
    extra = {"checkpoint": "ckpt/step-100.pt", "condition": "all"}
    header = manifest_header(dataset, None, CLASSES, GRID, 0, "parquet", format_name=PRED_FORMAT, extra=extra,
                             visibility=gt.visibility_classes)
    writer = ShardWriter(tmp_path / "pred", header, ".parquet", plan_shards(gt.tokens, 3))
    for i, (meta, grids, vis) in enumerate(gt.iter_shards(visibility=True)):
        write_shard(writer, i, build_shard(meta, grids, CLASSES, "parquet", vis), "parquet")
    writer.finalize()
    assert _shard_bytes(tmp_path / "pred") == _shard_bytes(tmp_path / "gt")
    pred_manifest = json.loads((tmp_path / "pred" / "manifest.json").read_text())
    gt_manifest = json.loads((tmp_path / "gt" / "manifest.json").read_text())
    gt_manifest.pop("class_definitions")  # gen-gt's own key (spec §3): what each class is made of
    assert pred_manifest == {**gt_manifest, "format": "laptnet-pred", **extra}
    with pytest.raises(LaptnetError, match="expected format 'laptnet-gt', found 'laptnet-pred'"):
        GroundTruth.open(tmp_path / "pred")
    pred = GroundTruth.open(tmp_path / "pred", expected_format=PRED_FORMAT)
    assert pred.format == "laptnet-pred" and pred.tokens == gt.tokens and pred.classes == gt.classes
    for (ta, a), (tb, b) in zip(pred, gt, strict=True):
        assert pred.meta(ta) == gt.meta(tb) and all(np.array_equal(a[c], b[c]) for c in CLASSES)
    with pytest.raises(LaptnetError, match="expected format 'laptnet-pred', found 'laptnet-gt'"):
        GroundTruth.open(tmp_path / "gt", expected_format=PRED_FORMAT)


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("grid", {"xbound": [50, -50, 0.5], "ybound": [-15, 15, 0.25]}, "key 'grid.xbound': need MIN < MAX"),
        ("grid", {"xbound": [-20, 20, 0.5]}, "key 'grid.ybound' is missing"),
        ("grid", "200x200", "key 'grid' must be an object"),
        ("classes", "vehicle", "key 'classes' must be a non-empty list"),
        ("min_visibility", "high", "key 'min_visibility' must be a whole number"),
        ("packing", "lsb", "key 'packing': unsupported 'lsb'"),
        ("rows", "four", "key 'rows' must be the number of rows"),
    ],
)
def test_a_bad_manifest_names_its_file_and_key_not_an_option(world, tmp_path, key, value, message):
    run(world, tmp_path / "gt", classes=["vehicle"])
    path = tmp_path / "gt" / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest[key] = value
    path.write_text(json.dumps(manifest))
    with pytest.raises(LaptnetError) as err:
        GroundTruth.open(tmp_path / "gt", verify=False)
    text = str(err.value)
    assert text.startswith(f"{path}: ") and message in text, text
    assert "--" not in text, text  # no option the reader of the folder never typed


def test_workers_share_the_samples_of_one_shard(world, tmp_path, monkeypatch):
    """Workers take samples, not shards: one shard (v1.0-mini's 404 samples in a 1000-sample shard)
    still uses every worker, and the bytes are those of a one-worker run. Deterministic: each worker's
    first batch waits at a 2-party barrier, which only a second worker holding a batch of the same
    shard opens (one worker with every sample would time out), whatever the scheduling."""
    import os

    import laptnet_cli.gt.stage as stage
    from laptnet_cli.runtime import worker_context

    run(world, tmp_path / "one", workers=1)
    real, log = stage.batch_grids, tmp_path / "pids.txt"
    both_hold_a_batch = worker_context().Barrier(2, timeout=60)
    waited = []  # per process (each forked worker has its own copy)

    def met_and_logged(dataset, samples, *args, **kwargs):
        with open(log, "a") as f:
            f.write(f"{os.getpid()}\n")
        if not waited:
            waited.append(True)
            both_hold_a_batch.wait()  # BrokenBarrierError after the timeout: no second worker took a batch
        return real(dataset, samples, *args, **kwargs)

    monkeypatch.setattr(stage, "batch_grids", met_and_logged)  # forked workers inherit the patch
    summary = run(world, tmp_path / "two", workers=2)
    assert summary["shards_written"] == 1 and summary["computed"] == 4
    pids = set(log.read_text().split())
    assert len(pids) == 2 and str(os.getpid()) not in pids
    assert _shard_bytes(tmp_path / "two") == _shard_bytes(tmp_path / "one")


def test_gt_of_a_batch_equals_each_sample_alone(world):
    """gen-gt rasterises several samples in one pass (GroundTruthStage.batch): the grids of a
    batch are those of each sample rasterised alone, for both rules, with and without a visibility
    filter (boxes dropped from some samples of the batch but not others)."""
    from laptnet_cli.conventions import DEFAULT_CLASSES
    from laptnet_cli.gt.targets import batch_grids, sample_grids
    from laptnet_cli.nuscenes import NuScenesDataset

    ds = NuScenesDataset(world, VERSION)
    samples = ds.samples()
    for rule, min_visibility in (("exact", 0), ("field", 0), ("exact", 3), ("field", 4)):
        together = batch_grids(ds, samples, DEFAULT_CLASSES, GridConfig(), min_visibility, raster_rule=rule)
        assert len(together) == len(samples)
        for sample, grids in zip(samples, together, strict=True):
            alone = sample_grids(ds, sample, DEFAULT_CLASSES, GridConfig(), min_visibility, raster_rule=rule)
            for k, name in enumerate(DEFAULT_CLASSES):
                np.testing.assert_array_equal(grids[k], alone[name], err_msg=f"{rule} {sample.token} {name}")


@pytest.mark.parametrize("popcount", [True, False])
def test_packed_positives_count_the_cells_of_each_grid(popcount, monkeypatch):
    """Positives counted on packed bytes equal the True cells of the unpacked grids, padding bits
    (H * W not a multiple of 8) included, with numpy's popcount and with the byte table."""
    from laptnet_cli.gt.format import pack_grids, packed_positives

    if not popcount:
        monkeypatch.delattr(np, "bitwise_count", raising=False)
    rng = np.random.default_rng(3)
    for shape in ((7, 5, 3), (4, 200, 200), (1, 1, 1), (0, 4, 4)):
        grids = rng.random(shape) < rng.uniform(0, 1)
        got = packed_positives(pack_grids(grids))
        assert got.dtype == np.int64
        np.testing.assert_array_equal(got, [int(g.sum()) for g in grids])
