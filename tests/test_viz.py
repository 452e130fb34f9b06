"""laptnet viz: pictures are drawn forward up with left on the left, files are valid PNGs."""

from __future__ import annotations

import json

import cv2
import numpy as np

from laptnet_cli.cli import main
from laptnet_cli.conventions import GridConfig
from laptnet_cli.pictures import COLOURS, bev_picture, forward_up, metrics_picture

VERSION = "v1.0-synth"


def test_forward_is_up_and_left_is_left():
    grid = GridConfig((-4.0, 4.0, 1.0), (-4.0, 4.0, 1.0))
    cells = np.zeros((8, 8), bool)
    cells[7, 7] = True  # far forward (i = H-1) and far left (j = W-1): the picture's top-left corner
    img = bev_picture({"vehicle": cells}, grid, 80)
    assert img.shape == (80, 80, 3)
    assert tuple(img[2, 2]) == COLOURS["vehicle"]
    assert tuple(img[77, 77]) != COLOURS["vehicle"]
    assert np.array_equal(forward_up(np.arange(4).reshape(2, 2)), [[3, 2], [1, 0]])


def test_sample_pictures_and_metrics_plot(train_inputs, trained_run, tmp_path):
    out = tmp_path / "viz"
    manifest = json.loads((train_inputs["gt"] / "manifest.json").read_text())
    scene = "scene-9002"
    main(
        [
            "viz",
            "--dataroot",
            str(train_inputs["root"]),
            "--version",
            VERSION,
            "--gt",
            str(train_inputs["gt"]),
            "--depth",
            str(train_inputs["depth"]),
            "--checkpoint",
            str(trained_run / "best.pt"),
            "--scene",
            scene,
            "--out",
            str(out),
        ]
    )
    pictures = sorted(out.glob("*.png"))
    assert len(pictures) == 4 and manifest["rows"] == 12
    image = cv2.imread(str(pictures[0]))
    assert image is not None and image.shape[1] >= 1200 and image.shape[0] > 600
    main(["viz", "--run", str(trained_run), "--out", str(tmp_path / "plots")])
    plot = cv2.imread(str(tmp_path / "plots" / "metrics.png"))
    assert plot is not None and plot.shape == (360, 900, 3)
    lines = [{"step": 1, "loss": 1.0, "iou": {"vehicle": 0.1}}, {"step": 2, "loss": 0.5, "iou": {"vehicle": 0.4}}]
    assert metrics_picture(lines).std() > 0


def _viz_args(train_inputs, out, *extra):
    return ["viz", "--dataroot", str(train_inputs["root"]), "--version", VERSION, "--gt", str(train_inputs["gt"]),
            "--depth", str(train_inputs["depth"]), "--out", str(out), *extra]


def test_split_condition_limit_pick_the_first_matching_samples(synth_root):
    import pytest

    from laptnet_cli.errors import LaptnetError
    from laptnet_cli.nuscenes import NuScenesDataset
    from laptnet_cli.viz import select_samples

    dataset = NuScenesDataset(synth_root, VERSION)
    night = [s.token for s in dataset.samples() if "night" in s.scene_description.lower()]
    assert night and len(night) < len(dataset.samples())
    assert select_samples(dataset, split="all", condition="night") == night
    assert select_samples(dataset, split="all", condition="Night", limit=2) == night[:2]
    val = [s.token for s in dataset.samples(["val"])]
    assert select_samples(dataset, split="val", limit=3) == val[:3]
    scene = dataset.samples()[0].scene_name
    assert select_samples(dataset, scene=scene, limit=1) == [dataset.samples()[0].token]
    for kwargs, message in [
        (dict(samples=[val[0]], condition="night"), "--condition and --limit"),
        (dict(split="val", limit=0), "--limit"),
        (dict(split="all", condition="no-such-word"), "matches"),
        (dict(split="all", condition="two words"), "single word"),
        (dict(split="nosuchsplit"), "unknown split"),
        (dict(), "--split"),
    ]:
        with pytest.raises(LaptnetError, match=message):
            select_samples(dataset, **kwargs)


def test_two_checkpoints_in_one_slide_ready_picture(train_inputs, trained_run, tmp_path):
    """One figure per sample: cameras and GT once, then one labelled row per checkpoint; little empty canvas."""
    from laptnet_cli.pictures import BG

    one, two = tmp_path / "one", tmp_path / "two"
    main(_viz_args(train_inputs, one, "--checkpoint", str(trained_run / "best.pt"), "--split", "val",
                   "--limit", "1"))
    main(_viz_args(train_inputs, two, "--checkpoint", str(trained_run / "best.pt"), "--checkpoint",
                   str(trained_run / "last.pt"), "--split", "all", "--condition", "rain", "--limit", "2"))
    (single,) = [cv2.imread(str(p)) for p in one.glob("*.png")]
    pictures = sorted(two.glob("*.png"))
    assert len(pictures) == 2
    assert all("scene-9003" in p.name for p in pictures)  # the synth world's rain scene (conditions day, night, rain)
    double = cv2.imread(str(pictures[0]))
    assert double.shape[1] == single.shape[1] and double.shape[0] > single.shape[0] + 150  # a second row, no copy
    for image in (single, double):
        empty = (image == np.array(BG, np.uint8)).all(axis=2).mean()
        assert empty < 0.15, f"{empty:.0%} of the picture is empty canvas"


def test_depth_dots_leave_the_images_visible(train_inputs):
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.nuscenes import NuScenesDataset
    from laptnet_cli.pictures import camera_panel

    dataset = NuScenesDataset(train_inputs["root"], VERSION)
    depth = DepthMaps.open(train_inputs["depth"])
    token = next(t for t in (s.token for s in dataset.samples()) if t in GroundTruth.open(train_inputs["gt"]))
    plain = camera_panel(dataset, token)
    dotted = camera_panel(dataset, token, depth.get(token), depth.preprocessing)
    covered = (plain != dotted).any(axis=2).mean()
    assert 0.005 < covered < 0.3, f"depth dots cover {covered:.0%} of the camera images"


def test_scale_bar_is_ten_metres_on_a_64_m_grid():
    from laptnet_cli.pictures import _scale_bar

    grid = GridConfig((-32.0, 32.0, 1.0), (-32.0, 32.0, 1.0))
    img = np.full((320, 320, 3), 40, np.uint8)  # 5 px per metre
    _scale_bar(img, grid)
    white = np.nonzero((img[310] == 255).all(axis=1))[0]  # the bar's row
    assert abs(int(white.max() - white.min()) - 50) <= 2  # 10 m between the end ticks (2 px thick)


def test_out_inside_any_checkpoints_run_is_refused(train_inputs, trained_run, tmp_path):
    import shutil

    import pytest

    from laptnet_cli.errors import LaptnetError
    from laptnet_cli.viz import draw_samples

    other = tmp_path / "other_run"
    other.mkdir()
    shutil.copy(trained_run / "best.pt", other / "best.pt")
    with pytest.raises(LaptnetError, match="run folder of --checkpoint"):
        draw_samples(train_inputs["root"], VERSION, train_inputs["gt"], other / "pictures", train_inputs["depth"],
                     [trained_run / "best.pt", other / "best.pt"], split="val", limit=1)
    assert not (other / "pictures").exists()
