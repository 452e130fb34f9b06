"""One reader per format, one vocabulary (``laptnet_cli.shards.ShardedReader``): GroundTruth (gen-gt and
eval's predictions), DepthMaps and CoverageCounts. Each one's tokens, get and iteration equal a direct
pyarrow/numpy read of the format as spec §3, §4, §6 and §7 write it; problems() of a damaged copy names
what is wrong; laptnet verify is that table and those problems()."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from laptnet_cli.cli import main
from laptnet_cli.coverage.format import CoverageCounts
from laptnet_cli.depth.format import DepthMaps
from laptnet_cli.errors import LaptnetError
from laptnet_cli.gt.format import PRED_FORMAT, GroundTruth
from laptnet_cli.shards import ShardedReader
from stage_args import stage_args

KINDS = ("gt", "pred", "depth", "coverage")


@pytest.fixture(scope="module")
def coverage_dir(train_inputs, tmp_path_factory) -> Path:
    """``laptnet coverage`` of the session's data, in 3 shards of at most 5 samples."""
    out = tmp_path_factory.mktemp("readers") / "coverage"
    main(stage_args("coverage", train_inputs, "--out", str(out), "--shard-size", "5"))
    return out


@pytest.fixture(scope="module")
def pred_dir(train_inputs, trained_run, tmp_path_factory) -> Path:
    """``laptnet eval --save-predictions`` of the session's trained run."""
    out = tmp_path_factory.mktemp("readers") / "pred"
    main(stage_args("eval", train_inputs, "--checkpoint", str(trained_run / "best.pt"), "--save-predictions",
                    str(out), "--workers", "0"))
    return out


@pytest.fixture
def folders(request, train_inputs):
    """kind -> its folder; the coverage and prediction folders are made on first use."""
    fixed = {"gt": train_inputs["gt"], "depth": train_inputs["depth"]}
    return lambda kind: fixed.get(kind) or request.getfixturevalue(f"{kind}_dir")


def _open(kind: str, out: Path, **kwargs):
    if kind == "pred":
        return GroundTruth.open(out, expected_format=PRED_FORMAT, **kwargs)
    return {"gt": GroundTruth, "depth": DepthMaps, "coverage": CoverageCounts}[kind].open(out, **kwargs)


# --- the formats read directly, as the spec writes them -------------------------------------------
def _tables(out: Path):
    manifest = json.loads((out / "manifest.json").read_text())
    return manifest, [pq.read_table(out / s["file"]) for s in manifest["shards"]]


def _direct_gt(out: Path) -> list:
    """[(token, {class: bool (H, W)})]: packbits of the row-major grid, big-endian bits (spec §3)."""
    manifest, tables = _tables(out)
    H, W = manifest["grid"]["H"], manifest["grid"]["W"]
    rows = []
    for table in tables:
        for r, token in enumerate(table.column("sample_token").to_pylist()):
            rows.append((token, {c: np.unpackbits(np.frombuffer(table.column(c)[r].as_py(), np.uint8), count=H * W)
                                 .reshape(H, W).astype(bool) for c in manifest["classes"]}))
    return rows


def _direct_depth(out: Path) -> list:
    """[(token, (n_points (6,), {d: float16 (6, fH/d, fW/d)}))]: one row per (sample, camera) (spec §4)."""
    manifest, tables = _tables(out)
    fH, fW = manifest["preprocessing"]["final_dim"]
    n = len(manifest["cameras"])
    rows = []
    for table in tables:
        df = table.to_pandas()
        assert list(df["camera"]) == manifest["cameras"] * (len(df) // n)
        for s in range(len(df) // n):
            part = df.iloc[s * n : (s + 1) * n]
            maps = {d: np.stack([np.frombuffer(b, "<f2").reshape(fH // d, fW // d) for b in part[f"depth_{d}"]])
                    for d in manifest["downsample"]}
            rows.append((part["sample_token"].iloc[0], (part["n_points"].to_numpy(), maps)))
    return rows


def _direct_coverage(out: Path) -> list:
    """[(token, {d: uint16 (H, W)})]: little-endian uint16 counts, row-major (spec §6)."""
    manifest, tables = _tables(out)
    H, W = manifest["grid"]["H"], manifest["grid"]["W"]
    return [(token, {d: np.frombuffer(table.column(f"count_{d}")[r].as_py(), "<u2").reshape(H, W)
                     for d in manifest["downsample"]})
            for table in tables for r, token in enumerate(table.column("sample_token").to_pylist())]


def _same(kind: str, got, want) -> bool:
    if kind == "depth":
        n_points, maps = want
        return (np.array_equal(got.n_points, n_points) and set(got.maps) == set(maps) and all(
            got.maps[d].dtype == np.float32 and np.array_equal(got.maps[d], maps[d].astype(np.float32)) for d in maps))
    if kind == "coverage":
        return set(got) == set(want) and all(got[d].dtype == np.uint16 and np.array_equal(got[d], want[d])
                                             for d in want)
    return set(got) == set(want) and all(got[c].dtype == bool and np.array_equal(got[c], want[c]) for c in want)


def _direct(kind: str, out: Path) -> list:
    return {"gt": _direct_gt, "pred": _direct_gt, "depth": _direct_depth, "coverage": _direct_coverage}[kind](out)


# --- tests ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_each_reader_equals_a_direct_read_of_its_format(kind, folders):
    out = folders(kind)
    reader = _open(kind, out)
    direct = _direct(kind, out)
    assert isinstance(reader, ShardedReader) and reader.out == Path(out)
    assert reader.manifest == json.loads((out / "manifest.json").read_text())
    tokens = [token for token, _ in direct]
    assert reader.tokens == tokens and len(reader) == len(tokens) > 0 and len(set(tokens)) == len(tokens)
    assert all(token in reader for token in tokens) and "no such sample" not in reader
    for token, want in direct:
        assert _same(kind, reader.get(token), want), token
    iterated = list(_open(kind, out))  # a fresh reader: iteration alone
    assert [token for token, _ in iterated] == tokens
    assert all(_same(kind, got, want) for (_, got), (_, want) in zip(iterated, direct, strict=True))
    if kind == "depth":
        assert all(sample.token == token for token, sample in iterated)
    if kind == "pred":
        assert reader.format == "laptnet-pred" and reader.manifest["condition"] == "all"
    with pytest.raises(LaptnetError, match=f"{out}: no .* for sample nope"):
        reader.get("nope")
    assert reader.problems() == []


def test_the_coverage_reader_knows_its_manifest(folders):
    cov = CoverageCounts.open(folders("coverage"))
    manifest = cov.manifest
    assert cov.factors == (16, 8) and (cov.grid.H, cov.grid.W) == (manifest["grid"]["H"], manifest["grid"]["W"])
    assert cov.zbound == (-10.0, 10.0) and cov.reached == manifest["reached"] and len(manifest["shards"]) == 3


def test_iteration_streams_shard_by_shard(folders, monkeypatch):
    """One shard is read at a time, when the iteration reaches it; the token list reads only token columns."""
    cov = CoverageCounts.open(folders("coverage"))
    loaded, real = [], CoverageCounts._load
    monkeypatch.setattr(CoverageCounts, "_load", lambda self, k: loaded.append(k) or real(self, k))
    assert len(cov.tokens) == 12 and loaded == []
    it = iter(cov)
    for _ in range(5):
        next(it)
    assert loaded == [0]
    next(it)
    assert loaded == [0, 1]
    assert len(list(it)) == 6 and loaded == [0, 1, 2]


def _damage(kind: str, src: Path, dst: Path, how: str) -> str:
    """Damage a copy of ``src`` in one way; the one problem line the reader must give."""
    out = Path(shutil.copytree(src, dst))
    shard = out / json.loads((out / "manifest.json").read_text())["shards"][-1]["file"]
    if how == "changed byte":
        data = bytearray(shard.read_bytes())
        data[len(data) // 2] ^= 0xFF
        shard.unlink()
        shard.write_bytes(bytes(data))
        return f"{shard}: checksum does not match the manifest (corrupt or changed shard)"
    if how == "missing shard":
        shard.unlink()
        return f"{shard}: shard listed in the manifest is missing"
    stray = out / "part-99999.parquet"
    shutil.copyfile(shard, stray)
    return (f"{stray}: shard file not listed in {out / 'manifest.json'} (a glob over the folder would read it as "
            "rows); remove it, or write the folder again")


@pytest.mark.parametrize("how", ["changed byte", "missing shard", "stray shard"])
@pytest.mark.parametrize("kind", KINDS)
def test_problems_of_a_damaged_copy(kind, how, folders, tmp_path, capsys):
    expected = _damage(kind, folders(kind), tmp_path / kind, how)
    assert _open(kind, tmp_path / kind, verify=False).problems() == [expected]
    with pytest.raises(SystemExit) as exit_status:
        main(["verify", str(tmp_path / kind)])
    assert exit_status.value.code == 1 and capsys.readouterr().out.splitlines()[0] == expected


def test_a_shard_that_does_not_decode_and_a_sample_in_two_rows(folders, tmp_path):
    from laptnet_cli.shards import sha256_file

    out = Path(shutil.copytree(folders("coverage"), tmp_path / "cov"))
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["shards"][1] = dict(manifest["shards"][0], file=manifest["shards"][1]["file"])
    shutil.copyfile(out / manifest["shards"][0]["file"], out / manifest["shards"][1]["file"])  # shard 0 twice
    manifest["rows"] = sum(s["rows"] for s in manifest["shards"])
    (out / manifest["shards"][2]["file"]).write_bytes(b"not parquet")
    manifest["shards"][2]["sha256"] = sha256_file(out / manifest["shards"][2]["file"])
    (out / "manifest.json").write_text(json.dumps(manifest))
    problems = CoverageCounts.open(out).problems()
    assert len(problems) == 2
    assert problems[0].startswith(f"{out / manifest['shards'][2]['file']}: cannot read shard")
    assert problems[1] == f"{out / 'manifest.json'}: some samples appear in more than one row"


def test_verify_is_a_table_of_the_readers():
    import inspect

    import laptnet_cli.verify as verify

    assert verify.READERS == {"laptnet-gt": GroundTruth, "laptnet-pred": GroundTruth, "laptnet-depth": DepthMaps,
                              "laptnet-coverage": CoverageCounts}
    source = inspect.getsource(verify)
    assert '"laptnet-' not in source and "'laptnet-" not in source  # the names come from the format modules
    for reader in set(verify.READERS.values()):
        assert issubclass(reader, ShardedReader) and isinstance(inspect.getattr_static(reader, "tokens"), property)
        assert not hasattr(reader, "sample_tokens")
