"""Sharded output folders: atomic writes, resume, job-array split, manifest last, errors."""

import json
import zipfile

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from laptnet_cli.errors import LaptnetError
from laptnet_cli.shards import ShardWriter, npz_bytes, plan_shards, read_manifest, sha256_file, verify_shards

HEADER = {"format": "laptnet-test", "format_version": 1, "grid": {"H": 2}}
KEYS = [f"s{i}" for i in range(7)]


def table_for(keys):
    return pa.table({"key": keys, "value": [int(k[1:]) ** 2 for k in keys]})


def run_all(out, plan, shard_index=0, num_shards=1, header=HEADER, stop_after=None):
    w = ShardWriter(out, header, ".parquet", plan)
    for n, i in enumerate(w.pending(shard_index, num_shards)):
        if stop_after is not None and n == stop_after:
            return w
        w.write_table(i, table_for(plan[i]))
    w.finalize()
    return w


def test_plan_is_consecutive_chunks():
    assert plan_shards(KEYS, 3) == [["s0", "s1", "s2"], ["s3", "s4", "s5"], ["s6"]]
    with pytest.raises(LaptnetError, match="--shard-size"):
        plan_shards(KEYS, 0)


def test_manifest_lists_shards_with_checksums(tmp_path):
    plan = plan_shards(KEYS, 3)
    run_all(tmp_path / "out", plan)
    manifest = read_manifest(tmp_path / "out", "laptnet-test")
    assert manifest["rows"] == 7 and manifest["grid"] == {"H": 2}
    assert [s["file"] for s in manifest["shards"]] == ["part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]
    for s in manifest["shards"]:
        assert s["sha256"] == sha256_file(tmp_path / "out" / s["file"])
    assert pq.read_table(tmp_path / "out" / "part-00002.parquet").column("key").to_pylist() == ["s6"]
    verify_shards(tmp_path / "out", manifest)


def test_interrupted_run_has_no_manifest_and_resume_is_byte_identical(tmp_path):
    plan = plan_shards(KEYS, 2)
    run_all(tmp_path / "ref", plan)
    w = run_all(tmp_path / "cut", plan, stop_after=2)  # "killed" after two shards
    assert not (tmp_path / "cut" / "manifest.json").exists()
    with pytest.raises(LaptnetError, match="not a finished output folder"):
        read_manifest(tmp_path / "cut", "laptnet-test")
    # a half-written temp file from the kill must be ignored
    (tmp_path / "cut" / ".part-00002.parquet.tmp-1-dead").write_bytes(b"garbage")
    # and a shard whose bytes were damaged after its record is redone
    (tmp_path / "cut" / "part-00001.parquet").write_bytes(b"corrupt!")
    w = ShardWriter(tmp_path / "cut", HEADER, ".parquet", plan)
    assert w.pending() == [1, 2, 3]
    run_all(tmp_path / "cut", plan)
    for name in ["part-00000.parquet", "part-00001.parquet", "part-00002.parquet", "part-00003.parquet",
                 "manifest.json"]:
        assert (tmp_path / "cut" / name).read_bytes() == (tmp_path / "ref" / name).read_bytes(), name
    assert not list((tmp_path / "cut").glob(".part-*"))


def test_job_array_jobs_share_the_folder_last_one_writes_manifest(tmp_path):
    plan = plan_shards(KEYS, 2)
    run_all(tmp_path / "ref", plan)
    assert run_all(tmp_path / "arr", plan, 1, 3)._pending_all  # others' shards still missing
    assert not (tmp_path / "arr" / "manifest.json").exists()
    run_all(tmp_path / "arr", plan, 0, 3)
    run_all(tmp_path / "arr", plan, 2, 3)
    assert (tmp_path / "arr" / "manifest.json").read_bytes() == (tmp_path / "ref" / "manifest.json").read_bytes()
    with pytest.raises(LaptnetError, match="--shard-index"):
        ShardWriter(tmp_path / "arr", HEADER, ".parquet", plan).pending(3, 3)


def test_finished_run_is_kept_and_changed_keys_are_redone(tmp_path):
    plan = plan_shards(KEYS, 3)
    run_all(tmp_path / "out", plan)
    assert ShardWriter(tmp_path / "out", HEADER, ".parquet", plan).is_complete
    changed = plan_shards(KEYS[:-1] + ["s9"], 3)
    w = ShardWriter(tmp_path / "out", HEADER, ".parquet", changed)
    assert w.pending() == [2]
    assert not (tmp_path / "out" / "manifest.json").exists()  # unfinished again while it changes


def test_other_settings_need_overwrite_and_foreign_folders_are_refused(tmp_path):
    plan = plan_shards(KEYS, 3)
    run_all(tmp_path / "out", plan)
    other = dict(HEADER, grid={"H": 4})
    with pytest.raises(LaptnetError, match=r"other settings \(differs in: grid\).*--overwrite"):
        ShardWriter(tmp_path / "out", other, ".parquet", plan)
    w = ShardWriter(tmp_path / "out", other, ".parquet", plan, overwrite=True)
    assert w.pending() == [0, 1, 2] and not (tmp_path / "out" / "manifest.json").exists()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("x")
    with pytest.raises(LaptnetError, match="1 file that no laptnet command wrote"):
        ShardWriter(tmp_path / "mine", HEADER, ".parquet", plan, overwrite=True)
    assert (tmp_path / "mine" / "thesis.tex").exists()


def test_npz_is_deterministic_and_loads_with_numpy(tmp_path, monkeypatch):
    import time

    arrays = {"sample_token": np.array(["a", "bb"]), "grid": np.arange(6, dtype=np.uint8).reshape(2, 3)}
    first = npz_bytes(arrays)
    # A run resumed a day later (and a second later: zip times have 2 s steps) writes the same bytes:
    # no member carries the time it was written (numpy.savez would stamp it).
    real = time.time
    monkeypatch.setattr(time, "time", lambda: real() + 86_400 + 3)
    assert npz_bytes(dict(arrays)) == first
    monkeypatch.undo()
    path = tmp_path / "x.npz"
    path.write_bytes(npz_bytes(arrays))
    with np.load(path, allow_pickle=False) as data:
        assert data["sample_token"].tolist() == ["a", "bb"] and data["grid"].tolist() == [[0, 1, 2], [3, 4, 5]]
    assert all(i.date_time == (1980, 1, 1, 0, 0, 0) for i in zipfile.ZipFile(path).infolist())
    w = ShardWriter(tmp_path / "o", HEADER, ".npz", [["a", "bb"]])
    w.write_npz(0, arrays)
    assert json.loads(w.finalize().read_text())["shards"][0]["file"] == "part-00000.npz"


def test_verify_and_manifest_errors(tmp_path):
    plan = plan_shards(KEYS, 4)
    run_all(tmp_path / "out", plan)
    manifest = read_manifest(tmp_path / "out", "laptnet-test")
    with pytest.raises(LaptnetError, match="expected format 'laptnet-gt'"):
        read_manifest(tmp_path / "out", "laptnet-gt")
    (tmp_path / "out" / "part-00001.parquet").write_bytes(b"x")
    with pytest.raises(LaptnetError, match=r"part-00001\.parquet: checksum does not match"):
        verify_shards(tmp_path / "out", manifest)
    with pytest.raises(LaptnetError, match="no such output folder"):
        read_manifest(tmp_path / "none", "laptnet-test")


def test_unwritable_out_and_overwrite_in_job_arrays_are_refused(tmp_path):
    from laptnet_cli.shards import check_run_options

    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(LaptnetError, match="cannot create .* is a file, not a folder"):
        ShardWriter(blocker / "out", HEADER, ".parquet", [["a"]])
    with pytest.raises(LaptnetError, match="--overwrite: not allowed with --num-shards > 1"):
        check_run_options(1, 10, 0, 2, overwrite=True)
    check_run_options(1, 10, 0, 1, overwrite=True)


def test_unreadable_header_counts_as_other_settings(tmp_path):
    plan = plan_shards(KEYS, 3)
    run_all(tmp_path / "out", plan)
    (tmp_path / "out" / ".laptnet" / "header.json").write_bytes(b"\xff garbage")
    with pytest.raises(LaptnetError, match="other settings"):
        ShardWriter(tmp_path / "out", HEADER, ".parquet", plan)
    assert ShardWriter(tmp_path / "out", HEADER, ".parquet", plan, overwrite=True).pending() == [0, 1, 2]


def test_columns_from_buffers_equal_pyarrows_own_and_write_the_same_parquet(tmp_path):
    """string_column / int64_column (built from buffers) against pa.array, value for value and as
    Parquet bytes; nulls and non-ASCII strings included."""
    from laptnet_cli.shards import int64_column, string_column

    cases = [[], ["a"], ["", "ß-ü", "token" * 20, ""], ["x", None, "y"]]
    for values in cases:
        ours, theirs = string_column(values), pa.array(values, pa.string())
        assert ours.type == pa.string() and ours.equals(theirs), values
    ints = np.array([0, -1, 2**62, 7], dtype=np.int64)
    assert int64_column(ints).equals(pa.array(ints.tolist(), pa.int64()))
    assert int64_column(np.zeros(0, np.int64)).equals(pa.array([], pa.int64()))
    for name, columns in (("ours", {"s": string_column(["a", "bc"]), "i": int64_column([3, 4])}),
                          ("theirs", {"s": pa.array(["a", "bc"], pa.string()), "i": pa.array([3, 4], pa.int64())})):
        pq.write_table(pa.table(columns), tmp_path / f"{name}.parquet", compression="zstd")
    assert (tmp_path / "ours.parquet").read_bytes() == (tmp_path / "theirs.parquet").read_bytes()


def test_writing_a_shard_does_not_import_pandas(tmp_path):
    """pa.array imports pandas (when installed) on its first call, 0.2 s: the shard writers avoid it."""
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "from laptnet_cli.depth.format import shard_table\n"
        "from laptnet_cli.gt.format import arrow_table, meta_columns, META_COLUMNS\n"
        "import pyarrow.parquet as pq\n"
        "t = shard_table(['t0'], [{16: np.zeros((6, 8, 22), np.float16)}], [np.arange(6)], (16,), 'ABCDEF')\n"
        "row = {n: 5 if n == 'timestamp' else 'x' for n in META_COLUMNS}\n"
        "g = arrow_table(meta_columns([row]), {'vehicle': np.zeros((1, 3), np.uint8)}, ['vehicle'])\n"
        f"pq.write_table(t, {str(tmp_path / 'd.parquet')!r}); pq.write_table(g, {str(tmp_path / 'g.parquet')!r})\n"
        "print('pandas' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
