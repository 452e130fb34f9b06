"""laptnet viz: pictures are drawn forward up with left on the left, files are valid PNGs."""

from __future__ import annotations

import json

import cv2
import numpy as np

from laptnet_cli.cli import main
from laptnet_cli.conventions import GridConfig
from laptnet_cli.viz import COLOURS, bev_picture, forward_up, metrics_picture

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
