"""LSS's trunk numerics, its frames and ``laptnet import-checkpoint lss`` against independent oracles.

Oracles: efficientnet-pytorch 0.7.1 (the package LSS builds its trunk with; a test extra that must
be present in CI), a written-out reference of LSS's forward (frustum, get_geometry, voxel pooling
by a slow loop, BevEncode), and the raw calibration records of the dataset's JSON tables.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from laptnet_cli.cli import main
from oracles import require

EfficientNet = require("efficientnet_pytorch").EfficientNet  # CI: a missing oracle is a failure, never a skip

HEAD = ("_conv_head.", "_bn1.", "_fc.")


def _randomise_bn(module: nn.Module, seed: int) -> None:
    """BatchNorm statistics and affine weights away from the identity, so that eps and every BN count."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.2, generator=g)
                m.running_var.uniform_(0.002, 2.0, generator=g)  # small variances: eps 1e-3 vs 1e-5 shows
                m.weight.uniform_(0.5, 1.5, generator=g)
                m.bias.normal_(0, 0.1, generator=g)


def _reference_trunk(seed: int = 0):
    torch.manual_seed(seed)
    ref = EfficientNet.from_name("efficientnet-b0")
    _randomise_bn(ref, seed)
    return ref


def _lss_trunk_from(ref):
    from laptnet_cli.model.lss_trunk import EfficientNetB0LSSTrunk

    ours = EfficientNetB0LSSTrunk()
    ours.load_state_dict({k: v for k, v in ref.state_dict().items() if not k.startswith(HEAD)}, strict=True)
    return ours


# --- the trunk --------------------------------------------------------------------------------------
@pytest.mark.parametrize("size", [(128, 352), (97, 141)])
def test_the_lss_trunk_equals_efficientnet_pytorch_stage_by_stage(size):
    """Same weights, eval mode: endpoints reduction_1..5 equal at LSS's 128 x 352 and at an odd size
    (where the static 224-pixel padding differs from TF 'same' of the real size)."""
    ref = _reference_trunk().eval()
    ours = _lss_trunk_from(ref).eval()
    x = torch.randn(2, 3, *size, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        want = ref.extract_endpoints(x)
        got = ours(x)
    for k, factor in enumerate((2, 4, 8, 16, 32), start=1):
        a, b = want[f"reduction_{k}"], got[factor]
        assert a.shape == b.shape, (k, a.shape, b.shape)
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5 * float(a.abs().max())), (k, float((a - b).abs().max()))


def test_the_lss_trunk_drops_connections_as_efficientnet_pytorch_in_training():
    """Training mode (batch statistics, drop-connect masks from the global generator): the same seed
    gives the same endpoints, so drop-connect's rates, blocks and mask rule are efficientnet-pytorch's."""
    ref = _reference_trunk().train()
    ours = _lss_trunk_from(ref).train()
    x = torch.randn(4, 3, 64, 96, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        torch.manual_seed(7)
        want = ref.extract_endpoints(x)["reduction_5"]
        torch.manual_seed(7)
        got = ours(x)[32]
        assert torch.allclose(want, got, rtol=1e-4, atol=1e-5 * float(want.abs().max()))
        torch.manual_seed(8)  # another draw drops other samples: the comparison above is not vacuous
        assert not torch.allclose(want, ours(x)[32], atol=1e-3)


def test_the_static_padding_is_that_of_a_224_pixel_input():
    """Hand-worked TF 'same' padding at the 224 reference: stride-2 3x3 at an even size pads 0 before
    and 1 after, stride-2 5x5 1 and 2, stride-1 3x3 and 5x5 symmetric; BN eps 1e-3, momentum 0.01."""
    from laptnet_cli.model.lss_trunk import EfficientNetB0LSSTrunk

    t = EfficientNetB0LSSTrunk()
    assert t._conv_stem.pad == (0, 1, 0, 1)
    strided = {i: b._depthwise_conv for i, b in enumerate(t._blocks) if b._depthwise_conv.stride == (2, 2)}
    assert sorted(strided) == [1, 3, 5, 11]
    assert [strided[i].pad for i in (1, 3, 5, 11)] == [(0, 1, 0, 1), (1, 2, 1, 2), (0, 1, 0, 1), (1, 2, 1, 2)]
    assert t._blocks[0]._depthwise_conv.pad == (1, 1, 1, 1) and t._blocks[4]._depthwise_conv.pad == (2, 2, 2, 2)
    bns = [m for m in t.modules() if isinstance(m, nn.BatchNorm2d)]
    assert bns and all(m.eps == 1e-3 and m.momentum == 0.01 for m in bns)


def test_the_trunk_style_is_an_encoder_option_of_the_model_config():
    from laptnet_cli.model import ModelConfig, ModelError, build_model

    model = build_model(ModelConfig(model="lss", trunk_style="lss", frames="lss", n_classes=1))
    names = set(model.state_dict())
    assert "encoder.trunk._blocks.15._project_conv.weight" in names and "encoder.trunk._conv_stem.weight" in names
    assert not any(k.startswith(("encoder.trunk._conv_head", "encoder.trunk._fc")) for k in names)
    laptnet = build_model(ModelConfig(model="laptnet", trunk_style="lss", factors=(16, 8), n_classes=1))
    assert "encoder.trunk._bn0.weight" in laptnet.state_dict()
    with pytest.raises(ModelError, match="trunk_style"):
        ModelConfig(model="lss", encoder="resnet18", trunk_style="lss")
    with pytest.raises(ModelError, match="frames"):
        ModelConfig(model="laptnet", frames="lss")


# --- frames -------------------------------------------------------------------------------------------
def _quaternion_matrix(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def test_lss_frames_are_the_calibrated_sensor_alone(synth_root):
    """frames='lss': each camera's calibrated_sensor record as a 4x4 (from the JSON tables by hand);
    the default frames differ from it by the ego motion and the pose's pitch and roll."""
    from laptnet_cli.conventions import CAMERA_CHANNELS
    from laptnet_cli.frames import grid_from_cam
    from laptnet_cli.nuscenes import NuScenesDataset

    version = synth_root / "v1.0-synth"
    tables = {name: json.loads((version / f"{name}.json").read_text())
              for name in ("sample", "sample_data", "calibrated_sensor", "sensor")}
    sample = tables["sample"][0]
    sensors = {s["token"]: s["channel"] for s in tables["sensor"]}
    calib = {c["token"]: c for c in tables["calibrated_sensor"]}
    by_channel = {}
    for sd in tables["sample_data"]:
        if sd["sample_token"] == sample["token"] and sd["is_key_frame"]:
            c = calib[sd["calibrated_sensor_token"]]
            by_channel[sensors[c["sensor_token"]]] = c
    want = np.stack([np.block([[_quaternion_matrix(by_channel[ch]["rotation"]),
                                np.array(by_channel[ch]["translation"])[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
                     for ch in CAMERA_CHANNELS])
    ds = NuScenesDataset(synth_root, "v1.0-synth")
    got = grid_from_cam(ds, sample["token"], frames="lss")
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert np.abs(grid_from_cam(ds, sample["token"]) - got).max() > 1e-4


# --- an LSS state dict and LSS's forward, written out ---------------------------------------------------
TINY = dict(xbound=(-8.0, 8.0, 1.0), ybound=(-8.0, 8.0, 1.0), zbound=(-10.0, 10.0, 20.0), dbound=(4.0, 12.0, 2.0),
            final_dim=(64, 192), C=6, head=32, width=8, n_classes=1)


def _lss_modules(seed: int = 0):
    """LSS's LiftSplatShoot parts at the tiny size: efficientnet-pytorch's trunk, Up and depthnet as
    LSS defines them, the project's BEV decoder; random BN statistics throughout."""
    from laptnet_cli.model.decoder import BevDecoder

    torch.manual_seed(seed)
    D = len(np.arange(*TINY["dbound"]))
    parts = nn.ModuleDict({
        "trunk": EfficientNet.from_name("efficientnet-b0"),
        "up1": nn.Sequential(nn.Conv2d(320 + 112, TINY["head"], 3, padding=1, bias=False), nn.BatchNorm2d(TINY["head"]),
                             nn.ReLU(inplace=True), nn.Conv2d(TINY["head"], TINY["head"], 3, padding=1, bias=False),
                             nn.BatchNorm2d(TINY["head"]), nn.ReLU(inplace=True)),
        "depthnet": nn.Conv2d(TINY["head"], D + TINY["C"], 1),
        "bev": BevDecoder(TINY["C"], TINY["n_classes"], TINY["width"]),
    })
    _randomise_bn(parts, seed)
    with torch.no_grad():
        for m in parts["bev"].modules():  # the decoder starts with zeroed residual BNs: give them weights
            if isinstance(m, nn.Conv2d):
                m.weight.normal_(0, math.sqrt(2 / m.weight[0].numel()))
    return parts.eval(), D


def _lss_geometry(D, xybound=None, dbound=None):
    """gen_dx_bx and create_frustum as LSS computes them (``xybound``, ``dbound``: other bounds)."""
    rows = (xybound or TINY["xbound"], xybound or TINY["ybound"], TINY["zbound"])
    dx = torch.tensor([r[2] for r in rows])
    bx = torch.tensor([r[0] + r[2] / 2.0 for r in rows])
    nx = torch.LongTensor([int((r[1] - r[0]) / r[2]) for r in rows])
    fH, fW = TINY["final_dim"]
    h, w = fH // 16, fW // 16
    ds = torch.arange(*(dbound or TINY["dbound"]), dtype=torch.float).view(-1, 1, 1).expand(-1, h, w)
    xs = torch.linspace(0, fW - 1, w, dtype=torch.float).view(1, 1, w).expand(D, h, w)
    ys = torch.linspace(0, fH - 1, h, dtype=torch.float).view(1, h, 1).expand(D, h, w)
    return dx, bx, nx, torch.stack((xs, ys, ds), -1)


def lss_state_dict(parts, D, xybound=None, dbound=None) -> dict:
    """What LSS's train.py saves: model.state_dict() of LiftSplatShoot, by LSS's names."""
    dx, bx, nx, frustum = _lss_geometry(D, xybound, dbound)
    state = {"dx": dx, "bx": bx, "nx": nx, "frustum": frustum}
    state.update({f"camencode.trunk.{k}": v for k, v in parts["trunk"].state_dict().items()})
    state.update({f"camencode.up1.conv.{k}": v for k, v in parts["up1"].state_dict().items()})
    state.update({f"camencode.depthnet.{k}": v for k, v in parts["depthnet"].state_dict().items()})
    for k, v in parts["bev"].state_dict().items():
        if k.startswith("up2."):  # LSS's up2 begins with nn.Upsample (index 0, no weights)
            index, rest = k[4:].split(".", 1)
            k = f"up2.{int(index) + 1}.{rest}"
        state[f"bevencode.{k}"] = v
    return state


def lss_forward(parts, D, imgs, rots, trans, intrins):
    """LiftSplatShoot.forward, written out, post_rots = I and post_trans = 0: get_eff_depth (through
    efficientnet-pytorch's endpoints), depthnet and the outer product, get_geometry, voxel_pooling
    as a slow loop over every point, BevEncode."""
    C = TINY["C"]
    dx, bx, nx, frustum = _lss_geometry(D)
    B, N = imgs.shape[:2]
    ends = parts["trunk"].extract_endpoints(imgs.flatten(0, 1))
    up = F.interpolate(ends["reduction_5"], scale_factor=2, mode="bilinear", align_corners=True)
    x = parts["depthnet"](parts["up1"](torch.cat([ends["reduction_4"], up], 1)))
    h, w = x.shape[-2:]
    feats = x[:, :D].softmax(1).unsqueeze(1) * x[:, D:D + C].unsqueeze(2)  # (BN, C, D, h, w)
    feats = feats.view(B, N, C, D, h, w).permute(0, 1, 3, 4, 5, 2)  # (B, N, D, h, w, C)
    pts = torch.cat((frustum[..., :2] * frustum[..., 2:3], frustum[..., 2:3]), -1)  # (D, h, w, 3)
    combine = rots.matmul(torch.inverse(intrins))  # (B, N, 3, 3)
    geom = combine.view(B, N, 1, 1, 1, 3, 3).matmul(pts.unsqueeze(-1)).squeeze(-1) + trans.view(B, N, 1, 1, 1, 3)
    final = torch.zeros(B, C, int(nx[2]), int(nx[0]), int(nx[1]))
    cell = ((geom - (bx - dx / 2.0)) / dx).long()  # LSS's index: truncation toward zero
    band = 0
    for b in range(B):
        for n in range(N):
            for d in range(D):
                for i in range(h):
                    for j in range(w):
                        gx, gy, gz = (int(v) for v in cell[b, n, d, i, j])
                        if 0 <= gx < nx[0] and 0 <= gy < nx[1] and 0 <= gz < nx[2]:
                            final[b, :, gz, gx, gy] += feats[b, n, d, i, j]
                            p = (geom[b, n, d, i, j] - (bx - dx / 2.0)) / dx
                            band += bool((p < 0).any())
    bev = torch.cat(final.unbind(dim=2), 1)  # (B, C*nz, X, Y)
    dec = parts["bev"]
    y = F.relu(dec.bn1(dec.conv1(bev)))
    y1 = dec.layer1(y)
    y = dec.layer3(dec.layer2(y1))
    y = F.interpolate(y, scale_factor=4, mode="bilinear", align_corners=True)
    y = dec.up1.conv(torch.cat([y1, y], 1))
    y = F.interpolate(y, scale_factor=2, mode="bilinear", align_corners=True)
    return dec.up2(y), band


def _cameras(B=2):
    """Two cameras (front, back-left) on a 1.6 m mast, each sample yawed a little."""
    cam_to_ego = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    rots, trans = [], []
    for b in range(B):
        row_r, row_t = [], []
        for yaw in (0.1 * b, 2.4 + 0.1 * b):
            c, s = math.cos(yaw), math.sin(yaw)
            row_r.append(torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ cam_to_ego)
            row_t.append(torch.tensor([1.0 - 0.5 * b, 0.2, 1.6]))
        rots.append(torch.stack(row_r))
        trans.append(torch.stack(row_t))
    intrins = torch.tensor([[60.0, 0.0, 96.0], [0.0, 60.0, 32.0], [0.0, 0.0, 1.0]]).expand(B, 2, 3, 3)
    return torch.stack(rots), torch.stack(trans), intrins.contiguous()


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    parts, D = _lss_modules()
    folder = tmp_path_factory.mktemp("lss_import")
    torch.save(lss_state_dict(parts, D), folder / "model.pt")
    main(["import-checkpoint", "lss", str(folder / "model.pt"), "--out", str(folder / "lss.pt"), "--raster-rule",
          "exact", "--image-size", "400x225"])
    return parts, D, folder


def test_an_imported_lss_model_gives_lss_forwards_logits(imported):
    """The checkpoint's model (built by eval's own function) on the same images and cameras equals the
    written-out LSS forward, points just below the grid's edges (LSS's truncation) included."""
    from laptnet_cli.checkpoint import load_checkpoint, model_from_checkpoint

    parts, D, folder = imported
    ckpt = load_checkpoint(folder / "lss.pt")
    model = model_from_checkpoint(ckpt, torch.device("cpu"), channels_last=False)
    rots, trans, intrins = _cameras()
    imgs = torch.randn(2, 2, 3, *TINY["final_dim"], generator=torch.Generator().manual_seed(3))
    grid_from_cam = torch.eye(4).repeat(2, 2, 1, 1)
    grid_from_cam[..., :3, :3], grid_from_cam[..., :3, 3] = rots, trans
    with torch.no_grad():
        want, band = lss_forward(parts, D, imgs, rots, trans, intrins)
        got = model(imgs, None, torch.inverse(intrins), grid_from_cam)
    assert band > 0, "no point in the truncation band: the test would not see floor vs trunc"
    assert got.shape == want.shape == (2, 1, 16, 16)
    scale = float(want.abs().max())
    assert scale > 1e-3 and float((got - want).abs().max()) <= 1e-4 * scale


def test_the_checkpoint_records_the_files_geometry_and_lss_numerics(imported):
    from laptnet_cli.checkpoint import load_checkpoint

    _, D, folder = imported
    ckpt = load_checkpoint(folder / "lss.pt")
    m = ckpt["model_config"]
    assert (m["model"], m["trunk_style"], m["frustum"], m["frames"]) == ("lss", "lss", "lss", "lss")
    assert m["xbound"] == [-8.0, 8.0, 1.0] and m["ybound"] == [-8.0, 8.0, 1.0] and m["zbound"] == [-10.0, 10.0]
    assert m["depth_bins"] == [4.0, 12.0, 2.0] and D == 4
    assert (m["channels"], m["head_channels"], m["decoder_width"], m["n_classes"]) == (6, 32, 8, 1)
    assert ckpt["preprocessing"]["final_dim"] == [64, 192] and ckpt["downsample"] == [16]
    assert ckpt["classes"] == ["vehicle"] and ckpt["step"] == 0
    assert sorted({k.split(".")[2] for k in ckpt["imported"]["unused"]}) == ["_bn1", "_conv_head", "_fc"]
    assert main_exit(["verify", str(folder / "lss.pt")]) == 0


def main_exit(argv) -> int:
    try:
        main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


# --- bad files ------------------------------------------------------------------------------------------
def _run_fails(argv, capsys) -> str:
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    return err


def test_bad_files_are_one_line_errors(imported, tmp_path, capsys):
    parts, D, _ = imported
    good = lss_state_dict(parts, D)
    cases = {
        "list.pt": ([1, 2, 3], "not a Lift-Splat-Shoot state dict (a list"),
        "nodepth.pt": ({k: v for k, v in good.items() if not k.startswith("camencode.depthnet.")},
                       "missing 'camencode.depthnet.weight'"),
        "nofrustum.pt": ({k: v for k, v in good.items() if k != "frustum"}, "missing frustum"),
        "noblock.pt": ({k: v for k, v in good.items() if not k.startswith("camencode.trunk._blocks.3.")},
                       "missing camencode.trunk._blocks.3."),
        "extra.pt": ({**good, "camencode.other.weight": torch.zeros(1)}, "camencode.other.weight not in LSS's model"),
    }
    for name, (obj, words) in cases.items():
        torch.save(obj, tmp_path / name)
        err = _run_fails(["import-checkpoint", "lss", str(tmp_path / name), "--out", str(tmp_path / f"o-{name}")],
                         capsys)
        assert words in err and name in err, err
        assert not (tmp_path / f"o-{name}").exists()
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    err = _run_fails(["import-checkpoint", "lss", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "o.pt")], capsys)
    assert "junk.pt: not a readable torch state dict" in err
    torch.save({"model": nn.Linear(2, 2)}, tmp_path / "module.pt")  # a pickled module: refused, never run
    err = _run_fails(["import-checkpoint", "lss", str(tmp_path / "module.pt"), "--out", str(tmp_path / "o.pt")], capsys)
    assert "not tensors" in err
    err = _run_fails(["import-checkpoint", "lss", str(imported[2] / "model.pt"), "--out", str(tmp_path / "o.pt"),
                      "--classes", "vehicle,human"], capsys)
    assert "--classes: 2 given" in err and "predicts 1" in err
    assert not (tmp_path / "o.pt").exists()


def test_the_write_rule_holds_for_the_checkpoint(imported, tmp_path, capsys):
    _, _, folder = imported
    notes = tmp_path / "notes.pt"
    notes.write_text("mine")
    err = _run_fails(["import-checkpoint", "lss", str(folder / "model.pt"), "--out", str(notes)], capsys)
    assert "not a laptnet checkpoint" in err and notes.read_text() == "mine"
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "a.txt").write_text("mine")
    err = _run_fails(["import-checkpoint", "lss", str(folder / "model.pt"), "--out", str(tmp_path / "mine")], capsys)
    assert "new or empty" in err and os.listdir(tmp_path / "mine") == ["a.txt"]
    err = _run_fails(["import-checkpoint", "lss", str(folder / "model.pt"), "--out", str(folder / "model.pt")],
                     capsys)
    assert "an input of this command" in err
    err = _run_fails(["import-checkpoint", "lss", str(folder / "model.pt"), "--out", str(folder / "lss.pt")], capsys)
    assert "--overwrite" in err
    main(["import-checkpoint", "lss", str(folder / "model.pt"), "--out", str(folder / "lss.pt"), "--overwrite",
          "--raster-rule", "exact", "--image-size", "400x225"])


def test_eval_scores_an_imported_model_by_condition(imported, train_inputs, tmp_path):
    """The pipeline end to end: an LSS file on the session grid, imported, scored by eval per condition;
    the report's rows are those of an lss model (random weights: the IoUs say nothing)."""
    parts, D, _ = imported
    torch.save(lss_state_dict(parts, D, xybound=(-32.0, 32.0, 1.0)), tmp_path / "model.pt")
    ckpt = tmp_path / "imported" / "lss.pt"  # eval's report may not go into the checkpoint's folder
    main(["import-checkpoint", "lss", str(tmp_path / "model.pt"), "--out", str(ckpt), "--raster-rule", "exact",
          "--image-size", "400x225"])
    main(["eval", "--checkpoint", str(ckpt), "--dataroot", str(train_inputs["root"]), "--version",
          "v1.0-synth", "--gt", str(train_inputs["gt"]), "--split", "all", "--condition", "all", "--condition",
          "day", "--condition", "night", "--condition", "rain", "--workers", "0", "--report",
          str(tmp_path / "eval.json")])
    report = json.loads((tmp_path / "eval.json").read_text())
    rows = {row["condition"]: row for row in report["rows"]}
    assert set(rows) == {"all", "day", "night", "rain"}
    assert all(row["model"] == "lss" and list(row["classes"]) == ["vehicle"] for row in rows.values())
    assert rows["all"]["samples"] == 12 == rows["day"]["samples"] + rows["night"]["samples"]  # day: not night
    assert rows["rain"]["samples"] == 4
    assert rows["all"]["classes"]["vehicle"]["union"] > 0


def test_an_imported_run_folder_fine_tunes_with_train_resume(train_inputs, tmp_path):
    """--out RUN (not .pt): last.pt and best.pt at step 0 with LSS's recipe; train --resume goes on from
    the imported weights with LSS's trunk style and frames, and verify accepts what it wrote."""
    from laptnet_cli.checkpoint import load_checkpoint
    from laptnet_cli.model.decoder import BevDecoder

    torch.manual_seed(0)
    D, C = 41, 4  # LSS's own depth bins and head: what laptnet train builds
    parts = nn.ModuleDict({
        "trunk": EfficientNet.from_name("efficientnet-b0"),
        "up1": nn.Sequential(nn.Conv2d(432, 512, 3, padding=1, bias=False), nn.BatchNorm2d(512), nn.ReLU(),
                             nn.Conv2d(512, 512, 3, padding=1, bias=False), nn.BatchNorm2d(512), nn.ReLU()),
        "depthnet": nn.Conv2d(512, D + C, 1),
        "bev": BevDecoder(C, 1, 8),
    })
    torch.save(lss_state_dict(parts, D, (-32.0, 32.0, 1.0), (4.0, 45.0, 1.0)), tmp_path / "model.pt")
    run = tmp_path / "run"
    main(["import-checkpoint", "lss", str(tmp_path / "model.pt"), "--out", str(run), "--raster-rule", "exact",
          "--image-size", "400x225"])
    start = load_checkpoint(run / "last.pt")
    assert start["step"] == 0 and start["train_config"]["trunk_style"] == "lss"
    main(["train", "--resume", "--out", str(run), "--dataroot", str(train_inputs["root"]), "--version", "v1.0-synth",
          "--gt", str(train_inputs["gt"]), "--steps", "1", "--workers", "0"])
    done = load_checkpoint(run / "last.pt")
    assert done["step"] == 1
    assert (done["model_config"]["frames"], done["model_config"]["trunk_style"]) == ("lss", "lss")
    moved = [k for k, v in done["state_dict"].items()
             if v.is_floating_point() and not torch.equal(v, start["state_dict"][k])]
    assert "encoder.trunk._blocks.0._depthwise_conv.weight" in moved
    assert main_exit(["verify", str(run)]) == 0


def test_pretrained_efficientnet_pytorch_weights_load_into_the_lss_trunk_style():
    """--pretrained with efficientnet-pytorch's own state dict (its released ImageNet file's names): every
    trunk weight loads, the classifier head (_conv_head, _bn1, _fc) is the part left out."""
    from laptnet_cli.model import CameraEncoder, load_pretrained

    ref = _reference_trunk()
    encoder = CameraEncoder("efficientnet-b0", 8, (16,), trunk_style="lss")
    report = load_pretrained(encoder, ref.state_dict(), "efficientnet-b0-355c32eb.pth")
    assert report.fits and not report.unexpected
    assert sorted({k.split(".")[0] for k in report.ignored}) == ["_bn1", "_conv_head", "_fc"]
    assert torch.equal(encoder.trunk._blocks[7]._se_expand.weight, ref._blocks[7]._se_expand.weight)
