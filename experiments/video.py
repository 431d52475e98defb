"""A GIF or MP4 of one episode of any entry: ``python -m experiments.video``.

    python -m experiments.video --entry mpc-incremental-set-point-constrained --track paper
    python -m experiments.video --entry sac --run PKMTrackRandomError-v0_1 --format mp4
    python -m experiments.video --policy examples/pd_policy.py:make_policy --steps 200

The episode is the board's (the track's environment and seed, ``run_episode``, the policy
built as the leaderboard builds it); every ``--every``-th step is drawn with ``render()`` (the
machine beside the zoom on the platform, ``pkm_env.render``) and played back in real time.
GIF needs Pillow (it comes with matplotlib, the ``plot`` extra), MP4 imageio with its ffmpeg
(``pip install imageio imageio-ffmpeg``).  ``docs/video.md`` has more, Gymnasium's
``RecordVideo`` included.
"""

from __future__ import annotations

import argparse
import difflib
import importlib.util
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from experiments import cli

__all__ = ["FORMATS", "build_parser", "main", "parse", "record_episode", "write_video"]

#: Output formats and the module each needs.
FORMATS = {"gif": "PIL", "mp4": "imageio_ffmpeg"}
#: Steps per frame by default: 100 Hz control, 25 frames per second.
DEFAULT_EVERY = 4
#: Shortest frame a GIF plays as asked: browsers show shorter delays as 100 ms.
GIF_MIN_FRAME_S = 0.02
#: Colours of a GIF frame: the frames are flat colours and grey text.
GIF_COLOURS = 64

EPILOG = """\
examples:
  python -m experiments.video --entry mpc-incremental-set-point --track paper
  python -m experiments.video --entry sac --run PKMTrackRandomError-v0_1 --format mp4
  python -m experiments.video --policy examples/pd_policy.py:make_policy --steps 200

docs/video.md: what a frame shows, sizes, RecordVideo."""


@dataclass(frozen=True)
class Settings:
    """The validated command line."""

    entry: str  # a built-in entry (canonical), an agent folder, or user:<spec>
    variant: str  # an agent's run folder, else ""
    options: str  # --policy-kwargs as canonical JSON ("" for none)
    track: str
    seed: int
    steps: int | None
    every: int
    format: str
    progress: bool
    agent_dir: Path
    path: Path  # the file to write


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``python -m experiments.video``."""
    parser = argparse.ArgumentParser(prog="python -m experiments.video",
                                     description="A GIF or MP4 of one episode of an entry.",
                                     epilog=EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    who = parser.add_mutually_exclusive_group(required=True)
    who.add_argument("--entry", help="a built-in entry (or an old name) or an agent folder "
                                     "of --agents")
    who.add_argument("--policy", help="package.module:factory, path/to/file.py:factory, or "
                                      "a path to an SB3 model or training run")
    parser.add_argument("--policy-kwargs", default="{}",
                        help="JSON object of keyword arguments for the --policy factory")
    parser.add_argument("--run", default=None, metavar="NAME",
                        help="an agent's run folder (default: its first, e.g. "
                             "PKMTrackRandomError-v0_1)")
    parser.add_argument("--agents", type=Path, default=cli.repo_path("results/agents"),
                        help="agent folder (default <repository>/results/agents)")
    parser.add_argument("--track", default="paper", choices=list(cli.TRACK_NAMES),
                        help="the board's track (default paper)")
    parser.add_argument("--seed", type=cli.int_at_least("--seed", 0), default=None,
                        help="the episode's seed (default: the track's first evaluation "
                             "seed, the board's first episode)")
    parser.add_argument("--steps", type=cli.int_at_least("--steps"), default=None,
                        metavar="N", help="the first N steps only (default: the episode)")
    parser.add_argument("--every", type=cli.int_at_least("--every"), default=DEFAULT_EVERY,
                        metavar="K", help=f"draw every K-th step (default {DEFAULT_EVERY}: 25 "
                                          "frames per second of the 100 Hz episode)")
    parser.add_argument("--format", choices=list(FORMATS), default="gif")
    cli.add_out(parser, "results/user/video")
    cli.add_progress(parser)
    return parser


def _entry(parser, args) -> tuple[str, str]:
    """``(entry, variant)`` of ``--entry``/``--policy`` and ``--run``."""
    from experiments.leaderboard.entries import (
        BUILTIN,
        USER,
        canonical,
        discover_agents,
        is_builtin,
    )

    if args.policy is not None:
        if args.run is not None:
            parser.error("--run names an agent's run; a --policy is one policy")
        return f"{USER}{args.policy}", ""
    if is_builtin(args.entry):
        if args.run is not None:
            parser.error(f"--run names an agent's run; {args.entry} is a built-in entry")
        return canonical(args.entry), ""
    try:
        agents = discover_agents(args.agents)
    except ValueError as exc:
        parser.error(f"--agents: {exc}")
    if args.entry not in agents:
        known = [*BUILTIN, *agents]
        close = [k for k in known if args.entry in k][:6] or difflib.get_close_matches(
            args.entry, known, n=3, cutoff=0.4)
        parser.error(f"--entry {args.entry!r} is neither a built-in entry nor an agent "
                     f"folder of {args.agents}" + (f"; did you mean {', '.join(close)}?"
                                                   if close else f"; known: {', '.join(known)}"))
    runs = [run.name for run in agents[args.entry]]
    run = runs[0] if args.run is None else args.run
    if run not in runs:
        parser.error(f"--run {run!r}: {args.entry} has the runs {', '.join(runs)}")
    return args.entry, run


def parse(argv=None) -> Settings:
    """Parse and check every argument before any work (``SystemExit`` 2 naming the bad
    argument): the entry and run exist, the format's writer is installed, a GIF's frames
    are not too short, the output file is not a directory."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.policy is None and args.policy_kwargs.strip() != "{}":
        parser.error("--policy-kwargs applies to --policy only")
    options = cli.policy_kwargs_json(parser, args.policy_kwargs)
    if importlib.util.find_spec(FORMATS[args.format]) is None:
        need = "Pillow (pip install pillow, or the plot extra)" if args.format == "gif" \
            else "imageio and imageio-ffmpeg (pip install imageio imageio-ffmpeg)"
        parser.error(f"--format {args.format} needs {need}")
    if args.format == "gif" and args.every * 0.01 < GIF_MIN_FRAME_S:
        parser.error(f"--every {args.every}: {args.every * 10} ms frames; a GIF plays frames "
                     f"of at least {GIF_MIN_FRAME_S * 1e3:g} ms as asked (--every 2 or more, "
                     "or --format mp4)")
    entry, variant = _entry(parser, args)
    from experiments.leaderboard.entries import TRACKS

    seed = TRACKS[args.track][2] if args.seed is None else args.seed
    name = re.sub(r"[^A-Za-z0-9_.-]+", "-", entry.removeprefix("user:")).strip("-")[-80:]
    stem = "_".join(p for p in (name, variant, args.track, f"seed{seed}") if p)
    cli.check_out_folder(parser, args.out, [f"{stem}.{args.format}"])
    return Settings(entry=entry, variant=variant, options=options, track=args.track,
                    seed=seed, steps=args.steps, every=args.every,
                    format=args.format, progress=args.progress, agent_dir=args.agents,
                    path=args.out / f"{stem}.{args.format}")


# ----------------------------------------------------------------------------- record
def record_episode(env, policy, seed: int, *, steps: int | None = None,
                   every: int = DEFAULT_EVERY, progress: bool = False):
    """Run one episode of ``policy`` on ``env`` (made with ``render_mode="rgb_array"``) with
    :func:`experiments.evaluation.run_episode` and draw every ``every``-th state with
    ``env.render()``, the last one too; returns ``(frames, record)``.  ``steps``: stop after
    that many steps; ``progress``: a bar of the steps on stderr.  Drawing reads the state
    only: the episode is the one run without frames."""
    import gymnasium as gym

    from experiments.evaluation import progress_bar, run_episode

    if getattr(env, "render_mode", None) != "rgb_array":
        raise ValueError(f"env must be made with render_mode='rgb_array', got "
                         f"{getattr(env, 'render_mode', None)!r}")
    frames: list[np.ndarray] = []
    length = getattr(env.unwrapped, "episode_steps", None)
    bar = progress_bar(min(steps or length or 0, length or steps or 0), "steps", progress)

    def callback(step: int, _diagnostics) -> None:
        if step % every == 0:  # the state the policy acts on at this step
            frames.append(env.render())
        bar.update()

    rollout = env if steps is None else gym.wrappers.TimeLimit(env, max_episode_steps=steps)
    try:
        record = run_episode(rollout, policy, seed=seed, callback=callback)
    finally:
        bar.close()
    if len(record.reward) % every == 0:
        frames.append(env.render())  # the last state
    return frames, record


def write_video(frames: list[np.ndarray], path: Path, fps: float, fmt: str) -> Path:
    """Write ``frames`` (uint8 (H, W, 3)) as a GIF (Pillow, one palette of
    :data:`GIF_COLOURS` colours, looping) or an MP4 (imageio's ffmpeg, H.264) played at
    ``fps`` frames per second; atomically (the file appears complete or not at all)."""
    from experiments.io import atomic_outputs

    if not frames:
        raise ValueError("frames: nothing to write")
    with atomic_outputs(path) as (tmp,):
        if fmt == "gif":
            from PIL import Image

            first = Image.fromarray(frames[0]).quantize(GIF_COLOURS)
            rest = [Image.fromarray(f).quantize(palette=first, dither=Image.Dither.NONE)
                    for f in frames[1:]]
            first.save(tmp, format="GIF", save_all=True, append_images=rest, loop=0,
                       duration=round(1000 / fps), optimize=False)
        elif fmt == "mp4":
            import imageio.v2 as imageio

            even = [f[: f.shape[0] // 2 * 2, : f.shape[1] // 2 * 2] for f in frames]  # H.264
            partial = tmp.with_name(tmp.name + ".mp4")  # ffmpeg picks the container by name
            try:
                with imageio.get_writer(partial, format="FFMPEG", fps=fps, codec="libx264",
                                        macro_block_size=1, pixelformat="yuv420p") as writer:
                    for frame in even:
                        writer.append_data(frame)
                os.replace(partial, tmp)
            finally:
                partial.unlink(missing_ok=True)
        else:
            raise ValueError(f"fmt must be one of {', '.join(FORMATS)}, got {fmt!r}")
    return path


def main(argv=None) -> int:
    """Record the episode and write it; returns the exit status."""
    settings = parse(argv)
    import gymnasium as gym

    import pkm_env  # noqa: F401  (registers the environments)
    from experiments.evaluation import episode_metrics
    from experiments.leaderboard.entries import TRACKS, make_policy
    from experiments.leaderboard.records import board_job

    env_id, kwargs, _ = TRACKS[settings.track]
    env = gym.make(env_id, render_mode="rgb_array", **kwargs)
    job = board_job(settings.entry, settings.variant, settings.track, settings.seed,
                    settings.options)
    cli.announce_compilation()
    policy = make_policy(job, env, settings.agent_dir)
    frames, record = record_episode(env, policy, settings.seed, steps=settings.steps,
                                    every=settings.every, progress=settings.progress)
    env.close()
    fps = env.metadata["render_fps"] / settings.every
    write_video(frames, settings.path, fps, settings.format)
    metrics = episode_metrics(record)
    rmse = ", ".join(f"{1e3 * v:.3f}" for v in metrics["rmse_true"])
    run = f"/{settings.variant}" if settings.variant else ""
    failed = f" (failed: {metrics['termination']})" if metrics["failed"] else ""
    print(f"{settings.entry}{run} on {settings.track}, seed {settings.seed}: "
          f"{metrics['length']} steps{failed}, true RMSE x, y, φ {rmse} mm, mm, mrad; "
          f"{len(frames)} frames at {fps:g} fps")
    cli.report_outputs([settings.path])
    return 0


if __name__ == "__main__":
    sys.exit(main())
