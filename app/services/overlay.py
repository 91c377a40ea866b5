"""Frame + overlays, drawn with OpenCV (pure: arrays in, a BGR image out).

Layers, bottom to top: P as a heatmap; Psi as a hue wheel masked by P (legend in the corner); one
LED map (P and LED colour bars side by side along the bottom); a panel with the peer's true LED
states (facing LEDs ringed) beside the predicted LED probabilities, top left or, when a marker
would fall under it, top right; the ground truth (marker at u, v, psi arrow) and the prediction
(marker, arrow) above everything.

Arrows show the robot's forward direction as the camera sees it in a bird's-eye sense: psi = 0
(the camera sees the robot's front) points down, towards the viewer; psi = +90 deg (the camera
sees its left side) points left; 180 deg points up. The hue wheel legend uses the same layout.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from app.services.inference import FrameMaps

GT_BGR = (90, 220, 90)  # green
PRED_BGR = (255, 90, 255)  # magenta
LED_ON_BGR = (40, 40, 255)
LED_OFF_BGR = (110, 110, 110)
FACING_BGR = (0, 215, 255)  # amber ring: the LED faces the camera
PANEL_BGR = (24, 24, 28)
TEXT_BGR = (235, 235, 235)
FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass(frozen=True)
class ViewOptions:
    overlays: frozenset[str] = frozenset({"gt", "pred"})  # of app.schemas.OVERLAYS
    opacity: float = 0.5  # opacity of the map layers (markers stay opaque)
    led: int = 0  # LED channel shown by the "led" layer
    width: int | None = None  # output width [px]; None = the recording's

    def needs_maps(self) -> bool:
        return bool(self.overlays & {"p", "psi", "led", "pred"})


@dataclass(frozen=True)
class TruthMarks:
    """The ground truth of one index row, in recording pixels."""

    visible: bool
    u: float
    v: float
    psi: float  # rad (NaN when unknown)
    leds: np.ndarray  # (n,) int: 1 on, 0 off, -1 unknown
    facing: np.ndarray  # (n,) bool


def truth_of(index_row, led_names: Sequence[str]) -> TruthMarks:
    """TruthMarks of one row of `Recording.index` (a pandas Series)."""
    return TruthMarks(
        visible=bool(index_row["visible"]),
        u=float(index_row["u"]),
        v=float(index_row["v"]),
        psi=float(index_row["psi"]),
        leds=np.array([int(index_row[f"led_{k}"]) for k in led_names]),
        facing=np.array([bool(index_row[f"facing_{k}"]) for k in led_names]),
    )


def arrow_direction(psi: float) -> tuple[float, float]:
    """Image-plane unit vector (x right, y down) of the heading arrow for psi [rad]."""
    return -math.sin(psi), math.cos(psi)


def render_view(
    rgb: np.ndarray,
    maps: FrameMaps | None,
    truth: TruthMarks | None,
    options: ViewOptions,
    led_names: Sequence[str],
) -> np.ndarray:
    """The camera frame (H, W, 3 RGB) with the chosen overlays, as a BGR image."""
    height, width = rgb.shape[:2]
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    return draw_view(bgr, (width, height), maps, truth, options, led_names)


def draw_view(
    bgr: np.ndarray,
    frame_size: tuple[int, int],
    maps: FrameMaps | None,
    truth: TruthMarks | None,
    options: ViewOptions,
    led_names: Sequence[str],
) -> np.ndarray:
    """The overlays on a BGR frame decoded at any size (a reduced JPEG decode, say), as a BGR
    image at the output size; `frame_size` (W, H) is the recording's, which the truth is in.

    Draws into `bgr` itself when it already has the output size.
    """
    width, height = frame_size
    out_w = int(options.width or width)
    out_h = max(1, round(height * out_w / width))
    img = bgr
    if (img.shape[1], img.shape[0]) != (out_w, out_h):
        img = cv2.resize(img, (out_w, out_h), interpolation=cv2.INTER_LINEAR)
    scale = out_w / width  # recording px -> output px
    ui = max(0.6, out_w / 640.0)  # size of markers and text
    layers = options.overlays

    if maps is not None:
        region = _map_region(maps, width, height, scale, out_w, out_h)
        _blend_cells(img, region, _map_layers(maps, options))
        if "psi" in layers:
            _hue_legend(img, ui)
        bars = []
        if "p" in layers:
            bars.append(("P", cv2.COLORMAP_INFERNO))
        if "led" in layers and 0 <= options.led < len(led_names):
            bars.append((f"LED {led_names[options.led]}", cv2.COLORMAP_VIRIDIS))
        for slot, (label, cmap) in enumerate(bars):
            _colour_bar(img, ui, label, cmap, slot)

    marks = []  # (x, y, psi, colour, cross) in output px
    if (
        truth is not None
        and "gt" in layers
        and truth.visible
        and np.isfinite([truth.u, truth.v]).all()
    ):
        marks.append((truth.u * scale, truth.v * scale, truth.psi, GT_BGR, True))
    pred_uv = None
    if maps is not None and "pred" in layers and maps.in_view:  # no peer seen: no marker
        sx = width / maps.input_size[0]
        sy = height / maps.input_size[1]
        pred_uv = (maps.uv[0] * sx, maps.uv[1] * sy)
        marks.append((pred_uv[0] * scale, pred_uv[1] * scale, maps.psi, PRED_BGR, False))
    if layers & {"gt", "pred"}:
        shown_truth = truth if "gt" in layers else None
        shown_maps = maps if "pred" in layers else None
        size = panel_size(shown_truth, shown_maps, pred_uv, len(led_names), ui)
        if size is not None:
            origin = panel_origin(size, (out_w, out_h), [m[:3] for m in marks], ui)
            _panel(img, origin, shown_truth, shown_maps, pred_uv, led_names, ui)
    for x, y, psi, colour, cross in marks:  # above the panel: a marker is never hidden
        _marker(img, x, y, psi, colour, ui, cross=cross)
    return img


# --- map layers ---


def _map_region(
    maps: FrameMaps, width: int, height: int, scale: float, out_w: int, out_h: int
) -> tuple[int, int]:
    """(w, h) in output px that the map's cells cover (the grid may stop short of the border)."""
    h, w = maps.grid
    sy, sx = maps.stride
    in_w, in_h = maps.input_size
    ext_w = round(w * sx * width / in_w * scale)
    ext_h = round(h * sy * height / in_h * scale)
    return min(ext_w, out_w), min(ext_h, out_h)


def _to_u8(values: np.ndarray) -> np.ndarray:
    return np.clip(values * 255.0 + 0.5, 0, 255).astype(np.uint8)


@functools.cache
def colour_table(cmap: int) -> np.ndarray:
    """(256, 3) BGR of an OpenCV colour map, built once: applyColorMap rebuilds it every call."""
    table = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cmap)[:, 0, :]
    table.flags.writeable = False
    return table


def colour_cells(values: np.ndarray, cmap: int) -> np.ndarray:
    """Colours (..., 3 BGR) of values in [0, 1], as cv2.applyColorMap gives them."""
    return colour_table(cmap)[_to_u8(values)]


@functools.cache
def _hue_table() -> np.ndarray:
    """(256, 3) BGR of every 8-bit OpenCV hue at full saturation and value.

    Converted as a column: OpenCV's vectorized path for wide rows is off by one here and there.
    """
    hsv = np.full((256, 1, 3), 255, np.uint8)
    hsv[:, 0, 0] = np.arange(256)
    table = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[:, 0]
    table.flags.writeable = False
    return table


def _hue_cells(psi: np.ndarray) -> np.ndarray:
    """Hue wheel colours (h, w, 3 BGR) of per-cell headings [rad]."""
    hue = (np.degrees(psi) % 360.0) / 2.0  # OpenCV hue is 0..180
    return _hue_table()[hue.astype(np.uint8)]


def _map_layers(maps: FrameMaps, options: ViewOptions) -> list[tuple[np.ndarray, np.ndarray]]:
    """(colour (h, w, 3) BGR, alpha (h, w)) of the chosen map layers, bottom first."""
    layers = options.overlays
    opacity = np.float32(np.clip(options.opacity, 0.0, 1.0))
    uniform = np.full(maps.grid, opacity, np.float32)
    out = []
    if "p" in layers:
        out.append((colour_cells(maps.p, cv2.COLORMAP_INFERNO), uniform))
    if "psi" in layers:
        out.append((_hue_cells(maps.psi_map()), (opacity * maps.p).astype(np.float32)))
    if "led" in layers and 0 <= options.led < maps.led.shape[0]:
        out.append((colour_cells(maps.led[options.led], cv2.COLORMAP_VIRIDIS), uniform))
    return out


def _blend_cells(
    img: np.ndarray, region: tuple[int, int], layers: Sequence[tuple[np.ndarray, np.ndarray]]
) -> None:
    """Blend cell layers (colour, alpha), bottom first, over the covered region, in place.

    The layers are composited per cell first (a few hundred values), so the frame gets one
    multiply by what shows through and one add of the layers' colour.
    """
    rw, rh = region
    if rw <= 0 or rh <= 0 or not layers:
        return
    through = np.ones(layers[0][1].shape + (1,), np.float32)  # share of the frame still seen
    colour = np.zeros(layers[0][0].shape, np.float32)
    for cells, alpha in layers:
        a = alpha[..., None]
        colour = colour * (1.0 - a) + cells * a
        through *= 1.0 - a
    through_u8 = np.repeat(_to_u8(through), 3, axis=2)
    colour_u8 = np.clip(colour + 0.5, 0, 255).astype(np.uint8)
    part = img[:rh, :rw]
    cv2.multiply(part, nearest_resize(through_u8, rw, rh), dst=part, scale=1.0 / 255.0)
    cv2.add(part, nearest_resize(colour_u8, rw, rh), dst=part)


def nearest_resize(cells: np.ndarray, width: int, height: int) -> np.ndarray:
    """cv2.resize(cells, (width, height), interpolation=INTER_NEAREST), pixel for pixel.

    Resizes the few rows across, then copies rows: OpenCV's nearest resize of 3 channels is
    several times slower than that.
    """
    rows = cv2.resize(cells, (width, cells.shape[0]), interpolation=cv2.INTER_NEAREST)
    return rows[_nearest_rows(cells.shape[0], height)]


@functools.lru_cache(maxsize=64)
def _nearest_rows(n: int, height: int) -> np.ndarray:
    """The source row cv2.resize's INTER_NEAREST takes for each of `height` rows from `n`."""
    rows = np.arange(n, dtype=np.int32)[:, None]
    picked = cv2.resize(rows, (1, height), interpolation=cv2.INTER_NEAREST)[:, 0]
    picked.flags.writeable = False
    return picked


def _hue_legend(img: np.ndarray, ui: float) -> None:
    """A hue ring in the bottom-right corner, laid out as the arrows: F(ront) down, L(eft) left."""
    patch, mask = _hue_legend_patch(round(ui, 2))
    ph, pw = patch.shape[:2]
    margin = int(8 * ui)
    y0, x0 = img.shape[0] - ph - margin, img.shape[1] - pw - margin
    if y0 < 0 or x0 < 0:
        return
    _translucent_box(img, x0, y0, x0 + pw, y0 + ph, 0.6)
    part = img[y0 : y0 + ph, x0 : x0 + pw]
    cv2.copyTo(patch, mask, dst=part)  # fancy indexing with a bool mask is 30x slower


@functools.lru_cache(maxsize=8)
def _hue_legend_patch(ui: float) -> tuple[np.ndarray, np.ndarray]:
    r = int(22 * ui)
    pad = int(10 * ui)
    size = 2 * (r + pad)
    patch = np.zeros((size, size, 3), np.uint8)
    cx = cy = r + pad
    thickness = max(3, int(7 * ui))
    for deg in range(0, 360, 6):
        colour = tuple(int(c) for c in _hue_cells(np.radians(np.array([[deg + 3.0]])))[0, 0])
        start = deg + 90  # OpenCV angles are clockwise from +x; psi -> direction (-sin, cos)
        cv2.ellipse(patch, (cx, cy), (r, r), 0, start, start + 6.5, colour, thickness, cv2.LINE_AA)
    for label, deg in (("F", 0), ("L", 90), ("B", 180), ("R", -90)):
        dx, dy = arrow_direction(math.radians(deg))
        x = int(cx + dx * (r - 0.5 * thickness) * 0.45)
        y = int(cy + dy * (r - 0.5 * thickness) * 0.45)
        _text(patch, label, x - int(3 * ui), y + int(4 * ui), 0.34 * ui, TEXT_BGR)
    mask = (patch.max(axis=2) > 40).astype(np.uint8)
    return patch, mask


def colour_bar_box(ui: float, slot: int, frame_height: int) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of the ramp of colour bar number `slot`, left to right from the
    bottom-left corner, so P and an LED map each get their own."""
    w, h = int(110 * ui), max(6, int(8 * ui))
    x0 = int(10 * ui) + slot * (w + int(24 * ui))
    y0 = frame_height - int(12 * ui) - h
    return x0, y0, x0 + w, y0 + h


def _colour_bar(img: np.ndarray, ui: float, label: str, cmap: int, slot: int = 0) -> None:
    """A 0..1 colour bar along the bottom, the `slot`-th from the left corner."""
    x0, y0, x1, y1 = colour_bar_box(ui, slot, img.shape[0])
    w, h = x1 - x0, y1 - y0
    _translucent_box(img, x0 - 6, y0 - int(16 * ui), x0 + w + 6, y0 + h + int(14 * ui), 0.6)
    ramp = colour_table(cmap)[np.linspace(0, 255, w).astype(np.uint8)]
    bar = img[y0 : y0 + h, x0 : x0 + w]  # cut off by the border of a very narrow frame
    bar[:] = ramp[None, : bar.shape[1]]
    _text(img, label, x0, y0 - int(4 * ui), 0.36 * ui, TEXT_BGR)
    _text(img, "0", x0, y0 + h + int(11 * ui), 0.32 * ui, TEXT_BGR)
    _text(img, "1", x0 + w - int(6 * ui), y0 + h + int(11 * ui), 0.32 * ui, TEXT_BGR)


# --- markers and panel ---


def _marker(img, x: float, y: float, psi: float, colour, ui: float, cross: bool) -> None:
    r = int(9 * ui)
    centre = (int(round(x)), int(round(y)))
    outline = (0, 0, 0)
    t = max(1, int(2 * ui))
    cv2.circle(img, centre, r, outline, t + 2, cv2.LINE_AA)
    cv2.circle(img, centre, r, colour, t, cv2.LINE_AA)
    if cross:
        for dx, dy in ((1, 0), (0, 1)):
            a = (centre[0] - dx * r // 2, centre[1] - dy * r // 2)
            b = (centre[0] + dx * r // 2, centre[1] + dy * r // 2)
            cv2.line(img, a, b, colour, 1, cv2.LINE_AA)
    else:
        cv2.circle(img, centre, max(1, r // 4), colour, -1, cv2.LINE_AA)
    if math.isfinite(psi):
        dx, dy = arrow_direction(psi)
        length = 34 * ui
        tip = (int(round(x + dx * length)), int(round(y + dy * length)))
        tail = (int(round(x + dx * r)), int(round(y + dy * r)))
        cv2.arrowedLine(img, tail, tip, outline, t + 2, cv2.LINE_AA, tipLength=0.3)
        cv2.arrowedLine(img, tail, tip, colour, t, cv2.LINE_AA, tipLength=0.3)


def _panel_rows(
    truth: TruthMarks | None, maps: FrameMaps | None, pred_uv: tuple[float, float] | None
) -> list[str]:
    """The panel's text lines under the LED rows, top to bottom."""
    lines = []
    if maps is not None and pred_uv is None:
        lines.append(f"no peer seen (presence {maps.presence:.2f})")
    elif truth is not None and maps is not None and pred_uv is not None:
        if truth.visible and np.isfinite([truth.u, truth.v]).all():
            e_uv = math.hypot(pred_uv[0] - truth.u, pred_uv[1] - truth.v)
            d = (maps.psi - truth.psi + math.pi) % (2 * math.pi) - math.pi
            lines.append(f"E_uv {e_uv:.1f} px   E_psi {abs(math.degrees(d)):.0f} deg")
        else:
            lines.append("no pose truth (peer not in view)")
    if truth is not None and not truth.visible and not any("not in view" in t for t in lines):
        lines.append("peer not in view")  # a line of its own, clear of the LED names
    return lines


def panel_size(
    truth: TruthMarks | None,
    maps: FrameMaps | None,
    pred_uv: tuple[float, float] | None,
    n_leds: int,
    ui: float,
) -> tuple[int, int] | None:
    """(w, h) of the LED panel in output px; None when it has nothing to show."""
    rows = (truth is not None) + (maps is not None) + len(_panel_rows(truth, maps, pred_uv))
    if rows == 0:
        return None
    w = int(40 * ui) + n_leds * int(46 * ui) + int(6 * ui)
    return w, int(20 * ui) * (rows + 1) + int(4 * ui)


def panel_origin(
    size: tuple[int, int],
    frame: tuple[int, int],
    marks: Sequence[tuple[float, float, float]],
    ui: float,
) -> tuple[int, int]:
    """Top-left corner of the LED panel: top left, or top right when a marker (x, y, psi) and
    its arrow would fall under the panel there and are clear of it on the right."""
    margin = int(6 * ui)
    left = (margin, margin)
    right = (max(margin, frame[0] - size[0] - margin), margin)
    for origin in (left, right):
        if not any(_mark_hits(origin, size, mark, ui) for mark in marks):
            return origin
    return left


def _mark_hits(
    origin: tuple[int, int], size: tuple[int, int], mark: tuple[float, float, float], ui: float
) -> bool:
    """Whether a marker's circle or arrow tip falls inside the box at `origin` of `size`."""
    x, y, psi = mark
    pad = 12 * ui  # the marker's radius and outline
    points = [(x, y)]
    if math.isfinite(psi):
        dx, dy = arrow_direction(psi)
        points.append((x + dx * 34 * ui, y + dy * 34 * ui))
    x0, y0 = origin
    x1, y1 = x0 + size[0], y0 + size[1]
    return any(x0 - pad <= px <= x1 + pad and y0 - pad <= py <= y1 + pad for px, py in points)


def _panel(
    img: np.ndarray,
    origin: tuple[int, int],
    truth: TruthMarks | None,
    maps: FrameMaps | None,
    pred_uv: tuple[float, float] | None,
    led_names: Sequence[str],
    ui: float,
) -> None:
    """The panel at `origin`: true LED states (facing ringed), predicted LED probabilities and
    a line or two of the frame's errors or why there are none."""
    n = len(led_names)
    size = panel_size(truth, maps, pred_uv, n, ui)
    if size is None:
        return
    col = int(46 * ui)
    label_w = int(40 * ui)
    line = int(20 * ui)
    x0, y0 = origin
    _translucent_box(img, x0, y0, x0 + size[0], y0 + size[1], 0.62)
    y = y0 + int(14 * ui)
    for k, name in enumerate(led_names):
        _text(img, name, x0 + label_w + k * col, y, 0.36 * ui, (190, 190, 190))
    r = max(3, int(5 * ui))
    if truth is not None:
        y += line
        _text(img, "GT", x0 + int(4 * ui), y, 0.4 * ui, GT_BGR)
        for k in range(n):
            cx, cy = x0 + label_w + k * col + r, y - int(4 * ui)
            state = int(truth.leds[k]) if k < len(truth.leds) else -1
            if state == 1:
                cv2.circle(img, (cx, cy), r, LED_ON_BGR, -1, cv2.LINE_AA)
            elif state == 0:
                cv2.circle(img, (cx, cy), r, LED_OFF_BGR, 1, cv2.LINE_AA)
            else:
                _text(img, "?", cx - r // 2, cy + r, 0.36 * ui, LED_OFF_BGR)
            if k < len(truth.facing) and truth.facing[k]:
                cv2.circle(img, (cx, cy), r + max(2, int(3 * ui)), FACING_BGR, 1, cv2.LINE_AA)
    if maps is not None:
        y += line
        _text(img, "Pred", x0 + int(4 * ui), y, 0.4 * ui, PRED_BGR)
        bar_w, bar_h = int(col * 0.45), max(4, int(6 * ui))
        for k in range(min(n, len(maps.led_prob))):
            prob = float(maps.led_prob[k])
            bx, by = x0 + label_w + k * col, y - int(4 * ui) - bar_h // 2
            cv2.rectangle(img, (bx, by), (bx + bar_w, by + bar_h), LED_OFF_BGR, 1)
            fill = int(round(bar_w * np.clip(prob, 0, 1)))
            if fill > 0:
                cv2.rectangle(img, (bx, by), (bx + fill, by + bar_h), LED_ON_BGR, -1)
            _text(img, f"{prob:.2f}"[1:] if prob < 1 else "1.0", bx + bar_w + int(2 * ui), y,
                  0.3 * ui, TEXT_BGR)  # fmt: skip
    for text in _panel_rows(truth, maps, pred_uv):
        y += line
        _text(img, text, x0 + int(4 * ui), y, 0.36 * ui, TEXT_BGR)


def _translucent_box(img: np.ndarray, x0: int, y0: int, x1: int, y1: int, alpha: float) -> None:
    x0, y0 = max(0, x0), max(0, y0)
    x1, y1 = min(img.shape[1], x1), min(img.shape[0], y1)
    if x1 <= x0 or y1 <= y0:
        return
    part = img[y0:y1, x0:x1]
    cv2.addWeighted(part, 1.0 - alpha, _panel_fill(part.shape), alpha, 0.0, dst=part)


@functools.lru_cache(maxsize=16)
def _panel_fill(shape: tuple[int, ...]) -> np.ndarray:
    """A box of the panel colour; the boxes' sizes repeat from frame to frame."""
    fill = np.empty(shape, np.uint8)
    fill[:] = PANEL_BGR
    fill.flags.writeable = False
    return fill


def _text(img: np.ndarray, text: str, x: int, y: int, size: float, colour) -> None:
    cv2.putText(img, text, (int(x), int(y)), FONT, size, colour, 1, cv2.LINE_AA)
