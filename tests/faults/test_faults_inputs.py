"""Bad input, command by command: every case damages a copy of the session dataset (or its stage
outputs, or gives a bad option), runs each command that must notice, and checks the refusal of
spec §8: exit 2, one line ``error: <file or option>: <reason>``, no traceback, nothing left that
could pass for finished output.

The table below is the list of cases; ``EXPECT`` of a case maps each command to the pattern its
message must match.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import pytest
from faultkit import (
    DATA_COMMANDS,
    Ctx,
    assert_refused,
    command,
    copy_folder,
    edit_json,
    finished_outputs,
    flip_byte,
    replace_bytes,
    run_cli,
    table,
    truncate,
)

NAN = math.nan


@dataclass(frozen=True)
class Case:
    name: str
    expect: dict  # command -> pattern of its error line
    damage: Callable | None = None  # (ctx, variants) -> None: damages the case's copies
    argv: Callable | None = None  # (ctx, command name, argv) -> argv: other options
    also: dict = field(default_factory=dict)  # command -> pattern its output must show (it succeeds)


def every(pattern: str, commands=DATA_COMMANDS) -> dict:
    return {name: pattern for name in commands}


def option(argv: list, name: str, *values) -> list:
    """``argv`` with every ``name VALUE...`` replaced by one ``name values`` (appended when absent)."""
    out, i, arity = [], 0, len(values)
    while i < len(argv):
        if argv[i] == name:
            i += 1 + arity
            continue
        out.append(argv[i])
        i += 1
    return out + [name, *values]


# --- damages ------------------------------------------------------------------------------------
def _file(ctx: Ctx, token_of: str, channel: str):
    token = ctx.facts.train[0] if token_of == "train" else ctx.facts.val[0]
    return ctx.root / ctx.facts.files[(token, channel)]


def _both_images(fn):
    """Damage CAM_FRONT of the first train and the first val sample (train, eval and viz meet one)."""
    def damage(ctx, _):
        for which in ("train", "val"):
            fn(_file(ctx, which, "CAM_FRONT"))
    return damage


def _record(name: str, token_key, edit):
    def damage(ctx, _):
        token = token_key(ctx)

        def apply(records):
            (rec,) = [r for r in records if r["token"] == token]
            edit(rec)
        edit_json(table(ctx.root, name), apply)
    return damage


def _pose(ctx):
    return ctx.facts.pose_of[(ctx.facts.train[0], "LIDAR_TOP")]


def _calib(ctx):
    return ctx.facts.calib_of["CAM_FRONT"]


def _map(edit):
    def damage(ctx, _):
        edit_json(ctx.root / "maps" / "expansion" / f"{ctx.facts.location}.json", edit)
    return damage


def _drivable_polygon(m) -> dict:
    token = m["drivable_area"][0]["polygon_tokens"][0]
    return next(p for p in m["polygon"] if p["token"] == token)


def _missing_node(m):
    _drivable_polygon(m)["exterior_node_tokens"][0] = "no-such-node"


def _nan_node(m):
    first = _drivable_polygon(m)["exterior_node_tokens"][0]
    next(n for n in m["node"] if n["token"] == first)["x"] = NAN


def _set(attr, make):
    def damage(ctx, variants):
        setattr(ctx, attr, make(ctx, variants))
    return damage


def _damaged_copy(attr: str, fn):
    """A copy of the session's GT / depth / run folder, damaged by ``fn(folder)``."""
    def damage(ctx, _):
        folder = copy_folder(getattr(ctx, attr), ctx.out.parent / f"{attr}-copy")
        fn(folder)
        setattr(ctx, attr, folder)
    return damage


def _manifest_dataset(key, value):
    def fn(folder):
        edit_json(folder / "manifest.json", lambda m: m["dataset"].__setitem__(key, value))
    return fn


def _truncate_checkpoints(folder):
    truncate(folder / "best.pt", 0.5)
    truncate(folder / "last.pt", 0.5)


def _resume(ctx, name, argv):
    return option(option(argv, "--out", str(ctx.run)), "--resume") if name == "train" else argv


def _out_at(where):
    """Outputs at a regular file (``where="file"``) or under one (``"under"``)."""
    def argv_for(ctx, name, argv):
        blocker = ctx.out / "a-file"
        blocker.write_text("not a folder\n")
        target = str(blocker if where == "file" else blocker / "sub")
        opt = {"eval": "--save-predictions"}.get(name, "--out")
        return option(argv, opt, target)
    return argv_for


def _version(ctx, name, argv):
    return option(argv, "--version", "v9.9-nope")


STAGE_READERS = ("coverage", "train", "eval", "viz")
CHECKPOINT_READERS = ("eval", "viz")
IMAGE_READERS = ("train", "eval", "viz")
DEPTH_PAIRS = ("coverage", "train", "eval")

# --- the cases ----------------------------------------------------------------------------------------
CASES = [
    Case("missing-table", every(r"sample_annotation\.json: table missing"),
         lambda ctx, _: table(ctx.root, "sample_annotation").unlink()),
    Case("malformed-json", every(r"scene\.json: malformed JSON"),
         lambda ctx, _: truncate(table(ctx.root, "scene"), 0.5)),
    Case("record-missing-field", every(r"sample\.json: record 0 \(token \w+\) has no field 'timestamp'"),
         lambda ctx, _: edit_json(table(ctx.root, "sample"), lambda recs: recs[0].pop("timestamp"))),
    Case("unknown-version-folder", every(r"v9\.9-nope: no such version folder \(found: v1\.0-synth\)|--version: "
                                         r"'v9\.9-nope' but .*manifest\.json was made from 'v1\.0-synth'"),
         argv=_version),
    Case("nan-quaternion-ego-pose", every(r"ego_pose\.json: record \w+ field 'rotation' must be a quaternion"),
         _record("ego_pose", _pose, lambda r: r.__setitem__("rotation", [NAN, 0.0, 0.0, 0.0]))),
    Case("zero-quaternion-calibration", every(r"calibrated_sensor\.json: record \w+ field 'rotation' must be a "
                                              r"quaternion \(w, x, y, z\) of 4 finite numbers, not all zero"),
         _record("calibrated_sensor", _calib, lambda r: r.__setitem__("rotation", [0.0, 0.0, 0.0, 0.0]))),
    Case("nan-translation-ego-pose", every(r"ego_pose\.json: record \w+ field 'translation' must be 3 finite numbers"),
         _record("ego_pose", _pose, lambda r: r["translation"].__setitem__(0, NAN))),
    Case("nan-translation-calibration", every(r"calibrated_sensor\.json: record \w+ field 'translation' must be 3 "
                                              r"finite numbers"),
         _record("calibrated_sensor", _calib, lambda r: r["translation"].__setitem__(2, NAN))),
    Case("nan-camera-intrinsic", every(r"calibrated_sensor\.json: record \w+ camera_intrinsic must be an invertible "
                                       r"3x3 matrix of finite numbers"),
         _record("calibrated_sensor", _calib, lambda r: r["camera_intrinsic"][0].__setitem__(0, NAN))),
    Case("missing-camera-file", every(r"samples/CAM_FRONT/\S+\.jpg: image file missing", IMAGE_READERS),
         _both_images(lambda path: path.unlink()), also={"info": r"missing: samples/CAM_FRONT/"}),
    Case("truncated-jpeg", every(r"samples/CAM_FRONT/\S+\.jpg: truncated JPEG \(no end-of-image marker\)",
                                 IMAGE_READERS),
         _both_images(lambda path: truncate(path, 0.5))),
    Case("not-a-jpeg", every(r"samples/CAM_FRONT/\S+\.jpg: not a readable image", IMAGE_READERS),
         _both_images(lambda path: replace_bytes(path, b"this is not an image\n"))),
    Case("missing-lidar-file", {"precompute-depth": r"samples/LIDAR_TOP/\S+\.pcd\.bin: LiDAR file missing"},
         lambda ctx, _: _file(ctx, "train", "LIDAR_TOP").unlink(), also={"info": r"missing: samples/LIDAR_TOP/"}),
    Case("truncated-pcd-bin", {"precompute-depth": r"LIDAR_TOP/\S+\.pcd\.bin: truncated or not a \.pcd\.bin "
                                                   r"\(1234 bytes is not a multiple of 20"},
         lambda ctx, _: truncate(_file(ctx, "train", "LIDAR_TOP"), 1234)),
    Case("empty-pcd-bin", {"precompute-depth": r"LIDAR_TOP/\S+\.pcd\.bin: empty LiDAR file \(0 bytes: no points"},
         lambda ctx, _: replace_bytes(_file(ctx, "train", "LIDAR_TOP"), b"")),
    Case("missing-map-expansion", {"gen-gt": r"maps/expansion/[\w-]+\.json: map expansion file missing"},
         lambda ctx, _: (ctx.root / "maps" / "expansion" / f"{ctx.facts.location}.json").unlink(),
         also={"info": r"map expansion file missing"}),
    Case("map-polygon-unknown-node", {"gen-gt": r"expansion/[\w-]+\.json: polygon \w+ references unknown node "
                                                r"no-such-node"},
         _map(_missing_node), also={"info": r"references unknown node"}),
    Case("map-node-nan", {"gen-gt": r"expansion/[\w-]+\.json: node \w+ has a non-finite coordinate \(x=nan"},
         _map(_nan_node), also={"info": r"non-finite coordinate"}),
    Case("map-layer-missing", {"gen-gt": r"expansion/[\w-]+\.json: map has no polygon layer 'carpark_area'"},
         _map(lambda m: m.pop("carpark_area")), argv=lambda ctx, name, argv: option(argv, "--classes", "carpark_area")),
    Case("unknown-class", {"gen-gt": r"--classes: unknown class or map layer 'unicorn'",
                           "train": r"--classes: unicorn not in \S+manifest\.json"},
         argv=lambda ctx, name, argv: option(argv, "--classes", "vehicle,unicorn")),
    Case("unknown-map-layer", {"gen-gt": r"--classes: unknown class or map layer 'helipad_layer'"},
         argv=lambda ctx, name, argv: option(argv, "--classes", "drivable_area,helipad_layer")),
    Case("xbound-uneven", {"gen-gt": r"--xbound: \(MAX - MIN\) / STEP must be a whole number, got 333\.333"},
         argv=lambda ctx, name, argv: option(argv, "--xbound", "-50", "50", "0.3")),
    Case("xbound-zero-step", {"gen-gt": r"--xbound: need MIN < MAX and STEP > 0, got \(-50\.0, 50\.0, 0\.0\)"},
         argv=lambda ctx, name, argv: option(argv, "--xbound", "-50", "50", "0")),
    Case("xbound-negative-step", {"gen-gt": r"--xbound: need MIN < MAX and STEP > 0, got \(-50\.0, 50\.0, -0\.5\)"},
         argv=lambda ctx, name, argv: option(argv, "--xbound", "-50", "50", "-0.5")),
    Case("downsample-does-not-divide", {"precompute-depth": r"--downsample",
                                        "train": r"--downsample: 32 not in \S+manifest\.json \(it has 16, 8\)"},
         argv=lambda ctx, name, argv: option(argv, "--downsample", "7" if name == "precompute-depth" else "32")),
    Case("gt-of-another-split", {"train": r"gt-train-only/manifest\.json: no ground truth for 4 of the 4 validation "
                                          r"samples \(split 'val'\)",
                                 "eval": r"gt-train-only/manifest\.json: no ground truth for 4 of the 4 samples of "
                                         r"split 'val', e\.g\. ",
                                 "coverage": r"gt-train-only/manifest\.json: no ground truth for 4 of the 12 samples "
                                             r"of \S+depth, e\.g\. "},
         _set("gt", lambda ctx, v: v("gt-train-only"))),
    Case("gt-depth-other-dataset", every(r"gt/manifest\.json was made from the dataset \S+ but \S+manifest\.json "
                                         r"from /elsewhere/dataroot", DEPTH_PAIRS),
         _damaged_copy("depth", _manifest_dataset("dataroot", "/elsewhere/dataroot"))),
    Case("gt-depth-other-version", every(r"gt/manifest\.json is of dataset version 'v1\.0-synth' but \S+manifest\.json "
                                         r"of 'v1\.0-other'", DEPTH_PAIRS),
         _damaged_copy("depth", _manifest_dataset("version", "v1.0-other"))),
    Case("checkpoint-other-grid", {**every(r"best\.pt: grid xbound \[-32\.0, 32\.0, 1\.0\] differs from \S+gt-grid16/"
                                           r"manifest\.json's \[-16\.0, 16\.0, 1\.0\]", CHECKPOINT_READERS),
                                   "train": r"last\.pt: grid xbound \[-32\.0, 32\.0, 1\.0\] differs"},
         _set("gt", lambda ctx, v: v("gt-grid16")), argv=_resume),
    Case("checkpoint-other-classes", every(r"best\.pt: classes vehicle, human, movable_object, drivable_area, walkway "
                                           r"but \S+gt-vehicle/manifest\.json has vehicle \(missing human",
                                           CHECKPOINT_READERS),
         _set("gt", lambda ctx, v: v("gt-vehicle"))),
    Case("checkpoint-other-preprocessing", every(r"depth-48/manifest\.json: recorded image preprocessing differs from "
                                                 r"the requested one \(requested vs recorded: final_dim",
                                                 CHECKPOINT_READERS),
         _set("depth", lambda ctx, v: v("depth-48"))),
    Case("truncated-checkpoint", {**every(r"run-copy/best\.pt: not a readable checkpoint \(truncated or corrupt\?\)",
                                          CHECKPOINT_READERS),
                                  "train": r"run-copy/last\.pt: not a readable checkpoint \(truncated or corrupt\?\)"},
         _damaged_copy("run", _truncate_checkpoints), argv=_resume),
    Case("truncated-gt-shard", every(r"gt-copy/part-00000\.parquet: checksum does not match the manifest",
                                     STAGE_READERS),
         _damaged_copy("gt", lambda folder: truncate(folder / "part-00000.parquet", 0.5))),
    Case("changed-depth-shard", every(r"depth-copy/part-00000\.parquet: checksum does not match the manifest",
                                      STAGE_READERS),
         _damaged_copy("depth", lambda folder: flip_byte(folder / "part-00000.parquet", 0.5))),
    Case("unfinished-gt-folder", every(r"gt-copy/manifest\.json: missing; \S+ is not a finished output folder "
                                       r"\(interrupted run\?\)", STAGE_READERS),
         _damaged_copy("gt", lambda folder: (folder / "manifest.json").unlink())),
    Case("output-is-a-file", {**every(r"a-file exists and is not a folder",
                                      ("gen-gt", "precompute-depth", "coverage", "train", "viz")),
                              "eval": r"--save-predictions: \S+a-file exists and is not a folder"},
         argv=_out_at("file")),
    Case("output-under-a-file", {**every(r"--out: cannot create \S+a-file/sub: \S+a-file is a file, not a folder",
                                         ("gen-gt", "precompute-depth", "coverage", "train", "viz")),
                                 "eval": r"--save-predictions: cannot create \S+a-file/sub: \S+a-file is a file"},
         argv=_out_at("under")),
]

PAIRS = [(case, name) for case in CASES for name in case.expect]


@pytest.mark.parametrize("case, name", PAIRS, ids=[f"{c.name}/{n}" for c, n in PAIRS])
def test_bad_input_is_refused_in_one_line(case, name, ctx_for, capsys):
    ctx = ctx_for(case.name, case.damage)
    argv = command(ctx, name)
    if case.argv is not None:
        argv = case.argv(ctx, name, argv)
    outcome = run_cli(argv, capsys)
    assert_refused(outcome, case.expect[name], finished_outputs(ctx, name))


ALSO = [(case, name) for case in CASES for name in case.also]


@pytest.mark.parametrize("case, name", ALSO, ids=[f"{c.name}/{n}" for c, n in ALSO])
def test_info_reports_the_damage_it_summarises(case, name, ctx_for, capsys):
    """``info`` is a summary: a missing file or a broken map is in its report, and it ends well."""
    ctx = ctx_for(case.name, case.damage)
    outcome = run_cli(command(ctx, name), capsys)
    assert outcome.crashed is None and outcome.code == 0, outcome.err
    assert re.search(case.also[name], re.sub(r"\s+", " ", outcome.out)), outcome.out


def test_debug_shows_the_traceback_instead(ctx_for, capsys):
    ctx = ctx_for("missing-table", CASES[0].damage)
    outcome = run_cli(["--debug", *command(ctx, "gen-gt")], capsys)
    assert outcome.crashed is not None and "sample_annotation.json: table missing" in str(outcome.crashed)
