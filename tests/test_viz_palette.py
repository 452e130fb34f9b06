"""viz's class colours: different from each other in one picture and visible on both backgrounds they are
drawn on (metrics.png's white, the BEV panels' dark grey) for the default classes, BEVFusion's six map classes,
the ten detection classes and any twelve; the same colours in the key, the BEV panels and metrics.png; the
drawing order stated and kept; the prediction rows filling the figure's width. Colour distance is CIE76
Delta E in CIELAB, computed by OpenCV (the code under test never converts to Lab)."""

from __future__ import annotations

import itertools

import cv2
import numpy as np

from laptnet_cli.conventions import GridConfig
from laptnet_cli.pictures import BG, class_colours, draw_order

WHITE, BEV_BACKGROUND = (255, 255, 255), (40, 40, 40)
DEFAULT = ("vehicle", "human", "movable_object", "drivable_area", "walkway")
BEVFUSION = ("drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "divider")
DETECTION = ("car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle", "bicycle",
             "traffic_cone", "barrier")


def _lab(bgr) -> np.ndarray:
    return cv2.cvtColor(np.array([[bgr]], np.float32) / 255.0, cv2.COLOR_BGR2LAB)[0, 0]


def _delta_e(a, b) -> float:
    return float(np.linalg.norm(_lab(a) - _lab(b)))


def test_colours_differ_and_show_on_white_and_on_the_bev_background():
    sets = [DEFAULT, BEVFUSION, DETECTION, DEFAULT + ("ped_crossing", "carpark_area"),
            tuple(f"layer_{k}" for k in range(12)), ("vehicle", "human") + tuple(f"new_{k}" for k in range(10))]
    for classes in sets:
        colours = class_colours(classes)
        assert set(colours) == set(classes)
        for (a, ca), (b, cb) in itertools.combinations(colours.items(), 2):
            assert _delta_e(ca, cb) >= 25, (classes, a, b, ca, cb)
        for name, colour in colours.items():
            assert _delta_e(colour, WHITE) >= 35, (name, colour)  # metrics.png
            assert _delta_e(colour, BEV_BACKGROUND) >= 35, (name, colour)  # the BEV panels
    # ped_crossing was pale pink (BGR 200, 200, 255) on white: Delta E about 20
    assert _delta_e(class_colours(BEVFUSION)["ped_crossing"], WHITE) >= 35 > _delta_e((200, 200, 255), WHITE)


def test_past_twelve_classes_each_still_has_its_own_colour():
    colours = class_colours([f"c{k}" for k in range(20)])
    assert len(set(colours.values())) == 20


def test_a_class_keeps_its_colour_from_picture_to_picture():
    assert class_colours(DEFAULT)["vehicle"] == class_colours(["vehicle"])["vehicle"] == \
        class_colours(BEVFUSION + ("vehicle",))["vehicle"]
    assert class_colours(["drivable_area", "vehicle"]) == class_colours(["vehicle", "drivable_area"])


def test_drawing_order_regions_then_boxes_as_drawn():
    from laptnet_cli.pictures import bev_picture

    assert draw_order(["vehicle", "human", "drivable_area", "stop_line", "mystery"]) == \
        ["drivable_area", "stop_line", "vehicle", "human", "mystery"]
    grid = GridConfig((-2.0, 2.0, 1.0), (-2.0, 2.0, 1.0))
    everywhere = np.ones((4, 4), bool)
    one = np.zeros((4, 4), bool)
    one[3, 3] = True  # forward-left corner: the picture's top-left cell
    img = bev_picture({"vehicle": one, "drivable_area": everywhere}, grid, 40)
    colours = class_colours(["vehicle", "drivable_area"])
    assert tuple(img[2, 2]) == colours["vehicle"]  # the box over the region, whichever order given
    assert tuple(img[20, 35]) == colours["drivable_area"]


def test_the_key_and_metrics_png_use_the_same_colours():
    from laptnet_cli.pictures import _legend, metrics_picture

    classes = ["vehicle", "drivable_area", "ped_crossing"]
    colours = class_colours(classes)
    key = _legend(900, classes)
    lines = [{"step": s, "loss": 1.0 / s, "iou": {c: 0.1 * s + 0.05 * k for k, c in enumerate(classes)}}
             for s in (1, 2, 3)]
    plot = metrics_picture(lines)
    for name, colour in colours.items():
        assert (key == colour).all(axis=2).sum() >= 100, name  # its swatch in the key
        assert (plot == colour).all(axis=2).sum() >= 20, name  # its curve in metrics.png


def test_prediction_rows_fill_the_figure(monkeypatch):
    """The demo's figure: cameras, GT and LiDAR pillars on top, one row per model (prediction and two class
    panels) below; no row leaves part of the width empty."""
    from laptnet_cli import pictures

    grid = GridConfig((-32.0, 32.0, 1.0), (-32.0, 32.0, 1.0))
    monkeypatch.setattr(pictures, "camera_panel", lambda *a, **k: np.full((450, 1200, 3), 90, np.uint8))
    rng = np.random.default_rng(0)
    grids = {"vehicle": rng.random((64, 64)) < 0.1, "drivable_area": rng.random((64, 64)) < 0.5}

    class GT:
        def __init__(self):
            self.grid = grid

        def grids(self, token):
            return grids

    points = np.c_[rng.uniform(-30, 30, (500, 2)), np.zeros((500, 2))]
    preds = [(f"model {k}", {c: rng.random((64, 64)) < 0.3 for c in grids}) for k in range(3)]
    img = pictures.sample_picture(None, "token", GT(), predictions=preds, points=points)
    bottom = img[-200:]  # inside the last model's row
    right = bottom[:, -img.shape[1] // 10:]
    assert not (right == BG).all(axis=2).all(), "the right tenth of a prediction row is empty"
