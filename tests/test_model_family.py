"""The authors' model family: LiDAR points in the batch (against an independent float64 transform of
the raw tables), LAPT-PP's fusion, the LiDAR-only model, and LSS's own frustum pixels."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from laptnet_cli.batches.augment import Augment
from laptnet_cli.batches.reader import SampleReader
from laptnet_cli.cli import main
from laptnet_cli.conventions import GridConfig
from laptnet_cli.model import LAPTNet, ModelConfig, build_model, frustum_lift_indices, frustum_pixels
from stage_args import stage_args

VERSION = "v1.0-synth"
TINY = ["--encoder", "resnet18", "--encoder-width", "8", "--channels", "16", "--decoder-width", "8"]
ZBOUND = (-10.0, 10.0)


# --- an independent transform of the raw tables -----------------------------------------------------
def _rotation(q) -> np.ndarray:
    """The rotation matrix of a unit quaternion (w, x, y, z), written out."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _tables(root):
    folder = root / VERSION
    load = lambda name: {r["token"]: r for r in json.loads((folder / f"{name}.json").read_text())}  # noqa: E731
    return load("sample_data"), load("ego_pose"), load("calibrated_sensor"), load("sensor")


def _reference_points(root, token: str, nsweeps: int, aug=None) -> np.ndarray:
    """(P, 4) float64: the sample's LIDAR_TOP sweeps in the grid frame from the JSON tables and the
    .pcd.bin files alone (heading of the key-frame ego pose; each sweep by its own pose and calibration)."""
    sample_data, ego_pose, calib, sensor = _tables(root)
    lidar = [sd for sd in sample_data.values() if sd["sample_token"] == token and sd["is_key_frame"]
             and sensor[calib[sd["calibrated_sensor_token"]]["sensor_token"]]["channel"] == "LIDAR_TOP"]
    assert len(lidar) == 1
    key_pose = ego_pose[lidar[0]["ego_pose_token"]]
    w, x, y, z = key_pose["rotation"]
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    grid_rot = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    grid_origin = np.array(key_pose["translation"], dtype=np.float64)
    parts, sd = [], lidar[0]
    for _ in range(nsweeps):
        raw = np.fromfile(root / sd["filename"], dtype="<f4").reshape(-1, 5).astype(np.float64)
        cs, pose = calib[sd["calibrated_sensor_token"]], ego_pose[sd["ego_pose_token"]]
        ego = raw[:, :3] @ _rotation(cs["rotation"]).T + np.array(cs["translation"])
        world = ego @ _rotation(pose["rotation"]).T + np.array(pose["translation"])
        grid = (world - grid_origin) @ grid_rot  # R_grid^T (p - t_grid)
        if aug is not None:
            grid = grid @ aug[:3, :3].T + aug[:3, 3]
        parts.append(np.concatenate([grid, raw[:, 3:4]], axis=1))
        if not sd["prev"]:
            break
        sd = sample_data[sd["prev"]]
    pts = np.concatenate(parts)
    g = GridConfig((-32.0, 32.0, 1.0), (-32.0, 32.0, 1.0))
    i, j = np.floor((pts[:, 0] + 32) / 1.0), np.floor((pts[:, 1] + 32) / 1.0)
    keep = (i >= 0) & (i < g.H) & (j >= 0) & (j < g.W) & (pts[:, 2] >= ZBOUND[0]) & (pts[:, 2] < ZBOUND[1])
    return pts[keep]


def _aug_by_hand(seed_words, augment: Augment) -> tuple[np.ndarray, bool]:
    """The draws of spec §6's augmentation, in the reader's order: image flip, angle, y flip."""
    rng = np.random.default_rng(seed_words)
    rng.random()  # the image flip (no effect on points)
    angle = math.radians(rng.uniform(-augment.bev_rotation, augment.bev_rotation)) if augment.bev_rotation else 0.0
    flip = rng.random() < augment.bev_flip
    a = np.eye(4)
    a[:2, :2] = [[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]]
    return a @ np.diag([1.0, -1.0 if flip else 1.0, 1.0, 1.0]), flip


def _point_reader(train_inputs, nsweeps=1, reads=("points",)):
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.runtime import load_dataset

    gt, depth = GroundTruth.open(train_inputs["gt"]), DepthMaps.open(train_inputs["depth"])
    dataset = load_dataset(train_inputs["root"], VERSION, None, False)
    reader = SampleReader(dataset, gt.out, depth.out, ["vehicle"], (16,), depth.preprocessing, gt.grid, reads=reads,
                          lidar={"nsweeps": nsweeps, "min_distance": 0.0}, zbound=ZBOUND)
    return reader, gt


@pytest.mark.parametrize("nsweeps", [1, 2])
def test_batch_points_equal_an_independent_transform_of_the_tables(train_inputs, nsweeps):
    reader, gt = _point_reader(train_inputs, nsweeps)
    for token in gt.tokens[:3]:
        got = reader.read(token)
        assert set(got) == {"points", "target"}  # the LiDAR-only model reads no image, geometry or depth
        want = _reference_points(train_inputs["root"], token, nsweeps)
        assert got["points"].dtype == np.float32 and got["points"].shape == want.shape and len(want) > 1000
        np.testing.assert_allclose(got["points"], want, atol=2e-5, rtol=0)


def test_augmented_points_are_the_transformed_points_and_stay_on_their_gt_cells(train_inputs):
    reader, gt = _point_reader(train_inputs)
    augment = Augment(image_flip=0.5, bev_rotation=22.5, bev_flip=0.5)
    flips, moved_on_vehicle, stayed = set(), 0, 0
    for k, token in enumerate(gt.tokens[:6]):
        seed_words = [7, 0, k]
        got = reader.read(token, np.random.default_rng(seed_words), augment)
        aug, flip = _aug_by_hand(seed_words, augment)
        flips.add(flip)
        want = _reference_points(train_inputs["root"], token, 1, aug)
        np.testing.assert_allclose(got["points"], want, atol=2e-5, rtol=0)
        # The same physical point, before and after: its class in the plain GT and in the augmented one.
        plain = reader.read(token)
        assert len(plain["points"]) >= len(got["points"]) * 0.8
        before = _reference_points(train_inputs["root"], token, 1)
        after = before[:, :3] @ aug[:3, :3].T + aug[:3, 3]
        ib, jb = np.floor(before[:, 0] + 32).astype(int), np.floor(before[:, 1] + 32).astype(int)
        ia, ja = np.floor(after[:, 0] + 32).astype(int), np.floor(after[:, 1] + 32).astype(int)
        inside = (ia >= 0) & (ia < 64) & (ja >= 0) & (ja < 64)
        # The warped GT's cell under a point takes the source cell holding inv(A) of its centre: for
        # every point that is its own cell or a neighbour (nearest-cell resampling moves by < 1 cell).
        centres = np.stack([ia + 0.5 - 32, ja + 0.5 - 32, np.zeros_like(ia, dtype=float)], 1)[inside]
        inv = np.linalg.inv(aug)
        source = np.floor(centres @ inv[:3, :3].T + inv[:3, 3] + 32).astype(int)[:, :2]
        assert np.abs(source - np.stack([ib, jb], 1)[inside]).max() <= 1
        on_vehicle = (plain["target"][0][ib, jb] > 0.5) & inside
        moved_on_vehicle += int(on_vehicle.sum())
        stayed += int((got["target"][0][ia[on_vehicle], ja[on_vehicle]] > 0.5).sum())
    assert flips == {True, False}  # both branches of the flip were drawn
    # LiDAR hits lie on the vehicles' sides, on the edges of their 1 m cells, where resampling a rotated
    # grid moves labels: 79 % stay here; points moved by the inverse augmentation instead: 42 %.
    assert moved_on_vehicle > 100 and stayed / moved_on_vehicle > 0.7, (stayed, moved_on_vehicle)


def test_y_flip_alone_keeps_every_point_on_its_gt_cell(train_inputs):
    reader, gt = _point_reader(train_inputs)
    augment = Augment(image_flip=0.0, bev_rotation=0.0, bev_flip=1.0)
    token = gt.tokens[0]
    plain, flipped = reader.read(token), reader.read(token, np.random.default_rng(0), augment)
    np.testing.assert_array_equal(flipped["points"][:, 1], -plain["points"][:, 1])
    i = np.floor(plain["points"][:, 0].astype(np.float64) + 32).astype(int)
    j = np.floor(plain["points"][:, 1].astype(np.float64) + 32).astype(int)
    jf = np.floor(flipped["points"][:, 1].astype(np.float64) + 32).astype(int)
    off_edge = plain["points"][:, 1] != np.floor(plain["points"][:, 1])  # a point on an edge moves a cell over
    np.testing.assert_array_equal(plain["target"][0][i, j][off_edge], flipped["target"][0][i, jf][off_edge])


# --- models -------------------------------------------------------------------------------------------
def _cfg(model, **kw):
    return ModelConfig(model=model, encoder="resnet18", channels=8, encoder_base_width=8, decoder_width=8,
                       n_classes=2, xbound=(-8.0, 8.0, 1.0), ybound=(-8.0, 8.0, 1.0), **kw)


def _inputs(batch=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.randn(batch, 6, 3, 32, 64, generator=g)
    depth = {16: torch.rand(batch, 6, 2, 4, generator=g) * 10}
    k = torch.tensor([[20.0, 0, 32], [0, 20.0, 16], [0, 0, 1]])
    inv = torch.linalg.inv(k).expand(batch, 6, 3, 3).clone()
    g2c = torch.zeros(batch, 6, 4, 4)
    g2c[..., :3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # camera looking along x
    g2c[..., 3, 3] = 1
    points = torch.cat([torch.rand(300, 3, generator=g) * 16 - 8, torch.rand(300, 1, generator=g)], 1)
    batch_of = torch.randint(0, batch, (300,), generator=g)
    lag = 0.05 * torch.randint(0, 3, (300, 1), generator=g)  # (P, 5): xyzit, a new config's default
    return images, depth, inv, g2c, torch.cat([points, lag], 1), batch_of


@pytest.mark.parametrize("fusion", ["add", "concat"])
def test_lapt_pp_with_a_silent_pillar_branch_is_laptnet(fusion):
    """Pillar features of 0 (PFN weights and BatchNorm shift 0) must leave LAPTNet's prediction: add
    adds nothing, concat's extra decoder inputs see only zeros."""
    torch.manual_seed(0)
    pp = build_model(_cfg("laptnet-pp", fusion=fusion)).eval()
    plain = build_model(_cfg("laptnet")).eval()
    state = {k[len("camera."):]: v for k, v in pp.state_dict().items() if k.startswith("camera.")}
    decoder = {k: v for k, v in pp.state_dict().items() if k.startswith("decoder.")}
    if fusion == "concat":
        assert decoder["decoder.conv1.weight"].shape[1] == 16  # 2C inputs
        decoder["decoder.conv1.weight"] = decoder["decoder.conv1.weight"][:, :8]
    plain.load_state_dict({**state, **decoder})
    with torch.no_grad():
        pp.pillars.linear.weight.zero_()
        pp.pillars.norm.bias.zero_()
        images, depth, inv, g2c, points, batch = _inputs()
        want = plain(images, depth, inv, g2c)
        got = pp(images, depth, inv, g2c, points=points, points_batch=batch)
        moved = pp.pillars.norm.bias.fill_(1.0) is not None and pp(images, depth, inv, g2c, points=points,
                                                                   points_batch=batch)
    torch.testing.assert_close(got, want)
    assert not torch.allclose(moved, want)  # a live pillar branch does change the prediction


def test_pointpillars_reads_points_alone_and_gives_the_grid():
    torch.manual_seed(0)
    model = build_model(_cfg("pointpillars"))
    assert model.reads == ("points",) and not any(n.startswith("encoder") for n, _ in model.named_parameters())
    _, _, _, _, points, batch = _inputs(batch=3)
    logits = model(points, batch, 3)
    assert logits.shape == (3, 2, 16, 16) and logits.dtype == torch.float32
    logits.sum().backward()
    assert model.pillars.linear.weight.grad.abs().sum() > 0


def test_model_settings_belong_to_their_model():
    from laptnet_cli.model import ModelError

    assert _cfg("lss").frustum == "lss" and _cfg("laptnet-pp").fusion == "add"
    assert _cfg("pointpillars").lidar == {"nsweeps": 1, "min_distance": 0.0, "max_points": 32,
                                          "point_features": "xyzit"}
    assert _cfg("laptnet").lidar is None and _cfg("laptnet").frustum is None
    for model, key in (("laptnet", "fusion"), ("laptnet", "frustum"), ("lss", "nsweeps"), ("pointpillars", "fusion")):
        with pytest.raises(ModelError, match=key):
            _cfg(model, **{key: {"fusion": "add", "frustum": "lss"}.get(key, 2)})
    # a checkpoint written before --frustum existed: its LSS sampled the cell centres
    legacy = {k: v for k, v in _cfg("lss").to_dict().items() if k not in ("frustum", "fusion", "nsweeps",
                                                                           "min_distance", "max_points")}
    assert ModelConfig.from_dict(legacy).frustum == "centres"
    assert ModelConfig.from_dict(_cfg("lss").to_dict()).frustum == "lss"


# --- LSS's frustum ------------------------------------------------------------------------------------
def test_lss_frustum_pixels_are_linspace_exactly():
    for h, w in ((8, 22), (4, 11), (1, 3)):
        u, v = frustum_pixels(16, h, w, "lss")
        assert torch.equal(u, torch.linspace(0, 16 * w - 1, w)) and torch.equal(v, torch.linspace(0, 16 * h - 1, h))
        uc, vc = frustum_pixels(16, h, w, "centres")
        assert torch.equal(uc, torch.arange(w) * 16.0 + 8) and torch.equal(vc, torch.arange(h) * 16.0 + 8)


def test_lss_frustum_is_lss_own_formula_and_differs_from_the_centres_where_it_should():
    """LSS's create_frustum + get_geometry, written out: points (u d, v d, d) at its pixels, inv(K), then
    the camera -> grid transform; ours at frustum='lss' must give the same points, at 'centres' points
    whose pixels are off by exactly (16c + 8) - 17.5c... i.e. the two pixel grids' difference."""
    h, w, factor = 4, 11, 16
    _, _, _, g2c, _, _ = _inputs(batch=1)
    inv = torch.linalg.inv(torch.tensor([[100.0, 0, 88], [0, 100.0, 32], [0, 0, 1]])).expand(1, 6, 3, 3)
    bins = (4.0, 45.0, 1.0)
    ds = torch.arange(*bins, dtype=torch.float64)  # (D,)
    xs = torch.linspace(0, w * factor - 1, w, dtype=torch.float64).view(1, 1, w).expand(len(ds), h, w)
    ys = torch.linspace(0, h * factor - 1, h, dtype=torch.float64).view(1, h, 1).expand(len(ds), h, w)
    dd = ds.view(-1, 1, 1).expand(len(ds), h, w)
    frustum = torch.stack([xs * dd, ys * dd, dd], -1)  # (D, h, w, 3): LSS's (u d, v d, d)
    cam = frustum @ inv[0, 0].double().T  # (D, h, w, 3)
    m = g2c[0, 0].double()
    want = cam @ m[:3, :3].T + m[:3, 3]  # (D, h, w, 3) in the grid frame
    big = ((-200.0, 200.0, 1.0), (-200.0, 200.0, 1.0), (-200.0, 200.0))  # everything inside
    lift = frustum_lift_indices(inv[:, :1].double(), g2c[:, :1].double(), factor, (h, w), *big, depth_bins=bins,
                                frustum="lss")
    assert len(lift.points) == len(ds) * h * w
    torch.testing.assert_close(lift.points, want.reshape(-1, 3), rtol=0, atol=1e-9)
    centres = frustum_lift_indices(inv[:, :1].double(), g2c[:, :1].double(), factor, (h, w), *big, depth_bins=bins,
                                   frustum="centres").points.reshape(len(ds), h, w, 3)
    # back to pixels: the rays through the centres vs LSS's pixels differ by (16c + 8 - 17.5c, 16r + 8 - 21r)
    k = torch.linalg.inv(inv[0, 0].double())
    def pixels(p):
        c = (p - m[:3, 3]) @ m[:3, :3]  # grid -> camera (m is a rotation)
        uvw = c @ k.T
        return uvw[..., :2] / uvw[..., 2:]
    offset = pixels(centres) - pixels(want)
    cols, rows = torch.arange(w, dtype=torch.float64), torch.arange(h, dtype=torch.float64)
    torch.testing.assert_close(offset[..., 0], (16 * cols + 8 - cols * (w * 16 - 1) / (w - 1)).expand(len(ds), h, w))
    torch.testing.assert_close(offset[..., 1], (16 * rows + 8 - rows * (h * 16 - 1) / (h - 1)).view(h, 1)
                               .expand(len(ds), h, w))
    assert (offset.abs().amax(-1) > 0.5).float().mean() > 0.9  # they differ almost everywhere


def test_lss_model_uses_its_frustum_setting():
    torch.manual_seed(0)
    a = build_model(_cfg("lss", frustum="lss")).eval()
    b = build_model(_cfg("lss", frustum="centres")).eval()
    b.load_state_dict(a.state_dict())
    images, depth, inv, g2c, _, _ = _inputs(batch=1)
    with torch.no_grad():
        assert not torch.allclose(a(images, None, inv, g2c), b(images, None, inv, g2c))
    assert isinstance(build_model(_cfg("laptnet")), LAPTNet)


# --- through the commands -----------------------------------------------------------------------------
def _metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if "iou" in line]


def test_a_lidar_only_model_overfits_a_few_samples(train_inputs, tmp_path):
    import time

    run = tmp_path / "pp"
    start = time.perf_counter()
    main(stage_args("train", train_inputs, "--out", str(run), "--model", "pointpillars", "--channels", "16",
                    "--decoder-width", "8", "--classes", "vehicle", "--split", "val", "--val-split", "val",
                    "--steps", "200", "--val-every", "200", "--batch-size", "4", "--lr", "3e-3", "--no-augment",
                    "--workers", "0", "--precision", "fp32", "--pos-weight", "1", "--log-every", "0"))
    took = time.perf_counter() - start
    last = _metrics(run)[-1]
    assert last["step"] == 200 and last["iou"]["vehicle"] > 0.9, last
    ckpt = torch.load(run / "last.pt", map_location="cpu", weights_only=True)
    assert ckpt["model"] == "pointpillars" and ckpt["model_config"]["max_points"] == 32
    print(f"pointpillars overfit: {took:.1f} s")


@pytest.mark.parametrize("model,extra", [("laptnet-pp", ["--fusion", "concat", "--nsweeps", "2"]),
                                         ("pointpillars", ["--max-points", "8"])])
def test_point_models_resume_exactly_and_evaluate(train_inputs, tmp_path, model, extra):
    common = [*TINY, "--model", model, *extra, "--val-every", "2", "--batch-size", "2", "--precision", "fp32",
              "--seed", "3", "--workers", "0"]
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    main(stage_args("train", train_inputs, "--out", str(whole), *common, "--steps", "4"))
    main(stage_args("train", train_inputs, "--out", str(parts), *common, "--steps", "2"))
    main(stage_args("train", train_inputs, "--out", str(parts), "--resume", "--steps", "4"))
    a = torch.load(whole / "last.pt", map_location="cpu", weights_only=True)
    b = torch.load(parts / "last.pt", map_location="cpu", weights_only=True)
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    report = tmp_path / "report.json"
    main(stage_args("eval", train_inputs, "--checkpoint", str(whole / "last.pt"), "--split", "val", "--report",
                    str(report), "--workers", "0"))
    rows = json.loads(report.read_text())["rows"]
    assert rows[0]["model"] == model
    assert rows[0]["classes"]["vehicle"]["iou"] == pytest.approx(_metrics(whole)[-1]["iou"]["vehicle"])


@pytest.mark.parametrize("extra,needle", [
    (["--model", "laptnet", "--fusion", "add"], "--fusion: a setting of --model laptnet-pp"),
    (["--model", "laptnet-pp", "--frustum", "lss"], "--frustum: a setting of --model lss"),
    (["--model", "lss", "--nsweeps", "2"], "--nsweeps: a setting of --model laptnet-pp or pointpillars"),
    (["--model", "laptnet-pp", "--fusion", "mul"], "--fusion: 'mul' is not one of add, concat"),
    (["--model", "pointpillars", "--max-points", "0"], "--max-points: must be a whole number >= 1"),
])
def test_model_options_are_one_line_errors(train_inputs, tmp_path, capsys, extra, needle):
    with pytest.raises(SystemExit) as exc:
        main(stage_args("train", train_inputs, "--out", str(tmp_path / "r"), *extra))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err and not (tmp_path / "r").exists()


def _no_depth_args(command, inputs, *extra):
    return [command, "--dataroot", str(inputs["root"]), "--version", VERSION, "--gt", str(inputs["gt"]), *extra]


def test_camera_only_and_lidar_only_models_need_no_depth_folder(train_inputs, tmp_path, capsys):
    """Issue 23 item 10: LSS trains from images and GT alone, preprocessed as precompute-depth would
    (the session's depth folder was made with --final-dim 64 176); pointpillars reads no image."""
    from laptnet_cli.depth.format import DepthMaps

    lss, pp = tmp_path / "lss", tmp_path / "pp"
    main(_no_depth_args("train", train_inputs, "--out", str(lss), "--model", "lss", *TINY, "--final-dim", "64", "176",
                        "--steps", "2", "--val-every", "2", "--workers", "0"))
    main(_no_depth_args("train", train_inputs, "--out", str(pp), "--model", "pointpillars", "--channels", "8",
                        "--decoder-width", "8", "--steps", "2", "--val-every", "2", "--workers", "0"))
    ckpt = torch.load(lss / "last.pt", map_location="cpu", weights_only=True)
    assert ckpt["preprocessing"] == DepthMaps.open(train_inputs["depth"]).preprocessing.to_dict()
    assert json.loads((lss / "config.json").read_text())["depth"] is None
    report = tmp_path / "r.json"
    main(_no_depth_args("eval", train_inputs, "--checkpoint", str(lss), "--checkpoint", str(pp), "--report",
                        str(report), "--workers", "0"))
    assert [r["model"] for r in json.loads(report.read_text())["rows"]] == ["lss", "pointpillars"]
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(_no_depth_args("train", train_inputs, "--out", str(tmp_path / "l"), "--model", "laptnet"))
    assert exc.value.code == 2 and "--depth: --model laptnet lifts the image features" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a depth folder of another image size is refused, naming both
        main(stage_args("train", train_inputs, "--out", str(tmp_path / "l2"), "--model", "lss", "--final-dim", "128",
                        "352"))
    assert "--final-dim: [128, 352] but" in capsys.readouterr().err


def test_model_defaults_live_in_model_config_alone():
    """The constructors take ModelConfig's fields by name and default none of them: a default written twice
    (once in a constructor, once in the config) could drift, and a model built by hand would then differ from
    the one a checkpoint's config builds."""
    import dataclasses
    import inspect

    from laptnet_cli.model import LSS, LAPTNet, ModelConfig
    from laptnet_cli.model.laptnet_pp import LAPTNetPP, PointPillarsNet

    names = {f.name for f in dataclasses.fields(ModelConfig)}
    for cls in (LAPTNet, LSS, LAPTNetPP, PointPillarsNet):
        params = [p for p in inspect.signature(cls.__init__).parameters.values() if p.name != "self"]
        taken = [p for p in params if p.name in names]
        assert taken and all(p.default is inspect.Parameter.empty for p in taken), cls.__name__
        assert all(p.name in names or p.name == "camera" for p in params), cls.__name__  # nothing the config lacks
