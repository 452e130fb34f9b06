"""Every output byte of gen-gt and precompute-depth on the session's synthetic world is pinned.

The sha256 values below were recorded with the code of commit 6f19994 (before the layout of
issue 8 moved the stages into ``gt/`` and ``depth/``), so any change to what the stages write
fails here. Two levels:

- ``files``: sha256 of every shard file and of each manifest (its volatile keys removed: the
  absolute dataroot; the manifests hold no timings or dates). Parquet and NPZ bytes also depend
  on the writing libraries (pyarrow stamps its version into every Parquet footer, zlib
  compresses NPZ members): pyproject's test extra pins the versions they were recorded with
  (``RECORDED_WITH``), and under any other the test fails saying how to re-record.
- ``content``: sha256 of what the shards hold (column names, types and values; NPZ member
  names, dtypes, shapes and bytes) and of the manifest without the shard checksums. These do
  not depend on the file writers and are always compared.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow
import pyarrow.parquet as pq
import pytest
import shapely

VERSION = "v1.0-synth"

#: The library versions the ``files`` digests were recorded with.
RECORDED_WITH = {"numpy": "2.4.6", "pyarrow": "26.0.1", "shapely": "2.2.0"}

#: (stage, settings) -> {"files": {name: sha256}, "content": {name: sha256}}; see the module docstring. gen-gt's
#: ``files`` re-recorded for issue 29 (the visibility columns; then the manifest's class_definitions); its
#: ``content`` digests are those of 6f19994.
RECORDED: dict = {
    "gen-gt parquet": {
        "files": {
            "part-00000.parquet": "4ccced5a2bacb5e3b8d4452b5c47e40889ac26147a416158461be2cdd96efdf3",
            "part-00001.parquet": "1d97240f86842353b04b59e1a1182c94c41bd65c8115ff2ef85766077a143270",
            "part-00002.parquet": "bba1bc7fb1e630e778b309f4e24b96558f0377aed2fb992222d6f8c5a2743e86",
            "manifest.json": "00e3ec983d27bb92c53d7d7ae3806e3fedbaf81d5067846ae88c735e797d468b",
        },
        "content": {
            "part-00000.parquet": "da650ab60451f4874dbb8427f6bc22c95fba21839cf53c104a3d3d05853de0b9",
            "part-00001.parquet": "2c26c7ea0364bc1092ac3c2fdd85119d93119675cbe8ebd61cf09b9ec86ac044",
            "part-00002.parquet": "ea00a809c9a3c6450880552105fa61ccf760111e9736e201248f6eb45ea43b70",
            "manifest.json": "ccf7ba3d4908a0fecdb4351c60645b42177c5309e40c079db504b6db4995e16e",
        },
        "visibility": {  # issue 29
            "part-00000.parquet": "b3710edd7a6c76315ab0985115115849ab0b9cc50a1b9440d975320fbbcbc55a",
            "part-00001.parquet": "3cc6085a58c822f82d1b75c86b8cd7686e7e92730e4b61f22166fd0018627c41",
            "part-00002.parquet": "1e3bbdc23ba6b9fb2c6960f08a52707e56308af61e22f614f23f0636a178a106",
            "manifest.json": "93e180a2567d85cfbb150ccf9c952917287f9ad603b744c5705b88cf68006735",
        },
    },
    "gen-gt npz": {
        "files": {
            "part-00000.npz": "fdae91595905a32d40c83517fe24d8dc31057ed50d8308a582e8dafe7a43cd8f",
            "part-00001.npz": "b563e0e3b1077350a7164594056c0bff2c62bcbe7b08199209b45abfed2b3a19",
            "part-00002.npz": "99bdc3a599682c7dc1d3b6d844cbe86b48017eda10b0e2d7513cdd1d58bb5840",
            "manifest.json": "fb3d4bc79e2628dc8baf25cd845444989e7e3e2cb2212cde4551091fa7b9153a",
        },
        "content": {
            "part-00000.npz": "89c8976daa9270dc64e819f4b06744fa23e43f03801e65bf25443a6a79729f2d",
            "part-00001.npz": "1c44c707d82014d643abdbd8736f31765f8d1259f07b403aed84e6a56b593b48",
            "part-00002.npz": "e87c76c2e96fad79f48eb6c37d9de65e1e11f24b498da4c642420f5268791e5a",
            "manifest.json": "d476089ff50e32d69d68c595aed5cdeaabd12ea7c72dce7fe300e07ba7847462",
        },
        "visibility": {  # issue 29
            "part-00000.npz": "105688ad2cb09b6bd8fd9c8ec379d638c24606e96968ddeecc028165bad70940",
            "part-00001.npz": "dd8644f5fcd4ba79c0fef9f42dacf529e5ad8a5c7054adb2548b59b2b4cfa2de",
            "part-00002.npz": "e800c149088af398676152447854fd655d430698360f4c3aa28f8cd114fdfdc7",
            "manifest.json": "93e180a2567d85cfbb150ccf9c952917287f9ad603b744c5705b88cf68006735",
        },
    },
    "depth nsweeps 1": {
        "files": {
            "part-00000.parquet": "043ac32bc4f4663bfeed684481c5f6087b7aec2e72c985e2043c09a5ae7256df",
            "part-00001.parquet": "772bbf2a40a837e524c9307ddc91cf8a405082ae9bca3e72b55da2604b789a8d",
            "part-00002.parquet": "277004a26da0f2437a6986d8b69791f2396bc7049bb65fd3dafdfb1c626952cb",
            "manifest.json": "c1b96179e4cec9967114b0854bfa1c71ca2ab305a7e0f70045ea075761d04de0",
        },
        "content": {
            "part-00000.parquet": "99174e09585dd739a2616a6b7c2fbafbf0d3dae9d0680a2c386a3974813068e0",
            "part-00001.parquet": "4bb1b1505fbc2aab2df4ac002bb9e5d18a94b95beacaa6703f3f8f20a17b2a3f",
            "part-00002.parquet": "27562e1bf7b16930d3c4a2b67168251c327c1f70f52b8d3741c54bfac5468346",
            "manifest.json": "61848508a4de243b8afe63c5d8c33b6e3bd5c4c3ebf4a85b479250b015867f0b",
        },
    },
    "depth nsweeps 3": {
        "files": {
            "part-00000.parquet": "ff085a4c8e30fa7b97a657066d8d0e2fc53896470c8047c0775b9d6db7d7a1df",
            "part-00001.parquet": "f9f9bdf4a26e890a01dc8a690a00d47be49f09db705335fff12fb9e8294ce0a1",
            "part-00002.parquet": "5332aee32c7c0424a49989fb738ced075b6082855a002e699833084255fec686",
            "manifest.json": "90a2629f6dd1449f855e5010b8fcb2a02fec96435a1ad51a843cef753c3da1b7",
        },
        "content": {
            "part-00000.parquet": "53a00cb44ffe4c0f333c7213642d3f79c2cc7e67303d456635272eb71aa97b90",
            "part-00001.parquet": "cb6e625c0ff58dbfc962b9044e3c485a1718f4853c1beb33ee5be15590e3a878",
            "part-00002.parquet": "d28dad0c1267cee16006cef821dc8e07a4ab3a1e5a1febc524648dbda3387f32",
            "manifest.json": "12d5a767c206a2eedb49418f5b649585f72f3203a8e9e5327f91357de23624cb",
        },
    },
}


def _environment() -> dict:
    return {"numpy": np.__version__, "pyarrow": pyarrow.__version__, "shapely": shapely.__version__}


#: The GT's visibility columns (issue 29), added after the ``content`` digests were recorded: ``content``
#: leaves them out (so the grids and every other column are still pinned to commit 6f19994), ``visibility``
#: pins them (their values and the manifest's ``visibility`` key) on their own.
VIS = "visibility_"


def _manifest_without_volatile_keys(path: Path, drop_checksums: bool, visibility: bool = True) -> bytes:
    manifest = json.loads(path.read_text())
    manifest["dataset"].pop("dataroot")  # an absolute path of this test session
    if drop_checksums:
        for shard in manifest["shards"]:
            shard.pop("sha256")
    if not visibility:
        manifest.pop("visibility", None)
        manifest.pop("class_definitions", None)  # issue 29, after 6f19994: pinned by DEFINITIONS below
        manifest["columns"] = [c for c in manifest.get("columns", []) if not c.startswith(VIS)]
    return json.dumps(manifest, sort_keys=True).encode()


def _parquet_content(path: Path, visibility: bool | None = False) -> bytes:
    """Digest of a shard's schema and values: ``visibility`` False without the visibility columns, True
    of them alone, None of every column."""
    table = pq.read_table(path)
    if visibility is not None:
        table = table.select([c for c in table.column_names if c.startswith(VIS) == visibility])
    digest = hashlib.sha256()
    digest.update(str(table.schema).encode())
    for name in table.column_names:
        digest.update(name.encode())
        for value in table.column(name).to_pylist():
            digest.update(repr(value).encode())
    return digest.hexdigest().encode()


def _npz_content(path: Path, visibility: bool = False) -> bytes:
    digest = hashlib.sha256()
    with np.load(path, allow_pickle=False) as npz:
        for name in npz.files:  # archive order: part of the format
            if name.startswith(VIS) != visibility:
                continue
            value = npz[name]
            digest.update(f"{name}|{value.dtype.str}|{value.shape}".encode())
            digest.update(np.ascontiguousarray(value).tobytes())
    return digest.hexdigest().encode()


def digests(out: Path) -> dict:
    """The levels of digests of one output folder (a ``visibility`` level for GT folders)."""
    files, content, vis = {}, {}, {}
    manifest = out / "manifest.json"
    gt = json.loads(manifest.read_text()).get("format") == "laptnet-gt"
    for path in sorted(out.glob("part-*")):
        files[path.name] = hashlib.sha256(path.read_bytes()).hexdigest()
        reader = _parquet_content if path.suffix == ".parquet" else _npz_content
        content[path.name] = hashlib.sha256(reader(path)).hexdigest()
        if gt:
            vis[path.name] = hashlib.sha256(reader(path, visibility=True)).hexdigest()
    files["manifest.json"] = hashlib.sha256(_manifest_without_volatile_keys(manifest, False)).hexdigest()
    content["manifest.json"] = hashlib.sha256(_manifest_without_volatile_keys(manifest, True, False)).hexdigest()
    if gt:
        vis["manifest.json"] = hashlib.sha256(
            json.dumps(json.loads(manifest.read_text())["visibility"], sort_keys=True).encode()).hexdigest()
        return {"files": files, "content": content, "visibility": vis}
    return {"files": files, "content": content}


#: The runs: gen-gt (default classes) in both shard formats, precompute-depth at factors 16 and 8
#: with 1 and 3 sweeps. Shards of 5 samples (3 shards of 12 samples); some runs use 2 workers so
#: that the parallel path and its re-assembly in shard order are covered too.
RUNS = {
    "gen-gt parquet": ["gen-gt", "--format", "parquet", "--shard-size", "5", "--workers", "2"],
    "gen-gt npz": ["gen-gt", "--format", "npz", "--shard-size", "5", "--workers", "1"],
    "depth nsweeps 1": ["precompute-depth", "--downsample", "16", "--downsample", "8", "--nsweeps", "1",
                        "--shard-size", "5", "--workers", "1"],
    "depth nsweeps 3": ["precompute-depth", "--downsample", "16", "--downsample", "8", "--nsweeps", "3",
                        "--shard-size", "5", "--workers", "2"],
}


@pytest.fixture(scope="module")
def outputs(synth_root, tmp_path_factory):
    from laptnet_cli.cli import main

    found = {}
    for name, args in RUNS.items():
        out = tmp_path_factory.mktemp("identity") / "out"
        command, options = args[0], args[1:]
        main([command, "--dataroot", str(synth_root), "--version", VERSION, "--out", str(out), *options])
        found[name] = digests(out)
        if command == "gen-gt":
            found[name]["definitions"] = json.loads((out / "manifest.json").read_text())["class_definitions"]
    return found


#: The GT manifest's ``class_definitions`` of the default classes (issue 29, spec §3), written out by hand.
DEFINITIONS = {
    "vehicle": {"kind": "box", "categories": ["vehicle.*"]},
    "human": {"kind": "box", "categories": ["human.*"]},
    "movable_object": {"kind": "box", "categories": ["movable_object.*"]},
    "drivable_area": {"kind": "map", "layers": ["drivable_area"]},
    "walkway": {"kind": "map", "layers": ["walkway"]},
}


@pytest.mark.parametrize("run", list(RUNS))
def test_shard_content_and_manifest_are_unchanged(outputs, run):
    got = outputs[run]["content"]
    assert run in RECORDED, f"no recorded digests for {run!r}; got {json.dumps(outputs[run], indent=1)}"
    assert got == RECORDED[run]["content"], f"{run}: output content changed; now {json.dumps(got, indent=1)}"
    if "definitions" in outputs[run]:
        assert outputs[run]["definitions"] == DEFINITIONS
    if "visibility" in outputs[run]:
        got = outputs[run]["visibility"]
        assert got == RECORDED[run].get("visibility"), f"{run}: visibility columns changed; now {json.dumps(got)}"


@pytest.mark.parametrize("run", list(RUNS))
def test_shard_files_are_byte_identical(outputs, run):
    got = outputs[run]["files"]
    if _environment() != RECORDED_WITH:  # pyproject's test extra pins these: a move is a change to re-record
        pytest.fail(f"file bytes were recorded with {RECORDED_WITH}, this is {_environment()}: install the test "
                    "extra's versions (pyproject.toml), or, with the content digests passing, move the pins and "
                    f"re-record RECORDED_WITH and RECORDED[{run!r}]['files'] as {json.dumps(got, indent=1)}",
                    pytrace=False)
    assert run in RECORDED, f"no recorded digests for {run!r}; got {json.dumps(outputs[run], indent=1)}"
    assert got == RECORDED[run]["files"], f"{run}: output bytes changed; now {json.dumps(got, indent=1)}"


# --- coverage, predictions and a short training run (issue 21: pinned before Layout II's moves) ----
#: Training and prediction digests depend on the CPU's float kernels (torch picks AVX2 or AVX-512
#: code), so they are recorded per ``torch.backends.cpu.get_cpu_capability()`` and compared only
#: there; coverage is numpy-only and compared everywhere, like gen-gt and depth.
RECORDED_MODEL: dict = {
    # Re-recorded for issue 24 on a 2-core AVX2 AMD EPYC, torch 2.13.0+cpu: fp32 on such a CPU now trains
    # NCHW (channels_last only where bf16 is native) with the fused Adam, which round the float sums
    # differently (step-6 loss 0.86798 -> 0.86272). With those two defaults patched back (channels_last,
    # torch's default Adam) the tree reproduced the digests recorded with commit 62f53d6 exactly
    # (4dda761c..., 0d8fe246..., 0af22dd5...; predictions 44157383...): nothing else moved.
    "AVX2": {
        "run": {
            "weights": "2dd5877d11129193cfca93e1ceec8ed52d3c0df0b47fc826697bb6ccab683f52",
            "optimizer": "0d292e721b05c8c0de09796171a86ded886c32235ffbe1aaac3ea50030c8bb99",
            "metrics": "1094978525641d3bb40cfb1f62c76f35c2f6079eb4b065e6b95be61ed656b3ea",
            "step": 6,
        },
        "predictions": {
            "part-00000.parquet": "c681bc94d3beb576154f6141486e32afef386f18fc7903040a3f676e5dcafd8c",
            "manifest.json": "9f66e8861af0df3a0a644d3a4054ad7529c2d157d1a30cb2333988324646f7a8",
        },
    },
}
RECORDED_COVERAGE: dict = {  # recorded with commit 62f53d6
    "part-00000.parquet": "2b15359b96f3d2e4665cd668a43e7737d83f672e89a45618c267f59b25c6e1a4",
    "part-00001.parquet": "d2b8caa9a1f0518d442aaeb7f668c598832691cb41f4e20d12b0cebbad954cc0",
    "part-00002.parquet": "cc2ed3c57884951861fe1cedac00175f5743c57c8edef1083b281746146187fe",
    "manifest.json": "3ccd1dafe47bf20f990ac85b90dbbbb4f05593749af52f084a58934912b35415",
}

VOLATILE_MANIFEST_KEYS = ("gt", "depth", "checkpoint")  # absolute paths of this test session


def _content_only_manifest(path: Path) -> str:
    manifest = json.loads(path.read_text())
    manifest["dataset"].pop("dataroot")
    for key in VOLATILE_MANIFEST_KEYS:
        manifest.pop(key, None)
    for shard in manifest["shards"]:
        shard.pop("sha256")
    return hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()


def _folder_content(out: Path) -> dict:
    got = {p.name: hashlib.sha256(_parquet_content(p)).hexdigest() for p in sorted(out.glob("part-*.parquet"))}
    got["manifest.json"] = _content_only_manifest(out / "manifest.json")
    return got


def _run_content(run: Path) -> dict:
    """The tensors of last.pt (weights, optimiser state) and metrics.jsonl without its timings."""
    import torch

    ckpt = torch.load(run / "last.pt", weights_only=True)
    weights = hashlib.sha256()
    for name, value in sorted(ckpt["state_dict"].items()):
        weights.update(name.encode() + value.numpy().tobytes())
    optim = hashlib.sha256()
    for key, state in sorted(ckpt["optimizer"]["state"].items()):
        for name, value in sorted(state.items()):
            optim.update(f"{key}.{name}".encode() + value.numpy().tobytes())
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    for line in lines:
        line.pop("samples_per_second", None)
    metrics = hashlib.sha256(json.dumps(lines, sort_keys=True).encode()).hexdigest()
    return {"weights": weights.hexdigest(), "optimizer": optim.hexdigest(), "metrics": metrics,
            "step": int(ckpt["step"])}


@pytest.fixture(scope="module")
def model_outputs(train_inputs, tmp_path_factory):
    """coverage of the session's GT and depth; a 6-step training run; its predictions."""
    from laptnet_cli.cli import main

    base = tmp_path_factory.mktemp("identity-model")
    common = ["--dataroot", str(train_inputs["root"]), "--version", VERSION, "--gt", str(train_inputs["gt"]),
              "--depth", str(train_inputs["depth"])]
    main(["coverage", *common, "--out", str(base / "coverage"), "--shard-size", "5"])
    main(["train", *common, "--out", str(base / "run"), "--encoder", "resnet18", "--encoder-width", "8",
          "--channels", "16", "--decoder-width", "8", "--downsample", "16", "--downsample", "8", "--steps", "6",
          "--val-every", "3", "--batch-size", "2", "--lr", "3e-3", "--workers", "0", "--precision", "fp32",
          "--seed", "3"])
    main(["eval", "--checkpoint", str(base / "run" / "last.pt"), *common, "--save-predictions", str(base / "pred"),
          "--workers", "0", "--precision", "fp32", "--split", "all"])
    return {"coverage": _folder_content(base / "coverage"), "run": _run_content(base / "run"),
            "predictions": _folder_content(base / "pred")}


def test_coverage_is_unchanged(model_outputs):
    got = model_outputs["coverage"]
    assert RECORDED_COVERAGE, f"no recorded coverage digests; got {json.dumps(got, indent=1)}"
    assert got == RECORDED_COVERAGE, f"coverage output changed; now {json.dumps(got, indent=1)}"


@pytest.mark.parametrize("what", ["run", "predictions"])
def test_training_and_predictions_are_unchanged(model_outputs, what):
    import torch

    capability = torch.backends.cpu.get_cpu_capability()
    got = model_outputs[what]
    if capability not in RECORDED_MODEL:
        pytest.skip(f"recorded on {sorted(RECORDED_MODEL)} only, this CPU runs {capability}; got "
                    f"{json.dumps(got, indent=1)}")
    assert got == RECORDED_MODEL[capability][what], f"{what} changed; now {json.dumps(got, indent=1)}"


def test_the_test_extra_pins_the_writers_the_bytes_were_recorded_with():
    import tomllib

    extra = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]["test"]
    pins = dict(req.split("==") for req in extra if "==" in req)
    assert {name: pins.get(name) for name in RECORDED_WITH} == RECORDED_WITH
