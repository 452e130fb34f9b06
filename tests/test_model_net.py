"""LAPTNet and LSS end to end on tiny sizes: shapes, gradients, pretrained loading, bf16, overfitting."""

import math

import pytest
import torch

from laptnet_cli.checkpoint import read_state_dict
from laptnet_cli.model import (
    LSS,
    BevDecoder,
    CameraEncoder,
    ModelConfig,
    ModelError,
    build_model,
    load_pretrained,
)
from laptnet_cli.model.encoder import EfficientNetB0Trunk, ResNet18Trunk

FH, FW = 64, 176
XB, YB, ZB = (-16.0, 16.0, 1.0), (-16.0, 16.0, 1.0), (-10.0, 10.0)
TINY = {"n_classes": 3, "xbound": XB, "ybound": YB, "zbound": ZB, "channels": 16, "decoder_width": 8}
TINY_RESNET = {"encoder": "resnet18", "encoder_base_width": 8, "head_channels": 32}


def rig(B=2, N=2, factors=(16,), seed=0):
    """Cameras 1.5 m up looking forward and backward, random depth (30% empty) at each factor."""
    g = torch.Generator().manual_seed(seed)
    axes = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # cam -> forward ego
    poses = torch.zeros(B, N, 4, 4)
    for n in range(N):
        a = math.pi * n
        rz = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        poses[:, n, :3, :3] = rz @ axes
        poses[:, n, :3, 3] = torch.tensor([0.5, 0.0, 1.5])
        poses[:, n, 3, 3] = 1.0
    k = torch.tensor([[60.0, 0.0, FW / 2], [0.0, 60.0, FH / 2], [0.0, 0.0, 1.0]])
    inv_k = torch.linalg.inv(k).expand(B, N, 3, 3).clone()
    depth = {}
    for d in factors:
        z = torch.rand(B, N, FH // d, FW // d, generator=g) * 14 + 1
        z[torch.rand(z.shape, generator=g) < 0.3] = 0
        depth[d] = z.half()
    images = torch.randn(B, N, 3, FH, FW, generator=g)
    return images, depth, inv_k, poses


def backward_reaches_encoder(model, inputs):
    out = model(*inputs)
    out.square().mean().backward()
    first = next(m for m in model.encoder.trunk.modules() if isinstance(m, torch.nn.Conv2d))
    assert first.weight.grad is not None and first.weight.grad.abs().sum() > 0
    return out


def test_laptnet_resnet18_shapes_and_gradients():
    model = build_model(ModelConfig(model="laptnet", **TINY, **TINY_RESNET))
    out = backward_reaches_encoder(model, rig())
    assert out.shape == (2, 3, 32, 32) and out.dtype == torch.float32


def test_laptnet_efficientnet_shapes_and_gradients():
    model = build_model(ModelConfig(model="laptnet", **TINY, encoder="efficientnet-b0", head_channels=32))
    out = backward_reaches_encoder(model, rig(B=1))
    assert out.shape == (1, 3, 32, 32)


def test_laptnet_multiscale_uses_both_factors():
    model = build_model(ModelConfig(model="laptnet", **TINY, **TINY_RESNET, factors=(16, 8)))
    backward_reaches_encoder(model, rig(factors=(16, 8)))
    for d in ("16", "8"):
        assert model.encoder.out[d].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match=r"depth\[8\]"):
        model(*rig(factors=(16,)))


def test_encoder_outputs_each_factor():
    enc = CameraEncoder("resnet18", 16, (16, 8, 4), base_width=8, head_channels=32)
    out = enc(torch.randn(3, 3, FH, FW))
    assert {d: tuple(v.shape) for d, v in out.items()} == {d: (3, 16, FH // d, FW // d) for d in (16, 8, 4)}
    with pytest.raises(ModelError, match="factors"):
        CameraEncoder("resnet18", factors=(32,))
    with pytest.raises(ModelError, match="base_width"):
        CameraEncoder("efficientnet-b0", base_width=32)
    with pytest.raises(ModelError, match="encoder"):
        CameraEncoder("vgg16")


def test_lss_shapes_gradients_and_no_lidar():
    model = build_model(ModelConfig(model="lss", **TINY, **TINY_RESNET, depth_bins=(4.0, 45.0, 1.0)))
    assert model.D == 41 and model.encoder.out["16"].out_channels == 41 + 16
    images, depth, inv_k, poses = rig()
    out = backward_reaches_encoder(model, (images, None, inv_k, poses))
    assert out.shape == (2, 3, 32, 32)
    model.eval()
    with torch.no_grad():
        empty = {16: torch.zeros_like(depth[16])}
        assert torch.equal(model(images, depth, inv_k, poses), model(images, empty, inv_k, poses))


def test_decoder_any_grid_divisible_by_8():
    dec = BevDecoder(5, 2, width=8)
    assert dec(torch.randn(1, 5, 24, 40)).shape == (1, 2, 24, 40)
    with pytest.raises(ValueError, match="divisible by 8"):
        dec(torch.randn(1, 5, 20, 40))


def test_trunks_have_torchvision_names_and_sizes():
    eff = EfficientNetB0Trunk().state_dict()
    # torchvision efficientnet_b0: 5,288,548 parameters, minus features.8 (412,160) and classifier (1,281,000).
    assert (
        sum(v.numel() for k, v in eff.items() if not k.endswith(("running_mean", "running_var", "tracked"))) == 3595388
    )
    assert eff["features.0.0.weight"].shape == (32, 3, 3, 3)
    assert eff["features.1.0.block.1.fc1.weight"].shape == (8, 32, 1, 1)  # stage 1: no expansion conv
    assert eff["features.6.3.block.1.0.weight"].shape == (1152, 1, 5, 5)
    assert eff["features.7.0.block.3.1.running_var"].shape == (320,)
    res = ResNet18Trunk().state_dict()
    # torchvision resnet18: 11,689,512 parameters, minus fc (513,000).
    assert (
        sum(v.numel() for k, v in res.items() if not k.endswith(("running_mean", "running_var", "tracked"))) == 11176512
    )
    assert res["layer2.0.downsample.0.weight"].shape == (128, 64, 1, 1)
    assert res["layer4.1.bn2.num_batches_tracked"].shape == ()


def test_load_pretrained_reports_loaded_missing_unexpected(tmp_path):
    source = CameraEncoder("resnet18", 16, base_width=8, head_channels=32)
    state = {k: v.clone() + 1 for k, v in source.trunk.state_dict().items()}  # torchvision names
    state.pop("layer3.0.conv1.weight")  # missing
    state["layer1.0.conv1.weight"] = torch.zeros(3, 3, 3, 3)  # wrong shape
    state["fc.weight"] = torch.zeros(1000, 64)  # the ImageNet head: ignored
    state["layer9.weight"] = torch.zeros(1)  # unexpected
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)

    target = CameraEncoder("resnet18", 16, base_width=8, head_channels=32)
    report = load_pretrained(target, read_state_dict(path))
    assert set(report.missing) == {"layer3.0.conv1.weight", "layer1.0.conv1.weight"}
    assert report.mismatched == ["layer1.0.conv1.weight: file (3, 3, 3, 3) vs model (8, 8, 3, 3)"]
    assert report.unexpected == ["layer9.weight"] and report.ignored == ["fc.weight"]
    assert len(report.loaded) == len(target.trunk.state_dict()) - 2
    torch.testing.assert_close(target.trunk.layer4[1].conv2.weight, source.trunk.layer4[1].conv2.weight + 1)
    assert "loaded" in report.summary()

    # A saved model (keys under encoder.trunk.) and a DDP prefix load the same way.
    torch.save({f"module.encoder.trunk.{k}": v for k, v in source.trunk.state_dict().items()}, path)
    report = load_pretrained(CameraEncoder("resnet18", 16, base_width=8, head_channels=32), read_state_dict(path))
    assert not report.missing and not report.unexpected


def test_load_pretrained_efficientnet_names_and_bare_features(tmp_path):
    own = EfficientNetB0Trunk().state_dict()
    full = dict(own, **{"features.8.0.weight": torch.zeros(1280, 320, 1, 1), "classifier.1.bias": torch.zeros(1000)})
    torch.save(full, tmp_path / "full.pth")
    report = load_pretrained(CameraEncoder("efficientnet-b0", 16), read_state_dict(tmp_path / "full.pth"))
    assert not report.missing and not report.unexpected and len(report.ignored) == 2
    torch.save({k[len("features.") :]: v for k, v in own.items()}, tmp_path / "bare.pth")  # a saved .features
    assert not load_pretrained(CameraEncoder("efficientnet-b0", 16), read_state_dict(tmp_path / "bare.pth")).missing


def test_load_pretrained_unreadable_file(tmp_path):
    """The file is read outside model/ (checkpoint.read_state_dict, a one-line error naming the option and
    the file); load_pretrained refuses anything but a mapping of names to tensors."""
    from laptnet_cli.errors import LaptnetError

    bad = tmp_path / "junk.pth"
    bad.write_bytes(b"not a torch file")
    enc = CameraEncoder("resnet18", 16, base_width=8)
    with pytest.raises(LaptnetError, match="--pretrained: .*junk.pth: cannot read"):
        read_state_dict(bad)
    with pytest.raises(LaptnetError, match="absent.pth: cannot read"):
        read_state_dict(tmp_path / "absent.pth")
    torch.save([1, 2], tmp_path / "list.pth")
    with pytest.raises(LaptnetError, match="list.pth: not a state dict"):
        read_state_dict(tmp_path / "list.pth")
    with pytest.raises(ModelError, match="not a state dict"):
        load_pretrained(enc, [1, 2])
    with pytest.raises(ModelError, match="not a state dict"):
        load_pretrained(enc, {"conv1.weight": 1.0})


@pytest.mark.parametrize("name", ["laptnet", "lss"])
def test_bf16_autocast_and_channels_last_forward_backward(name):
    config = ModelConfig(model=name, **TINY, **TINY_RESNET, factors=(16,))
    torch.manual_seed(0)
    model = build_model(config).to(memory_format=torch.channels_last)
    inputs = rig()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(*inputs)
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
    out.mean().backward()
    model.eval()
    with torch.no_grad():
        ref = model(*inputs)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = model(*inputs)
    assert (low - ref).abs().max() < 0.1 * ref.abs().max() + 1e-3  # same function, bf16 rounding


def test_config_round_trip_and_errors():
    config = ModelConfig(model="laptnet", encoder="resnet18", factors=[16, 8], xbound=[-32, 32, 0.5])
    data = config.to_dict()
    assert data["factors"] == [16, 8] and data["xbound"] == [-32.0, 32.0, 0.5]
    assert ModelConfig.from_dict(data) == config
    assert isinstance(build_model(ModelConfig(model="lss", **TINY, **TINY_RESNET)), LSS)
    for bad, match in [
        ({"model": "bevformer"}, "model"),
        ({"model": "lss", "factors": (16, 8)}, "single-scale"),
        ({"factors": (32,)}, "factors"),
        ({"xbound": (-50, 50, 0.75)}, "xbound"),
        ({"xbound": (-50, 50, 5.0)}, "divisible by 8"),
        ({"pool": "atomic"}, "pool"),
        ({"depth_bins": (45, 4, 1)}, "depth_bins"),
    ]:
        with pytest.raises(ModelError, match=match):
            ModelConfig(**bad)
    with pytest.raises(ModelError, match="unknown keys"):
        ModelConfig.from_dict(dict(data, colour="red"))


def test_tiny_laptnet_overfits_a_fixed_batch():
    torch.manual_seed(0)
    model = build_model(ModelConfig(model="laptnet", **TINY, **TINY_RESNET))
    images, depth, inv_k, poses = rig(B=2, N=2)
    target = torch.zeros(2, 3, 32, 32)
    target[:, 0, 16:, 10:22] = 1  # "road" ahead
    target[:, 1, 20:24, 12:16] = 1  # a "car"
    target[1, 2, 4:10, 14:18] = 1  # something behind, in one sample only
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss = torch.nn.functional.binary_cross_entropy_with_logits(model(images, depth, inv_k, poses), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses  # about 1.5 s on 2 idle cores; no timing assert (shared CI)
