"""Picture labels: the outline hugs the text under every OpenCV (5.x advances thick text further per
character than thin text, so a thick putText under a thin one drifted away: issue 23 item 4)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from laptnet_cli.pictures import _label


@pytest.mark.parametrize("text", ["ground truth (forward up)", "CAM_FRONT_RIGHT", "drivable_area 36.4 %"])
def test_outline_stays_within_a_pixel_of_the_text(text):
    img = np.full((40, 420, 3), 128, np.uint8)  # mid grey: text pixels go white, outline pixels black
    _label(img, text, (6, 24), 0.5)
    thin = np.zeros((40, 420), np.uint8)  # where the thin text alone lands
    cv2.putText(thin, text, (6, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.5, 255, 1, cv2.LINE_AA)
    black = (img < 40).all(axis=2)
    assert black.sum() > 50 and (img > 160).all(axis=2).sum() > 20
    near_text = cv2.dilate((thin > 0).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert not (black & ~near_text).any(), "outline pixels away from the text"
    # and the outline follows the text to its end: nothing drifted to the right or fell short
    assert abs(int(np.nonzero(black.any(axis=0))[0].max()) - int(np.nonzero(thin.any(axis=0))[0].max())) <= 2

def test_label_at_the_edge_is_clipped():
    img = np.full((10, 10, 3), 128, np.uint8)
    _label(img, "a long label", (5, 8))  # mostly outside: drawn where it fits, no error
    drawn = (img != 128).any(axis=2)
    assert drawn.sum() > 5 and not drawn[:, :3].any()  # text and outline from column 3 (org - 2) on, clipped right
    assert (img > 160).all(axis=2).any() and (img < 40).all(axis=2).any()  # white glyphs, black outline
    before = img.copy()
    _label(img, "x", (50, 50))  # wholly outside: nothing drawn
    np.testing.assert_array_equal(img, before)


@pytest.mark.parametrize(("lo", "hi", "ticks"), [
    (3, 4, [3, 4]),  # a 3-step run's axis (steps 3 .. 3 + 1): once "3 4 4"
    (125, 500, [200, 300, 400, 500]),  # once "125 312 500"
    (1, 20, [5, 10, 15, 20]),
    (0, 7, [0, 2, 4, 6]),
    (500, 10000, [2000, 4000, 6000, 8000, 10000]),
])
def test_step_ticks_are_whole_round_and_distinct(lo, hi, ticks):
    from laptnet_cli.pictures import step_ticks

    assert step_ticks(lo, hi) == ticks
