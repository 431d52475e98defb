"""Pictures of the machine, drawn with numpy only: the wire frame (like the paper's Figure 1)
and the frame of ``render()``, that view beside a panel zoomed on the platform.

A millimetre is under half a pixel of the 1.1 m wide view, so the panel shows what the board
ranks: the true pose about the reference in a window of ±1 mm (wider for larger errors, see
:data:`ZOOM_LEVELS_M`), the orientation error on a ±2 mrad gauge (wider likewise), a scale
bar, the time and the error read out in mm and mrad, and a legend of both views.
"""

from __future__ import annotations

import base64
import math
import zlib

import numpy as np

from pkm_env.robot import PKMRobot

__all__ = ["render_machine", "render_frame", "zoom_level", "IMAGE_SIZE", "MIN_IMAGE_SIZE",
           "ZOOM_LEVELS_M", "ZOOM_LEVELS_RAD"]

#: Side of the square view of the machine [pixels]; a frame of :func:`render_frame` is
#: ``(size, 2 * size, 3)``: that view, then the zoomed panel.
IMAGE_SIZE = 400
#: Smallest ``size`` whose panel holds its text.
MIN_IMAGE_SIZE = 300
#: Half-widths of the panel's window [m]: the first that holds the position error at
#: :data:`ZOOM_FILL` of its half-width (the window is centred on the reference); a larger
#: error is drawn as a ring on the border.
ZOOM_LEVELS_M = (1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 1e-1)
#: Half-widths of the orientation gauge [rad], chosen the same way.
ZOOM_LEVELS_RAD = (2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 1e-1, 2e-1)
#: Share of a window's half-width an error may fill before the next, wider one is used.
ZOOM_FILL = 0.9

_BACKGROUND = (255, 255, 255)
_FRAME = (150, 150, 150)
_PATH = (200, 200, 235)
_PROXIMAL = (30, 90, 200)
_DISTAL = (40, 160, 70)
_PLATFORM = (60, 60, 60)
_TCP = (220, 30, 30)
_REFERENCE = (200, 0, 200)
_TEXT = (20, 20, 20)
_GRID = (228, 228, 228)
_GAUGE = (235, 235, 235)
_INSET_BORDER = (150, 150, 150)


def render_machine(
    robot: PKMRobot, pose, reference=None, path=None, size: int = IMAGE_SIZE
) -> np.ndarray:
    """RGB image ``(size, size, 3)`` uint8 of the machine at ``pose`` (3,).

    Frame, drives, the four arms, the platform, the TCP, and optionally the reference point
    (3,) and the reference path (T, 3).  The view spans the frame with a 10 % margin.
    ``ValueError`` for a ``size`` that is not an integer >= :data:`MIN_IMAGE_SIZE`.
    """
    size = _check_size(size)
    half = 1.1 * robot.params.frame_half_size
    scale = size / (2 * half)

    def px(points) -> np.ndarray:
        pts = np.asarray(points, dtype=float)
        return np.stack([(pts[..., 0] + half) * scale, (half - pts[..., 1]) * scale], axis=-1)

    img = np.empty((size, size, 3), dtype=np.uint8)
    img[:] = _BACKGROUND
    base = robot.base_points
    corners = px(np.vstack([base, base[:1]]))
    for a, b in zip(corners[:-1], corners[1:], strict=True):
        _segment(img, a, b, 1.0, _FRAME)
    if path is not None and len(path) > 1:
        pts = px(np.asarray(path)[:, :2])
        stride = max(1, len(pts) // 200)
        for a, b in zip(pts[:-stride:stride], pts[stride::stride], strict=True):
            _segment(img, a, b, 1.0, _PATH)
    try:
        _, elbows = robot.inverse_kinematics(pose)
        joints = robot.platform_points(pose)
    except ValueError:  # not assemblable: draw the platform only
        elbows = None
        joints = robot.platform_points(pose)
    if elbows is not None:
        for a, e, c in zip(px(base), px(elbows), px(joints), strict=True):
            _segment(img, a, e, 3.0, _PROXIMAL)
            _segment(img, e, c, 2.0, _DISTAL)
            _disc(img, a, 5.0, _PROXIMAL)
            _disc(img, e, 3.0, _DISTAL)
    ring = px(np.vstack([joints, joints[:1]]))
    for a, b in zip(ring[:-1], ring[1:], strict=True):
        _segment(img, a, b, 2.5, _PLATFORM)
    _disc(img, px(np.asarray(pose)[:2]), 4.0, _TCP)
    if reference is not None:
        _disc(img, px(np.asarray(reference)[:2]), 2.5, _REFERENCE)
    return img


def _segment(img: np.ndarray, a, b, width: float, color) -> None:
    """Paint pixels within ``width / 2`` of the segment a-b (pixel coordinates)."""
    r = width / 2 + 0.5
    x0 = int(max(0, np.floor(min(a[0], b[0]) - r)))
    x1 = int(min(img.shape[1], max(a[0], b[0]) + r + 1))
    y0 = int(max(0, np.floor(min(a[1], b[1]) - r)))
    y1 = int(min(img.shape[0], max(a[1], b[1]) + r + 1))
    if x0 >= x1 or y0 >= y1:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1] + 0.5
    d = np.subtract(b, a)
    length2 = max(float(d @ d), 1e-12)
    s = np.clip(((xx - a[0]) * d[0] + (yy - a[1]) * d[1]) / length2, 0.0, 1.0)
    dist2 = (xx - a[0] - s * d[0]) ** 2 + (yy - a[1] - s * d[1]) ** 2
    img[y0:y1, x0:x1][dist2 <= r * r] = color


def _disc(img: np.ndarray, c, radius: float, color) -> None:
    _segment(img, c, c, 2 * radius, color)


# ----------------------------------------------------------------------------- the frame
def render_frame(robot: PKMRobot, pose, reference, path=None, time: float | None = None,
                 size: int = IMAGE_SIZE) -> np.ndarray:
    """RGB frame ``(size, 2 * size, 3)`` uint8: :func:`render_machine` on the left, on the
    right a panel zoomed on the platform.

    The panel's window is centred on ``reference`` (3,) and shows the true TCP ``pose`` (3,),
    the error vector and the part of ``path`` (T, 3) inside it, with a grid, a scale bar and
    its half-width (:func:`zoom_level` of :data:`ZOOM_LEVELS_M`); below it a gauge of the
    orientation error (:data:`ZOOM_LEVELS_RAD`), the error read out in mm and mrad, the time
    ``time`` [s] (not shown when None) and a legend of both views.  Pure: it reads its
    arguments only.  ``ValueError`` for a ``size`` that is not an integer >=
    :data:`MIN_IMAGE_SIZE`.
    """
    size = _check_size(size)
    pose = np.asarray(pose, dtype=float)
    reference = np.asarray(reference, dtype=float)
    left = render_machine(robot, pose, reference, path, size)
    panel = np.empty((size, size, 3), dtype=np.uint8)
    panel[:] = _BACKGROUND
    _panel(panel, pose, reference, path, time)
    panel[:, :max(1, size // 400)] = _INSET_BORDER  # the rule between the two views
    return np.concatenate([left, panel], axis=1)


def zoom_level(error: float, levels) -> float:
    """The first of ``levels`` (ascending half-widths) with ``abs(error) <= ZOOM_FILL *
    level``, else the last."""
    for level in levels:
        if abs(error) <= ZOOM_FILL * level:
            return float(level)
    return float(levels[-1])


def _check_size(size) -> int:
    if isinstance(size, bool) or not isinstance(size, int | np.integer) or size < MIN_IMAGE_SIZE:
        raise ValueError(f"size must be an integer >= {MIN_IMAGE_SIZE} pixels, got {size!r}")
    return int(size)


def _panel(img: np.ndarray, pose, reference, path, time) -> None:
    """Draw the zoomed panel into ``img`` (size, size, 3), laid out for 400 px and scaled."""
    size = img.shape[0]
    u = size / IMAGE_SIZE  # geometry scale
    s = max(1, round(u))  # text scale (whole pixels)
    line = (_GLYPH_H + 3) * s
    m = round(10 * u)
    error = pose - reference
    if time is not None:
        _text(img, m, m, f"t = {time:.2f} s", _TEXT, s)
    side = round(0.6 * size)
    top = m + line + round(4 * u)
    level = zoom_level(float(np.max(np.abs(error[:2]))), ZOOM_LEVELS_M)
    _inset(img[top:top + side, m:m + side], error, reference, path, level, u, s)
    x = m + side + round(12 * u)
    _inset_legend(img, x, top, level, error, u, s)
    _gauge(img, m, top + side + round(8 * u), side, error[2], u, s)
    _machine_legend(img, m, size - 2 * line - round(6 * u), u, s)


def _inset(view: np.ndarray, error, reference, path, level: float, u: float, s: int) -> None:
    """The window ±``level`` about the reference: grid, path, error vector, pose, scale bar."""
    side = view.shape[0]
    scale = side / (2 * level)  # px per metre

    def px(xy) -> np.ndarray:  # offsets from the reference [m] -> pixels, y up
        xy = np.asarray(xy, dtype=float)
        return np.stack([side / 2 + xy[..., 0] * scale, side / 2 - xy[..., 1] * scale], -1)

    bar = _nice_length(level / 2)
    ticks = np.arange(-math.floor(level / bar), math.floor(level / bar) + 1) * bar
    for t in px(np.stack([ticks, ticks], -1)):
        _segment(view, (t[0], 0), (t[0], side), 1.0, _GRID)
        _segment(view, (0, t[1]), (side, t[1]), 1.0, _GRID)
    if path is not None and len(path) > 1:
        rel = np.asarray(path, dtype=float)[:, :2] - reference[:2]
        near = np.flatnonzero(np.max(np.abs(rel), axis=1) <= 2 * level)
        stride = max(1, len(near) // 60)  # at most ~60 segments: a slow reference dwells
        keep = near[::stride]
        pts = px(rel[keep])
        for k in np.flatnonzero(np.diff(keep) <= stride):  # a gap: the path left the window
            _segment(view, pts[k], pts[k + 1], 2.0 * u, _PATH)
    centre = np.array([side / 2, side / 2])
    inside = float(np.max(np.abs(error[:2]))) <= level
    # An error beyond the widest window: at its border, in its direction, as a ring.
    shown = error[:2] if inside else error[:2] * 0.96 * level / float(np.max(np.abs(error[:2])))
    tip = px(shown)
    _segment(view, centre, tip, 1.0 * u, _TCP)
    _cross(view, centre, 5 * u, 1.5 * u, _REFERENCE)
    _disc(view, tip, 3.0 * u, _TCP)
    if not inside:
        _disc(view, tip, 1.5 * u, _BACKGROUND)
    # Scale bar, bottom left, its length above it.
    x0, y0 = round(8 * u), side - round(10 * u)
    length = bar * scale
    _segment(view, (x0, y0), (x0 + length, y0), 3.0 * u, _TEXT)
    for x in (x0, x0 + length):
        _segment(view, (x, y0 - 4 * u), (x, y0 + 4 * u), 1.5 * u, _TEXT)
    _text(view, x0, y0 - round(6 * u) - _GLYPH_H * s, _mm(bar), _TEXT, s)
    _border(view, _INSET_BORDER)


def _inset_legend(img, x: int, y: int, level: float, error, u: float, s: int) -> None:
    """Right of the window: its half-width, what its marks are, the error read-out."""
    line = (_GLYPH_H + 3) * s
    _text(img, x, y, f"window ±{_mm(level)}", _TEXT, s)
    swatch = round(14 * u)
    marks = (("reference", "cross"), ("true pose", "disc"), ("error", "line"),
             ("ref. path", "path"))
    for k, (label, kind) in enumerate(marks, 1):
        yy = y + k * line
        c = np.array([x + swatch / 2, yy + _GLYPH_H * s / 2])
        if kind == "cross":
            _cross(img, c, 6 * u, 1.5 * u, _REFERENCE)
        elif kind == "disc":
            _disc(img, c, 3.0 * u, _TCP)
        else:
            colour, width = (_TCP, 1.0 * u) if kind == "line" else (_PATH, 2.0 * u)
            _segment(img, c - (swatch / 2, 0), c + (swatch / 2, 0), width, colour)
        _text(img, x + swatch + round(5 * u), yy, label, _TEXT, s)
    y += 6 * line
    planar = 1e3 * float(np.hypot(error[0], error[1]))
    for k, text in enumerate(("error (true - ref.)", f"x {1e3 * error[0]:+8.3f} mm",
                              f"y {1e3 * error[1]:+8.3f} mm", f"φ {1e3 * error[2]:+7.2f} mrad",
                              f"|xy| {planar:.3f} mm")):
        _text(img, x, y + k * line, text, _TEXT, s)


def _gauge(img, x: int, y: int, width: int, error: float, u: float, s: int) -> None:
    """The orientation error on a bar of ±level (:data:`ZOOM_LEVELS_RAD`), zero marked."""
    level = zoom_level(error, ZOOM_LEVELS_RAD)
    _text(img, x, y, f"φ error, gauge ±{1e3 * level:g} mrad", _TEXT, s)
    top = y + (_GLYPH_H + 4) * s
    height = round(12 * u)
    img[top:top + height, x:x + width] = _GAUGE
    _border(img[top:top + height, x:x + width], _INSET_BORDER)
    centre = x + width / 2
    _segment(img, (centre, top - 3 * u), (centre, top + height + 3 * u), 2.0 * u, _REFERENCE)
    at = centre + np.clip(error / level, -1, 1) * (width / 2 - 2)
    _segment(img, (at, top + 1), (at, top + height - 1), 4.0 * u, _TCP)
    below = top + height + round(3 * u)
    for frac, text in ((-1, f"{-1e3 * level:+g}"), (0, "0"), (1, f"{1e3 * level:+g}")):
        w = len(text) * _GLYPH_W * s
        tx = round(centre + frac * width / 2 - (1 + frac) * w / 2)
        _text(img, tx, below, text, _TEXT, s)


def _machine_legend(img, x: int, y: int, u: float, s: int) -> None:
    """The marks of the machine view, two rows."""
    line = (_GLYPH_H + 3) * s
    swatch = round(14 * u)
    rows = ((("proximal arm", _PROXIMAL), ("distal arm", _DISTAL), ("platform", _PLATFORM)),
            (("TCP (true)", _TCP), ("reference", _REFERENCE), ("ref. path", _PATH)))
    _text(img, x, y - line, "machine view (left):", _TEXT, s)
    for r, row in enumerate(rows):
        xx = x
        for label, colour in row:
            c = np.array([xx + swatch / 2, y + r * line + _GLYPH_H * s / 2])
            if colour in (_TCP, _REFERENCE):
                _disc(img, c, 4.0 * u, colour)
            else:
                _segment(img, c - (swatch / 2, 0), c + (swatch / 2, 0), 3.0 * u, colour)
            xx += swatch + round(5 * u)
            _text(img, xx, y + r * line, label, _TEXT, s)
            xx += (len(label) + 2) * _GLYPH_W * s


def _cross(img, c, arm: float, width: float, colour) -> None:
    """A diagonal cross (×) about ``c``: leaves a small offset from ``c`` along the axes
    visible."""
    for d in ((arm, arm), (arm, -arm)):
        _segment(img, c - np.array(d), c + np.array(d), width, colour)


def _nice_length(limit: float) -> float:
    """The largest 1, 2 or 5 × 10^k not above ``limit`` (> 0): a scale bar's length."""
    k = math.floor(math.log10(limit))
    return max(f * 10.0**k for f in (1, 2, 5) if f * 10.0**k <= limit * (1 + 1e-9))


def _mm(metres: float) -> str:
    return f"{1e3 * metres:g} mm"


def _border(view: np.ndarray, colour) -> None:
    view[0, :] = view[-1, :] = view[:, 0] = view[:, -1] = colour


# ----------------------------------------------------------------------------- text
# DejaVu Sans Mono at 12 px (the DejaVu fonts' licence: free to copy and modify), rasterised
# once with Pillow (ImageDraw.text at (0, 0) into a 7 x 15 cell, grey levels rounded to 0..3),
# 2 bits per pixel, zlib, base64; the characters of _FONT_CHARS in order.  Pillow is not a
# dependency: the table is decoded with numpy.
_FONT_CHARS = "".join(map(chr, range(32, 127))) + "±φµ×·"
_GLYPH_W, _GLYPH_H = 7, 15
_FONT = (
    "eNqNVk9o21YYf3oPrEi2ktPAiRV7DBXUJWuUoHTtpVVjmqxJs27s0kFYvaZrtx6CNsy6wmjUBBpWGlBrWNqxg5OO0fWw"
    "0wppsyTPMbQYelAWWFfYmDvCYKfu4FAflmjvKbb15Pyh38Ef0uen932/7/f9AWB30YGDDIkoDABVvnQZBaTscCpiDyfc"
    "iP3aCferVJfBGKyw88NYKmTDbMON071lCBoqBt5RrBvcmn2m+Q34lqA1MYc6oCUCGcyGlNX96fSllG9BIAK0be8HNiJH"
    "UpwVIkoDNnXfEwWkgAONEIiCFCSBkZ/aqQZ4Gq6G7ZvWq9t9UwMYcW6Rqh3B4pzQ1rfo390Apuiyt3AWcQoZUWDzQOFw"
    "zQBXVdNZgUNPNcX5ZQKu+kdgGWQpRKqnOJeBbqRngGBhIkOBlgpcx7fE7Oskjvaww2F0Uk7YjAtpaLcYBUFJXXeLAmBS"
    "DDfo44IRpkwYy5WZMx09YxJ4c/nZI3hcUM0OxoXREodFggwWNmPzJVQ6YJJQUEn/FGf6eku+hbsvyWY3Xunr/QdoPZdn"
    "d8CsDjpPCFs9xRMEA5IdiRsXQcyC1tYc8K4FRstbXjeDuBFyYn32mcDrsPMu5oGOjAh5qCNDuJj9Gnw3dyUevbjvN5KR"
    "BK6BmpVw15Grgnx4Dd9l8grcJB+RNJOo46KmuIx7fDH9nhHxiGfwR/mib0kUzWn8BA4J5h78REwwFuQOejVbVUwmFv/y"
    "SLK4tMmVoNdJUifmGs7AfiHMfE6mN0zBU+ueGhIYMrjVzkAVeWLIUCMjUN9xFhiLuXdpQo3j0SOPeFFuNVXfQpllQ6Oi"
    "whuMc8kf43fufn/+kzu/Zlus85wPEFecWvrg2Od7Hk+1DB007+UcNkfTeUTg2YszqF8OM5amsp52bvedKFc6GyPzoqx1"
    "kzC/FTR9Gs+TGKq9ZqOSIyRGIpqKTbaOlsdBI1GcA4+1xpiLOlwfHqqYHJEi0RSCNVH6cm6eAdU6BwclxfzQKkBTtFpZ"
    "YjcaB7uf/v3RrZnM1bfbVcYFWVTN/cYXoCjiz8aTHzMdSISTUjTbBtJVJxjWFZGh0qJMIQK5W2tRXMlrjbRxVlSiRiGZ"
    "/NMENmch0j8lYq/23kO1dFcU8ikU5wpRAbykHPZoZANrtz912KRn8eu6nlt+YQTnFO0omZ5B4YD53AgeusQf9ZgVqCNv"
    "fozkByIRU8P5gdDvoK7Qp/Pw1IYGsrafI64kAa1pfXP0YKoCws1J7VonziOpPWaCXD8sVhqVDv5MTkgRXXPySSnC8J5G"
    "VOW9wBSsR3S+yGRCBfYhL60ezhP96TbjAZwUZbVWR4j9O83Pz0HvRu5Nnu28+XC4+drZziDGHnTUM+IgDh6675WFV0d2"
    "0PKcRCToipOZaCzp1da7Cd1PMytoSNL0GWcuSH+00OgXRf1FURW8bvCCHGMuIqFwLq4ysj6iCp6KNp17EbTIgq5NXy6g"
    "ujrytoNVNPz+rcw3A+1qqm58LBdgFhlt3BW5jrSmSmeVKjhxugyFgD+uwv+BFJkHkEycRR+6L+l2QcbePlI2Ol05eMws"
    "Ej57WBLNkvIiTxJIEIDo4A5vKYTZVxLG9svJaNlbhurn2LnxCycf3m6+NnyhrxzclyrQ6dqzlQeP6Rd8Uja0OnHuD6Hh"
    "JTaW/wFT0qfh"
)


def _decode_font() -> dict[str, np.ndarray]:
    raw = np.frombuffer(zlib.decompress(base64.b64decode(_FONT)), dtype=np.uint8)
    n = len(_FONT_CHARS) * _GLYPH_H * _GLYPH_W
    bits = np.unpackbits(raw)[: 2 * n].reshape(n, 2)
    alpha = ((2 * bits[:, 0] + bits[:, 1]) / 3.0).reshape(len(_FONT_CHARS), _GLYPH_H, _GLYPH_W)
    return dict(zip(_FONT_CHARS, alpha.astype(np.float32), strict=True))


_GLYPHS = _decode_font()


def _text(img: np.ndarray, x: int, y: int, text: str, colour, scale: int = 1) -> None:
    """Blend ``text`` into ``img`` with its top-left corner at pixel (x, y), each glyph
    ``scale`` times enlarged; a character outside the table is drawn as ``?``, what falls
    outside the image is cut."""
    colour = np.asarray(colour, dtype=np.float32)
    w, h = _GLYPH_W * scale, _GLYPH_H * scale
    for k, ch in enumerate(text):
        x0 = x + k * w
        if ch == " " or x0 >= img.shape[1] or y >= img.shape[0]:
            continue
        alpha = _GLYPHS.get(ch, _GLYPHS["?"])
        if scale > 1:
            alpha = alpha.repeat(scale, 0).repeat(scale, 1)
        ys, xs = slice(max(y, 0), min(y + h, img.shape[0])), slice(max(x0, 0),
                                                                    min(x0 + w, img.shape[1]))
        a = alpha[ys.start - y:ys.stop - y, xs.start - x0:xs.stop - x0, None]
        region = img[ys, xs]
        region[:] = (region * (1 - a) + colour * a + 0.5).astype(np.uint8)
