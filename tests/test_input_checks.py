"""Input checks of issue 20: EXIF-tagged JPEGs, --val-split, --pretrained fit, splits.json scenes,
a torn metrics.jsonl, a --batch-size larger than the split."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from handmade import VERSION as HANDMADE_VERSION
from handmade import make_dataset
from laptnet_cli.cli import main
from laptnet_cli.errors import LaptnetError
from stage_args import stage_args

TINY = ["--encoder", "resnet18", "--encoder-width", "8", "--channels", "16", "--decoder-width", "8"]


def _refused(argv, capsys) -> str:
    """Run the CLI and return its one error line; it must exit 2."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert exc.value.code == 2, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines and lines[-1].startswith("error: "), err
    return " ".join(err.split())


# --- 9: EXIF orientation --------------------------------------------------------------------------
@pytest.fixture()
def rotated_jpeg(tmp_path):
    """A 400 x 225 JPEG whose EXIF says Orientation=6 (rotate 90 degrees to display)."""
    from PIL import Image

    rng = np.random.default_rng(0)
    pixels = np.zeros((225, 400, 3), np.uint8)
    pixels[:, :200] = (200, 30, 30)
    pixels[100:, :, 1] = 180
    pixels = (pixels + rng.integers(0, 20, pixels.shape)).astype(np.uint8)
    image = Image.fromarray(pixels)
    exif = image.getexif()
    exif[0x0112] = 6
    path = tmp_path / "cam.jpg"
    image.save(path, exif=exif, quality=95)
    assert Image.open(path).getexif()[0x0112] == 6
    return path


@pytest.mark.parametrize("k", [1, 2, 4, 8])
def test_exif_orientation_is_ignored_as_pil_and_the_devkit_do(rotated_jpeg, k):
    import cv2
    from PIL import Image

    from laptnet_cli.nuscenes.images import read_image

    flag = None if k == 1 else getattr(cv2, f"IMREAD_REDUCED_COLOR_{k}")
    decoded = read_image(rotated_jpeg, flag)
    stored = Image.open(rotated_jpeg)  # no exif_transpose: the stored pixels
    if k > 1:
        stored.draft("RGB", (400 // k, 225 // k))  # libjpeg's scaled decode, as IMREAD_REDUCED_COLOR_k
    expected = np.asarray(stored.convert("RGB"))[:, :, ::-1]
    assert decoded.shape == expected.shape
    assert np.array_equal(decoded, expected)


def test_load_image_accepts_an_exif_rotated_camera_jpeg(rotated_jpeg):
    from laptnet_cli.nuscenes.images import load_image
    from laptnet_cli.preprocessing import ImagePreprocessing

    pre = ImagePreprocessing.lss_eval((400, 225), (64, 176))
    assert load_image(rotated_jpeg, pre).shape == (64, 176, 3)


# --- 11: --val-split ------------------------------------------------------------------------------
def test_an_unknown_val_split_is_named_as_val_split(train_inputs, tmp_path, capsys):
    err = _refused(stage_args("train", train_inputs, "--out", tmp_path / "run", *TINY, "--val-split", "nope"), capsys)
    assert "error: --val-split: unknown split 'nope' for v1.0-synth (known: " in err, err
    err = _refused(stage_args("train", train_inputs, "--out", tmp_path / "run", *TINY, "--split", "nope"), capsys)
    assert "error: --split: unknown split 'nope'" in err, err


# --- c: --batch-size ------------------------------------------------------------------------------
def test_a_batch_larger_than_the_training_split_is_refused(train_inputs, tmp_path, capsys):
    err = _refused(stage_args("train", train_inputs, "--out", tmp_path / "run", *TINY, "--batch-size", "9",
                              "--val-split", ""), capsys)
    assert "error: --batch-size: 9 is larger than the 8 training samples of split 'train'" in err, err
    assert not (tmp_path / "run" / "last.pt").exists()


# --- 14: --pretrained -----------------------------------------------------------------------------
def _torchvision_resnet18(width: int) -> dict:
    """A resnet18 state dict with torchvision's names (the trunk's own, plus the ImageNet head)."""
    from laptnet_cli.model import CameraEncoder

    state = CameraEncoder("resnet18", 16, base_width=width).trunk.state_dict()
    return dict(state, **{"fc.weight": torch.zeros(1000, 8 * width), "fc.bias": torch.zeros(1000)})


def test_pretrained_counts_weights_not_batchnorm_counters(tmp_path):
    from laptnet_cli.checkpoint import read_state_dict
    from laptnet_cli.model import CameraEncoder, load_pretrained
    from laptnet_cli.model.encoder import EfficientNetB0Trunk

    path = tmp_path / "resnet18.pth"
    torch.save(_torchvision_resnet18(16), path)  # every weight of another shape
    report = load_pretrained(CameraEncoder("resnet18", 16, base_width=8), read_state_dict(path))
    assert report.weights_loaded == [] and report.absent == [] and not report.fits
    assert len(report.mismatched) == report.trunk_weights == 100
    assert len(report.unused) == 102 and report.ignored == ["fc.weight", "fc.bias"]
    summary = report.summary()
    assert summary.startswith("0 of the trunk's 100 weights loaded, 0 not in the file, 100 of another shape "
                              "(conv1.weight: file (16, 3, 7, 7) vs model (8, 3, 7, 7), "), summary
    assert "102 file tensors not used, 2 of them the ImageNet classifier head" in summary

    torch.save(_torchvision_resnet18(8), path)
    report = load_pretrained(CameraEncoder("resnet18", 16, base_width=8), read_state_dict(path))
    assert report.fits and len(report.weights_loaded) == 100 and len(report.unused) == 2

    torch.save(EfficientNetB0Trunk().state_dict(), path)
    report = load_pretrained(CameraEncoder("resnet18", 16, base_width=8), read_state_dict(path))
    assert not report.fits and report.weights_loaded == [] and len(report.absent) == 100
    assert "0 of the trunk's 100 weights loaded, 100 not in the file (conv1.weight, bn1.weight, bn1.bias, ...)" in (
        report.summary())


def test_train_refuses_a_pretrained_file_that_does_not_fit_unless_partial(train_inputs, tmp_path, capsys):
    from laptnet_cli.model.encoder import EfficientNetB0Trunk

    wide, eff = tmp_path / "resnet18.pth", tmp_path / "efficientnet_b0.pth"
    torch.save(_torchvision_resnet18(16), wide)
    torch.save(EfficientNetB0Trunk().state_dict(), eff)
    run = tmp_path / "run"
    base = stage_args("train", train_inputs, "--out", run, *TINY, "--steps", "1", "--val-split", "", "--workers", "0",
                      "--precision", "fp32")
    err = _refused([*base, "--pretrained", wide], capsys)
    assert f"error: --pretrained: {wide} does not fit the resnet18 trunk of width 8: 0 of the trunk's 100 weights " \
           "loaded, 0 not in the file, 100 of another shape (conv1.weight: " in err, err
    assert "pass --pretrained-partial" in err
    err = _refused([*base, "--pretrained", eff], capsys)
    assert "0 of the trunk's 100 weights loaded, 100 not in the file (conv1.weight, " in err, err
    assert not (run / "last.pt").exists()

    capsys.readouterr()
    main([str(a) for a in [*base, "--pretrained", wide, "--pretrained-partial"]])
    assert (run / "last.pt").exists()
    assert json.loads((run / "config.json").read_text())["config"]["pretrained_partial"] is True


# --- a: splits.json -------------------------------------------------------------------------------
def test_splits_json_naming_an_unknown_scene_is_refused(tmp_path, monkeypatch, capsys):
    from laptnet_cli.nuscenes import NuScenesDataset

    monkeypatch.setenv("LAPTNET_CACHE_DIR", "")
    root = make_dataset(tmp_path / "data", splits={"train": ["scene-0001"], "val": ["scene-0002", "scene-0404"]})
    with pytest.raises(LaptnetError) as exc:
        NuScenesDataset(root, HANDMADE_VERSION)
    where = root.resolve() / HANDMADE_VERSION
    assert str(exc.value) == (f"{where / 'splits.json'}: split 'val' names scene 'scene-0404', which "
                              f"{where / 'scene.json'} does not hold")
    err = _refused(["info", "--dataroot", root, "--version", HANDMADE_VERSION], capsys)
    assert "split 'val' names scene 'scene-0404'" in err


# --- b: viz --run with a torn metrics.jsonl -------------------------------------------------------
def test_viz_run_skips_a_torn_last_metrics_line_but_not_a_bad_middle_one(tmp_path, capsys):
    from laptnet_cli.viz import draw_metrics

    run = tmp_path / "run"
    run.mkdir()
    good = [{"step": 1, "loss": 0.9}, {"step": 2, "loss": 0.7, "iou": {"vehicle": 0.2}}]
    text = "".join(json.dumps(line) + "\n" for line in good)
    (run / "metrics.jsonl").write_text(text + '{"step": 3, "lo')
    capsys.readouterr()
    assert draw_metrics(run) == run / "metrics.png" and (run / "metrics.png").exists()
    err = capsys.readouterr().err
    assert "metrics.jsonl: skipped its torn last line 3" in err and len(err.strip().splitlines()) == 1

    (run / "metrics.jsonl").write_text(json.dumps(good[0]) + '\n{"step": 2, "lo\n' + json.dumps(good[1]) + "\n")
    with pytest.raises(LaptnetError, match=r"metrics\.jsonl: malformed line 2 "):
        draw_metrics(run)
