"""``--point-features xyzi|xyzit`` (issue 32): the sweep time lag as a fifth point feature of laptnet-pp and
pointpillars. The time column against the raw sample_data.json timestamps (and the devkit's
``from_file_multisweep``), the other columns unchanged, the setting's defaults and its back-compat (a
checkpoint written before it loads as xyzi, evaluates and resumes as xyzi), the pillar encoder's width and
its use of the fifth feature, and --resume keeping the run's value."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from laptnet_cli.cli import main
from laptnet_cli.model import ModelConfig, ModelError, build_model
from stage_args import refused, stage_args

VERSION = "v1.0-synth"
XB = YB = (-32.0, 32.0, 1.0)  # the session GT's grid (tests/conftest.py)
ZBOUND = (-10.0, 10.0)
TINY_PP = ["--model", "pointpillars", "--channels", "8", "--decoder-width", "8", "--classes", "vehicle",
           "--batch-size", "2", "--val-every", "2", "--precision", "fp32", "--workers", "0", "--log-every", "0"]


# --- the time-lag column against the raw tables ---------------------------------------------------------
def _rotation(q) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _json_points(root, token: str, nsweeps: int) -> tuple[np.ndarray, list]:
    """(P, 5) float64 x, y, z (grid frame), intensity, time lag of a sample, from the JSON tables and the
    .pcd.bin files alone: the key-frame LIDAR_TOP sample_data, then its ``prev`` chain walked by hand; the
    time lag of a sweep is ``1e-6 * key timestamp - 1e-6 * its timestamp`` (the devkit's
    from_file_multisweep), every point of it. Also the sweeps' raw timestamps, key frame first."""
    folder = root / VERSION
    load = lambda name: {r["token"]: r for r in json.loads((folder / f"{name}.json").read_text())}  # noqa: E731
    sample_data, ego_pose, calib, sensor = load("sample_data"), load("ego_pose"), load("calibrated_sensor"), load(
        "sensor")
    [sd] = [r for r in sample_data.values() if r["sample_token"] == token and r["is_key_frame"]
            and sensor[calib[r["calibrated_sensor_token"]]["sensor_token"]]["channel"] == "LIDAR_TOP"]
    key_pose, key_time = ego_pose[sd["ego_pose_token"]], sd["timestamp"]
    w, x, y, z = key_pose["rotation"]
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))  # the grid frame: heading only (spec §2)
    grid_rot = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    parts, stamps = [], []
    while True:
        raw = np.fromfile(root / sd["filename"], dtype="<f4").reshape(-1, 5).astype(np.float64)
        cs, pose = calib[sd["calibrated_sensor_token"]], ego_pose[sd["ego_pose_token"]]
        world = (raw[:, :3] @ _rotation(cs["rotation"]).T + cs["translation"]) @ _rotation(pose["rotation"]).T \
            + pose["translation"]
        xyz = (world - np.array(key_pose["translation"])) @ grid_rot
        lag = 1e-6 * key_time - 1e-6 * sd["timestamp"]
        parts.append(np.concatenate([xyz, raw[:, 3:4], np.full((len(raw), 1), lag)], axis=1))
        stamps.append(sd["timestamp"])
        if len(parts) == nsweeps or not sd["prev"]:
            break
        sd = sample_data[sd["prev"]]
    pts = np.concatenate(parts)
    i, j = np.floor((pts[:, 0] - XB[0]) / XB[2]), np.floor((pts[:, 1] - YB[0]) / YB[2])
    keep = (i >= 0) & (i < 64) & (j >= 0) & (j < 64) & (pts[:, 2] >= ZBOUND[0]) & (pts[:, 2] < ZBOUND[1])
    return pts[keep], stamps


@pytest.fixture(scope="module")
def dataset(synth_root):
    from laptnet_cli.runtime import load_dataset

    return load_dataset(synth_root, VERSION, None, False)


def _grid():
    from laptnet_cli.conventions import GridConfig

    return GridConfig(XB, YB)


def _sample_tokens(root) -> list:
    return [r["token"] for r in json.loads((root / VERSION / "sample.json").read_text())]


def test_time_lag_column_is_the_devkit_definition_from_the_raw_timestamps(dataset, synth_root):
    from laptnet_cli.batches.points import grid_points

    nsweeps = 4
    for token in _sample_tokens(synth_root)[:3]:  # each with a chain of >= 4 sweeps (9 recorded before a scene)
        got = grid_points(dataset, token, nsweeps, 0.0, _grid(), ZBOUND, point_features="xyzit")
        want, stamps = _json_points(synth_root, token, nsweeps)
        assert got.dtype == np.float32 and got.shape == want.shape and got.shape[1] == 5 and len(want) > 1000
        np.testing.assert_allclose(got[:, :4], want[:, :4], atol=2e-5, rtol=0)
        # the time column exactly: float64 seconds, then float32 (the devkit's expression)
        assert np.array_equal(got[:, 4], want[:, 4].astype(np.float32))
        lags = list(dict.fromkeys(got[:, 4].tolist()))  # distinct, in order of the points: key frame first
        assert len(stamps) == nsweeps and len(set(stamps)) == nsweeps  # the synth's sweeps have their own times
        assert lags[0] == 0.0 and len(lags) == nsweeps and all(b > a for a, b in zip(lags, lags[1:], strict=False))
        assert all(0.045 < b - a < 0.055 for a, b in zip(lags, lags[1:], strict=False))  # 20 Hz sweeps, ~50 ms apart


def test_time_lags_equal_the_devkits_from_file_multisweep(dataset, synth_root):
    from oracles import require

    require("nuscenes")
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils.data_classes import LidarPointCloud

    from laptnet_cli.batches.points import grid_points

    nusc = NuScenes(VERSION, str(synth_root), verbose=False)
    sample = nusc.sample[1]
    _, times = LidarPointCloud.from_file_multisweep(nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=3, min_distance=0)
    got = grid_points(dataset, sample["token"], 3, 0.0, _grid(), ZBOUND, point_features="xyzit")[:, 4]
    theirs = times[0]  # (N,) float64, one value per point of a sweep, key frame first
    assert list(dict.fromkeys(got.tolist())) == list(dict.fromkeys(theirs.astype(np.float32).tolist()))
    assert len(set(theirs.tolist())) == 3
    for lag in set(got.tolist()):  # each sweep's points in the grid are among that sweep's points
        assert 0 < (got == lag).sum() <= (theirs.astype(np.float32) == lag).sum()


def test_xyz_and_intensity_are_those_of_xyzi(dataset, synth_root):
    from laptnet_cli.batches.points import grid_points

    aug = np.eye(4)
    aug[:2, :2] = [[0.6, -0.8], [0.8, 0.6]]
    aug[1] *= -1  # a rotation and a y flip, as the training augmentation makes
    for token in _sample_tokens(synth_root)[4:6]:
        for bev_aug in (None, aug):
            five = grid_points(dataset, token, 3, 0.5, _grid(), ZBOUND, bev_aug, point_features="xyzit")
            four = grid_points(dataset, token, 3, 0.5, _grid(), ZBOUND, bev_aug, point_features="xyzi")
            assert four.shape[1] == 4 and five.shape == (len(four), 5) and np.array_equal(five[:, :4], four)
    assert grid_points(dataset, token, 3, 0.5, _grid(), ZBOUND).shape[1] == 4  # no setting given: xyzi


def test_viz_draws_the_models_own_points(dataset, synth_root):
    """viz draws the points its point model's reader reads (SampleReader.points)."""
    from laptnet_cli.batches.reader import SampleReader
    from laptnet_cli.pictures import pillar_picture

    def points(lidar):
        return SampleReader(dataset, ".", None, (), (), None, _grid(), reads=("points",), lidar=lidar,
                            zbound=ZBOUND).points(token)

    token = _sample_tokens(synth_root)[2]
    lidar = {"nsweeps": 3, "min_distance": 0.0, "max_points": 32}
    five = points({**lidar, "point_features": "xyzit"})
    four = points(lidar)  # a reader's lidar of before: xyzi
    assert five.shape == (len(four), 5) and four.shape[1] == 4
    assert np.array_equal(pillar_picture(five, _grid(), 128), pillar_picture(four, _grid(), 128))


# --- the setting: defaults, back-compat, refusals ---------------------------------------------------------
def _cfg(model: str, **kw) -> ModelConfig:
    return ModelConfig(model=model, encoder="resnet18", channels=4, factors=(16,), decoder_width=8,
                       encoder_base_width=8, n_classes=2, xbound=(-8.0, 8.0, 1.0), ybound=(-8.0, 8.0, 1.0), **kw)


def test_new_configs_default_to_xyzit_old_ones_load_as_xyzi_camera_models_refuse_it():
    for model in ("pointpillars", "laptnet-pp"):
        new = _cfg(model)
        assert new.point_features == "xyzit" and new.lidar["point_features"] == "xyzit"
        assert ModelConfig.from_dict(new.to_dict()).point_features == "xyzit"
        legacy = {k: v for k, v in new.to_dict().items() if k != "point_features"}  # written before the setting
        assert ModelConfig.from_dict(legacy).point_features == "xyzi"
        assert _cfg(model, point_features="xyzi").lidar["point_features"] == "xyzi"
        with pytest.raises(ModelError, match="point_features: expected one of xyzi, xyzit"):
            _cfg(model, point_features="xyz")
    for model in ("laptnet", "lss"):
        assert _cfg(model).point_features is None
        assert ModelConfig.from_dict(_cfg(model).to_dict()).point_features is None
        with pytest.raises(ModelError, match="point_features: a setting of laptnet-pp and pointpillars only"):
            _cfg(model, point_features="xyzit")


@pytest.mark.parametrize("extra,needle", [
    (["--model", "lss", "--point-features", "xyzit"], "--point-features: a setting of --model laptnet-pp or "
                                                      "pointpillars, not of --model lss"),
    (["--model", "laptnet", "--point-features", "xyzi"], "--point-features: a setting of --model laptnet-pp"),
    (["--model", "pointpillars", "--point-features", "xyzt"], "--point-features: 'xyzt' is not one of xyzi, xyzit"),
])
def test_train_refuses_a_wrong_point_features_option(train_inputs, tmp_path, capsys, extra, needle):
    err = refused(stage_args("train", train_inputs, "--out", str(tmp_path / "run"), *extra, "--steps", "1"), capsys)
    assert needle in err
    assert not (tmp_path / "run").exists()


def test_the_toml_key_reaches_the_model_config_as_the_flag_does(tmp_path):
    from laptnet_cli.errors import LaptnetError
    from laptnet_cli.train.config import build_config, model_config

    grid = _grid()
    toml = tmp_path / "pp.toml"
    toml.write_text('model = "pointpillars"\npoint-features = "xyzi"\nnsweeps = 3\n')
    assert model_config(build_config({}, toml), grid, 1).point_features == "xyzi"
    assert model_config(build_config({"point_features": "xyzit"}, toml), grid, 1).point_features == "xyzit"  # flag wins
    assert model_config(build_config({"model": "laptnet-pp"}), grid, 1).point_features == "xyzit"  # the default
    toml.write_text('model = "pointpillars"\npoint_features = "xyz"\n')
    with pytest.raises(LaptnetError, match="--point-features: 'xyz' is not one of xyzi, xyzit"):
        build_config({}, toml)


# --- the pillar encoder -----------------------------------------------------------------------------------
def _points(n: int, seed: int = 0) -> tuple:
    g = torch.Generator().manual_seed(seed)
    xyz = torch.rand(n, 3, generator=g) * torch.tensor([16.0, 16.0, 4.0]) - torch.tensor([8.0, 8.0, 2.0])
    lag = 0.05 * torch.randint(0, 3, (n, 1), generator=g)  # three sweeps
    return torch.cat([xyz, torch.rand(n, 1, generator=g), lag], 1), torch.randint(0, 2, (n,), generator=g)


@pytest.mark.parametrize("model", ["pointpillars", "laptnet-pp"])
def test_the_encoder_is_ten_wide_with_xyzit_nine_with_xyzi(model):
    assert build_model(_cfg(model)).pillars.linear.in_features == 10
    assert build_model(_cfg(model, point_features="xyzi")).pillars.linear.in_features == 9
    with pytest.raises(ValueError, match=r"expected \(P, 5\)"):  # a width that is not the model's: refused
        build_model(_cfg("pointpillars")).pillars(torch.zeros(3, 4), torch.zeros(3, dtype=torch.long), 1)


def test_the_fifth_feature_changes_the_logits():
    """A plant: the time lag zeroed must change the logits of a model with nonzero weights (an encoder that
    dropped or ignored column 5 would give the same logits)."""
    torch.manual_seed(0)
    model = build_model(_cfg("pointpillars")).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn_like(p) * 0.5)
        points, batch = _points(400)
        got = model(points, batch, 2)
        zeroed = points.clone()
        zeroed[:, 4] = 0
        assert not torch.allclose(model(zeroed, batch, 2), got, atol=1e-4)
        # and only column 5 of the first layer reads it: its weight column zeroed, the lag is ignored
        model.pillars.linear.weight[:, 4] = 0
        assert torch.equal(model(zeroed, batch, 2), model(points, batch, 2))


# --- through the commands: an old checkpoint, resume ----------------------------------------------------
def _ckpt(path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def _make_legacy(run) -> None:
    """RUN/last.pt and best.pt as a run written before --point-features saved them: no point_features key in
    the model config or the train config."""
    for name in ("last.pt", "best.pt"):
        ckpt = _ckpt(run / name)
        del ckpt["model_config"]["point_features"]
        del ckpt["train_config"]["point_features"]
        torch.save(ckpt, run / name)
    config = json.loads((run / "config.json").read_text())
    config.pop("point_features", None)
    (run / "config.json").write_text(json.dumps(config))


def test_an_old_checkpoint_loads_evaluates_and_resumes_as_xyzi(train_inputs, tmp_path, capsys):
    run = tmp_path / "old"
    main(stage_args("train", train_inputs, "--out", str(run), *TINY_PP, "--point-features", "xyzi", "--steps", "2"))
    assert _ckpt(run / "last.pt")["model_config"]["point_features"] == "xyzi"
    _make_legacy(run)
    report = tmp_path / "report.json"
    main(stage_args("eval", train_inputs, "--checkpoint", str(run / "last.pt"), "--split", "val", "--report",
                    str(report), "--workers", "0"))
    assert json.loads(report.read_text())["rows"][0]["model"] == "pointpillars"
    err = refused(["train", "--out", str(run), "--resume", "--steps", "4", "--point-features", "xyzit"], capsys)
    assert "--point-features: 'xyzit' differs from the resumed run's 'xyzi'" in err
    main(["train", "--out", str(run), "--resume", "--steps", "4"])
    ckpt = _ckpt(run / "last.pt")
    assert ckpt["step"] == 4 and ckpt["model_config"]["point_features"] == "xyzi"
    assert ckpt["state_dict"]["pillars.linear.weight"].shape[1] == 9


def test_resume_keeps_the_runs_point_features(train_inputs, tmp_path, capsys):
    run = tmp_path / "new"
    main(stage_args("train", train_inputs, "--out", str(run), *TINY_PP, "--steps", "2"))
    ckpt = _ckpt(run / "last.pt")
    assert ckpt["model_config"]["point_features"] == "xyzit" and ckpt["model_config"]["nsweeps"] == 1
    assert ckpt["state_dict"]["pillars.linear.weight"].shape[1] == 10
    # the given options are checked against the run's model, not the default laptnet's (no --model needed)
    err = refused(["train", "--out", str(run), "--resume", "--steps", "4", "--point-features", "xyzi"], capsys)
    assert "--point-features: 'xyzi' differs from the resumed run's 'xyzit'" in err
    err = refused(["train", "--out", str(run), "--resume", "--steps", "4", "--nsweeps", "2"], capsys)
    assert "--nsweeps: 2 differs from the resumed run's 1" in err
    main(["train", "--out", str(run), "--resume", "--steps", "3", "--point-features", "xyzit"])  # the same: fine
    main(["train", "--out", str(run), "--resume", "--steps", "4"])
    ckpt = _ckpt(run / "last.pt")
    assert ckpt["step"] == 4 and ckpt["model_config"]["point_features"] == "xyzit"
