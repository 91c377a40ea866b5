"""Layout of the frame overlays: colour bars, the LED panel and the markers never cover each other."""

from __future__ import annotations

import math

import cv2
import numpy as np

from app.services.overlay import (
    PRED_BGR,
    TruthMarks,
    ViewOptions,
    colour_bar_box,
    colour_table,
    panel_origin,
    panel_size,
    render_view,
)
from ledpretext.predictor import FrameMaps

NAMES = ("bf", "bb", "tl", "tr")


def maps_with_peak(cell: tuple[int, int], h: int = 22, w: int = 40) -> FrameMaps:
    """Maps of a 160x90 input at stride 4 whose argmax and readout sit on `cell` (i, j)."""
    p = np.full((h, w), 0.02, np.float32)
    p[cell] = 0.98
    psi = np.zeros((h, w), np.float32)
    return FrameMaps(
        p=p,
        p_n=(p / p.sum()).astype(np.float32),
        sin=np.sin(psi),
        cos=np.cos(psi),
        led=np.stack([np.full((h, w), 0.5, np.float32) for _ in NAMES]),
        uv=np.array([(cell[1] + 0.5) * 4, (cell[0] + 0.5) * 4]),
        psi=0.0,
        led_prob=np.array([0.9, 0.8, 0.1, 0.95]),  # in view: presence well above 0.5
        stride=(4, 4),
        input_size=(160, 90),
    )


def truth(visible: bool, u: float = 320.0, v: float = 200.0) -> TruthMarks:
    return TruthMarks(
        visible=visible,
        u=u if visible else math.nan,
        v=v if visible else math.nan,
        psi=0.3 if visible else math.nan,
        leds=np.array([1, 0, 1, -1]),
        facing=np.array([True, False, False, True]),
    )


def black() -> np.ndarray:
    return np.zeros((360, 640, 3), np.uint8)


def test_p_and_led_colour_bars_are_drawn_apart() -> None:
    a, b = colour_bar_box(1.0, 0, 360), colour_bar_box(1.0, 1, 360)
    assert a[2] < b[0], "the second bar starts right of the first"
    # Opacity 0 keeps the map layers out of the picture, so only the legends colour it.
    options = ViewOptions(frozenset({"p", "led"}), 0.0, led=2)
    img = render_view(black(), maps_with_peak((5, 20)), None, options, NAMES)
    inferno, viridis = colour_table(cv2.COLORMAP_INFERNO), colour_table(cv2.COLORMAP_VIRIDIS)
    for (x0, y0, x1, y1), table in ((a, inferno), (b, viridis)):
        ramp = img[(y0 + y1) // 2, x0:x1].astype(int)
        expected = table[np.linspace(0, 255, x1 - x0).astype(np.uint8)].astype(int)
        assert np.abs(ramp - expected).max() <= 2
    # One bar alone takes the corner.
    options = ViewOptions(frozenset({"led"}), 0.0)
    only_led = render_view(black(), maps_with_peak((5, 20)), None, options, NAMES)
    x0, y0, x1, y1 = a
    ramp = only_led[(y0 + y1) // 2, x0:x1].astype(int)
    assert np.abs(ramp - viridis[np.linspace(0, 255, x1 - x0).astype(np.uint8)]).max() <= 2


def test_prediction_near_the_top_left_is_drawn_and_the_panel_moves_right() -> None:
    maps = maps_with_peak((2, 3))  # (14, 10) input px -> (56, 40) at 640 px: under the panel
    options = ViewOptions(frozenset({"gt", "pred"}), 0.5)
    img = render_view(black(), maps, truth(True), options, NAMES)
    x, y = 56, 40
    near = img[y - 12 : y + 13, x - 12 : x + 13].reshape(-1, 3).astype(int)
    assert (np.abs(near - np.array(PRED_BGR)).sum(axis=1) < 40).sum() > 20, "magenta marker shown"
    size = panel_size(truth(True), maps, (14 * 4.0, 10 * 4.0), len(NAMES), 1.0)
    assert size is not None
    left = panel_origin(size, (640, 360), [], 1.0)
    moved = panel_origin(size, (640, 360), [(x, y, 0.0)], 1.0)
    assert left[0] < 20 and moved[0] > 320
    # The panel's box now tints the top-right corner of the black frame, not the top-left one.
    assert img[moved[1] + 2, moved[0] + 2].sum() > 0
    assert img[left[1] + 2, left[0] + 2].sum() == 0


def test_a_marker_under_both_corners_is_still_drawn_above_the_panel() -> None:
    size = (230, 84)
    marks = [(40.0, 40.0, 0.0), (600.0, 40.0, 0.0)]
    assert panel_origin(size, (640, 360), marks, 1.0) == (6, 6)
    # Prediction top left, truth top right: the panel stays left and the marker is over it.
    options = ViewOptions(frozenset({"gt", "pred"}), 0.5)
    img = render_view(black(), maps_with_peak((2, 3)), truth(True, 600.0, 40.0), options, NAMES)
    near = img[28:53, 44:69].reshape(-1, 3).astype(int)
    assert (np.abs(near - np.array(PRED_BGR)).sum(axis=1) < 40).sum() > 20


def test_not_in_view_leaves_the_led_names_untouched() -> None:
    options = ViewOptions(frozenset({"gt"}), 0.5)
    seen = render_view(black(), None, truth(True, 320.0, 300.0), options, NAMES)
    unseen = render_view(black(), None, truth(False), options, NAMES)
    header = slice(6, 6 + 20)  # the panel's first line: the LED names
    assert np.array_equal(seen[header, :260], unseen[header, :260])
    # ...and the notice is drawn on a line of its own below the GT row.
    size_seen = panel_size(truth(True), None, None, len(NAMES), 1.0)
    size_unseen = panel_size(truth(False), None, None, len(NAMES), 1.0)
    assert size_seen is not None and size_unseen is not None
    assert size_unseen[1] > size_seen[1]
    below = slice(6 + 2 * 20, 6 + size_unseen[1])
    assert unseen[below, 6:200].max() > 150, "text on the extra line"
