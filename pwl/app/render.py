"""`python -m pwl.render results/<name>`: redraw the videos of a run offline from its steps files.

    python -m pwl.render results/quickstart                        # as the run's eval section says
    python -m pwl.render results/big --view follow --fps 30 --max-frame 1280 720 --ppm 30
    python -m pwl.render results/quickstart --gif --clip 2 8 --fps 10 --ppm 15   # a small README GIF

Reads `steps/<episode>.npz` (written with `eval.save_steps: true`); nothing is re-simulated.
"""
from __future__ import annotations

import logging
import sys
from pathlib import Path

from tqdm import tqdm

from envs.render import VIEWS, Renderer
from pwl.app.errors import error_types, report
from pwl.app.steps import load_steps, open_run
from pwl.app.video import EpisodeVideo, VideoWriter, draw_snapshots, write_gif
from pwl.core.cli import Parser

log = logging.getLogger("pwl")


class _Frames:
    """A stand-in writer that keeps frames (GIFs only: they are short and small)."""

    def __init__(self):
        self.frames = []

    def add(self, img):
        self.frames.append(img)

    def close(self):
        pass


def render_run(run_dir: Path, out_dir: Path | None = None, ppm: float | None = None, view: str | None = None,
               fps: float | None = -1.0, max_frame: tuple[int, int] | None = None, episodes: list[int] | None = None,
               gif: bool = False, clip: tuple[float, float] | None = None) -> list[Path]:
    """One mp4 (or GIF) per `steps/<episode>.npz` of `run_dir`, written to `out_dir` (default run_dir/render).

    Unset options come from the run's `eval` section (`fps=-1` means unset; `None` = one frame per
    planning step). `clip` = (start, end) simulated seconds to keep (GIF only)."""
    run = open_run(run_dir)
    files = sorted((run_dir / "steps").glob("*.npz"))
    if episodes is not None:
        files = [f for f in files if f.stem.isdigit() and int(f.stem) in episodes]
    if not files:
        old = " (its steps/*.csv are the old format: re-run the eval, it is deterministic)" if any(
            (run_dir / "steps").glob("*.csv")) else ""
        raise FileNotFoundError(f"{run_dir}/steps has no episode .npz files: run with eval.save_steps: true{old}")
    ev = run.cfg.get("eval", {})
    fps = ev.get("fps", 30.0) if fps is not None and fps < 0 else fps
    renderers: dict[str, Renderer] = {}  # one per track (a pool run visits several)
    out_dir = out_dir or run_dir / "render"
    rate = fps or run.cfg["env"]["planner_hz"]
    written = []
    for path in tqdm(files, desc="render", unit="ep", disable=len(files) < 2):
        rec = load_steps(path)
        track = run.track_for(rec.meta.get("track"))
        if track.name not in renderers:
            renderers[track.name] = Renderer(track, run.lidar, ppm=ppm or ev.get("ppm", 30.0), view=view or ev.get("view"),
                                             max_frame=tuple(max_frame or ev.get("max_frame", (1280, 720))))
        renderer = renderers[track.name]
        run.world.set_obstacles(rec.obstacles, rec.obstacle_size)
        corners = run.world.obstacle_corners()
        frames = rec.frames
        if not frames:
            continue
        dt = rec.meta.get("dt", run.cfg["env"]["dt"])
        target = out_dir / f"episode_{path.stem}.{'gif' if gif else 'mp4'}"
        writer = _Frames() if gif else VideoWriter(target, renderer.size, rate)
        video = EpisodeVideo(renderer, writer, corners, run.vehicle, dt, fps)
        for f in frames:
            video.add_step(f)
        video.close()
        if gif:
            first, last = (0, len(writer.frames)) if clip is None else (int(clip[0] * rate), int(clip[1] * rate))
            if not writer.frames[first:last]:
                raise ValueError(f"--clip {clip[0]} {clip[1]}: no frames in that window")
            write_gif(writer.frames[first:last], target, rate)
        draw_snapshots(renderer, frames, corners, run.vehicle, out_dir / "frames", f"ep{path.stem}",
                       ev.get("frames", 3))
        written.append(target)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m pwl.render", description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a results/<name> folder with steps/*.npz")
    parser.add_argument("-o", "--out", type=Path, default=None, help="output folder (default RUN/render)")
    parser.add_argument("--view", choices=VIEWS, default=None, help="default: the run's eval.view (auto)")
    parser.add_argument("--ppm", type=float, default=None, help="pixels per metre")
    parser.add_argument("--fps", type=float, default=-1.0, help="video frame rate; 0: one frame per planning step")
    parser.add_argument("--max-frame", type=int, nargs=2, metavar=("W", "H"), default=None,
                        help="frame size cap in pixels (default 1280 720)")
    parser.add_argument("--episodes", type=int, nargs="*", default=None, help="only these episode numbers")
    parser.add_argument("--gif", action="store_true", help="animated GIFs instead of mp4s")
    parser.add_argument("--clip", type=float, nargs=2, metavar=("START", "END"), default=None,
                        help="simulated seconds to keep (with --gif)")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an input error")
    args = parser.parse_args(argv)
    fps = None if args.fps == 0 else args.fps
    try:
        if args.ppm is not None and args.ppm <= 0:
            raise ValueError(f"--ppm must be > 0, got {args.ppm}")
        if fps is not None and fps < 0 and args.fps != -1.0:
            raise ValueError(f"--fps must be >= 0, got {args.fps}")
        if args.max_frame is not None and min(args.max_frame) < 64:
            raise ValueError(f"--max-frame must be at least 64 64, got {args.max_frame}")
        paths = render_run(args.run, args.out, args.ppm, args.view, fps, args.max_frame, args.episodes, args.gif,
                           args.clip)
    except (*error_types(), KeyError, ValueError) as e:  # bad input: one line, exit 2 (pwl/app/errors.py)
        if args.debug:
            raise
        return report(e)
    for p in paths:
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
