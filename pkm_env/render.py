"""A wire-frame picture of the machine (like the paper's Figure 1), drawn with numpy only."""

from __future__ import annotations

import numpy as np

from pkm_env.robot import PKMRobot

__all__ = ["render_machine", "IMAGE_SIZE"]

#: Side of the square image [pixels].
IMAGE_SIZE = 400

_BACKGROUND = (255, 255, 255)
_FRAME = (150, 150, 150)
_PATH = (200, 200, 235)
_PROXIMAL = (30, 90, 200)
_DISTAL = (40, 160, 70)
_PLATFORM = (60, 60, 60)
_TCP = (220, 30, 30)
_REFERENCE = (200, 0, 200)


def render_machine(
    robot: PKMRobot, pose, reference=None, path=None, size: int = IMAGE_SIZE
) -> np.ndarray:
    """RGB image ``(size, size, 3)`` uint8 of the machine at ``pose`` (3,).

    Frame, drives, the four arms, the platform, the TCP, and optionally the reference point
    (3,) and the reference path (T, 3).  The view spans the frame with a 10 % margin.
    """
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
