"""python -m experiments.video: a short episode is written as a GIF (and an MP4 where
imageio's ffmpeg is installed) that decodes to the frames drawn; the episode is the one run
without frames; bad arguments are refused before any work."""

from __future__ import annotations

import importlib.util

import gymnasium as gym
import numpy as np
import pytest

import pkm_env  # noqa: F401  (registers the environments)
from controllers import registry
from experiments import video
from experiments.evaluation import episode_metrics, run_episode

PIL = pytest.importorskip("PIL.Image")


def test_a_short_gif_is_written_and_decodes(tmp_path, capsys):
    assert video.main(["--entry", "zero", "--steps", "8", "--every", "4", "--out",
                       str(tmp_path)]) == 0
    path = tmp_path / "zero_paper_seed20000.gif"
    printed = capsys.readouterr().out
    assert f"wrote {path}" in printed and "8 steps" in printed and "3 frames" in printed
    with PIL.open(path) as gif:
        assert gif.n_frames == 3  # steps 0, 4 and 8
        assert gif.size == (800, 400) and gif.info["duration"] == 40  # 25 fps, real time
        gif.seek(2)
        last = np.asarray(gif.convert("RGB"))
    env = gym.make("PKMTrack-v1", render_mode="rgb_array")
    frames, _ = video.record_episode(env, registry.make("zero", env), 20000, steps=8, every=4)
    # The GIF's 64-colour palette keeps every frame close to the frame drawn.
    assert np.mean(np.abs(last.astype(int) - frames[-1].astype(int))) < 3
    assert not list(tmp_path.glob(".*"))  # no temporary left behind


@pytest.mark.skipif(importlib.util.find_spec("imageio_ffmpeg") is None,
                    reason="MP4 needs imageio-ffmpeg")
def test_a_short_mp4_is_written_and_decodes(tmp_path):
    import imageio.v2 as imageio

    assert video.main(["--entry", "task-space-pd", "--steps", "10", "--every", "2",
                       "--format", "mp4", "--out", str(tmp_path)]) == 0
    reader = imageio.get_reader(tmp_path / "task-space-pd_paper_seed20000.mp4")
    assert reader.count_frames() == 6 and reader.get_data(5).shape == (400, 800, 3)
    assert reader.get_meta_data()["fps"] == 25 * 2
    reader.close()


def test_drawing_frames_never_changes_the_episode():
    env = gym.make("PKMTrack-v1", render_mode="rgb_array")
    policy = registry.make("mpc-incremental-set-point", env)
    frames, drawn = video.record_episode(env, policy, 20001, steps=30, every=3)
    plain = run_episode(gym.wrappers.TimeLimit(gym.make("PKMTrack-v1"), 30),
                        registry.make("mpc-incremental-set-point", env), seed=20001)
    assert len(frames) == 11
    np.testing.assert_array_equal(drawn.true_error, plain.true_error)
    assert episode_metrics(drawn)["rmse_true"] == episode_metrics(plain)["rmse_true"]
    with pytest.raises(ValueError, match="render_mode"):
        video.record_episode(gym.make("PKMTrack-v1"), policy, 0)


@pytest.mark.parametrize("argv, match", [
    (["--entry", "zero", "--every", "1"], "--every 1"),
    (["--entry", "zero", "--run", "x_1"], "--run"),
    (["--entry", "constrained"], "did you mean mpc-incremental-set-point-constrained"),
    (["--entry", "zero", "--policy-kwargs", '{"a": 1}'], "--policy-kwargs"),
    (["--policy", "x.py:f", "--policy-kwargs", "[1]"], "JSON object"),
    (["--entry", "zero", "--steps", "0"], "--steps"),
    ([], "one of the arguments --entry --policy"),
])
def test_bad_arguments_are_refused_before_any_work(argv, match, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        video.parse([*argv, "--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    assert match in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_an_agent_run_is_found_and_named(tmp_path):
    settings = video.parse(["--entry", "sac", "--track", "heldout", "--out", str(tmp_path)])
    assert settings.variant.endswith("_1") and settings.seed == 10000
    assert settings.path.name == f"sac_{settings.variant}_heldout_seed10000.gif"
    with pytest.raises(SystemExit):
        video.parse(["--entry", "sac", "--run", "nope_9", "--out", str(tmp_path)])
