"""render(): the frame's layout, the zoomed panel that shows sub-millimetre errors, and that
rendering never changes an episode."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import pkm_env  # noqa: F401  (registers the environments)
from pkm_env.render import (
    IMAGE_SIZE,
    MIN_IMAGE_SIZE,
    ZOOM_LEVELS_M,
    ZOOM_LEVELS_RAD,
    render_frame,
    zoom_level,
)
from pkm_env.robot import PKMRobot

TCP = (220, 30, 30)
#: The zoomed window of a 400 px frame: rows and columns of the panel (which starts at
#: column 400) left of its legend and above the orientation gauge.
WINDOW = (slice(32, 272), slice(410, 650))
SIDE = 240  # pixels of the window


@pytest.fixture(scope="module")
def scene():
    env = gym.make("PKMTrack-v1")
    env.reset(seed=0)
    task = env.unwrapped._task
    return task.plant, task.refs[0, 50].copy(), task.refs[0, : task.length[0]].copy()


def frame_with_error(scene, error, time=0.5):
    robot, ref, path = scene
    return render_frame(robot, ref + np.asarray(error, dtype=float), ref, path, time=time)


def red_columns(frame) -> np.ndarray:
    """Columns of the window holding the TCP colour (the pose's disc and the error line)."""
    _, cols = np.nonzero(np.all(frame[WINDOW] == TCP, axis=-1))
    return cols


def test_frame_shape_and_size():
    env = gym.make("PKMTrack-v1", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (IMAGE_SIZE, 2 * IMAGE_SIZE, 3)
    robot = PKMRobot()
    big = render_frame(robot, np.zeros(3), np.zeros(3), size=600)
    assert big.shape == (600, 1200, 3)
    for size in (MIN_IMAGE_SIZE - 1, 400.0, True, "400"):
        with pytest.raises(ValueError, match="size"):
            render_frame(robot, np.zeros(3), np.zeros(3), size=size)


def test_inset_shows_a_tenth_of_a_millimetre(scene):
    """0.3 mm and 0.4 mm: the pose moves 12 px in the ±1 mm window (240 px)."""
    a = frame_with_error(scene, (0.3e-3, 0, 0))
    b = frame_with_error(scene, (0.4e-3, 0, 0))
    assert (a[WINDOW] != b[WINDOW]).any()
    shift = red_columns(b).max() - red_columns(a).max()
    assert abs(shift - 0.1e-3 * SIDE / (2 * ZOOM_LEVELS_M[0])) <= 1


def test_inset_widens_for_ten_millimetres(scene):
    """A 10 mm error is drawn inside a ±20 mm window, 60 px right of the reference; one
    beyond the widest window lands on its border."""
    assert zoom_level(1e-4, ZOOM_LEVELS_M) == 1e-3
    assert zoom_level(10e-3, ZOOM_LEVELS_M) == 20e-3
    assert zoom_level(-3e-3, ZOOM_LEVELS_RAD) == 5e-3
    assert zoom_level(1.0, ZOOM_LEVELS_M) == ZOOM_LEVELS_M[-1]
    cols = red_columns(frame_with_error(scene, (10e-3, 0, 0)))
    tip = cols.max() - 3  # the disc's right edge minus its radius
    assert abs(tip - (SIDE / 2 + 10e-3 * SIDE / (2 * 20e-3))) <= 1.5
    far = red_columns(frame_with_error(scene, (1.0, 0, 0)))
    assert SIDE - 12 <= far.max() < SIDE


def test_readout_and_gauge_change_with_the_error(scene):
    """The text read-out (right of the window) and the orientation gauge (below it) follow
    the error; the time read-out follows the time."""
    a = frame_with_error(scene, (1e-4, 0, 0.3e-3))
    b = frame_with_error(scene, (1e-4, 0, 0.4e-3))
    legend, gauge = np.s_[:, 650:], np.s_[272:330, 400:650]
    assert (a[legend] != b[legend]).any()
    assert (a[gauge] != b[gauge]).any()
    assert (a[WINDOW] == b[WINDOW]).all()  # the position did not change
    c = frame_with_error(scene, (1e-4, 0, 0.3e-3), time=0.51)
    assert (a[:30, 400:] != c[:30, 400:]).any()
    assert (a[30:] == c[30:]).all()


def test_render_frame_reads_its_arguments_only(scene):
    robot, ref, path = scene
    pose = ref + 1e-3
    args = [pose.copy(), ref.copy(), path.copy()]
    render_frame(robot, *args, time=0.5)
    for before, after in zip((pose, ref, path), args, strict=True):
        np.testing.assert_array_equal(before, after)


@pytest.mark.parametrize("env_id", ["PKMTrack-v1", "PKMTrackRandom-v1"])
def test_rendering_never_changes_the_episode(env_id):
    """Same seed and actions, one env rendered after every reset and step: the same
    observations, rewards and infos."""
    plain = gym.make(env_id)
    drawn = gym.make(env_id, render_mode="rgb_array")
    rng = np.random.default_rng(3)
    obs_p, _ = plain.reset(seed=11)
    obs_d, _ = drawn.reset(seed=11)
    drawn.render()
    np.testing.assert_array_equal(obs_p, obs_d)
    for _ in range(25):
        action = rng.uniform(-0.5, 0.5, 4).astype(np.float32)
        out_p = plain.step(action)
        out_d = drawn.step(action)
        drawn.render()
        np.testing.assert_array_equal(out_p[0], out_d[0])
        assert out_p[1:4] == out_d[1:4]
        for key, value in out_p[4].items():
            np.testing.assert_array_equal(value, out_d[4][key])
