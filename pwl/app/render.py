"""`python -m pwl.render results/<name>`: redraw the videos of a run offline from its steps CSVs."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import yaml
from tqdm import tqdm

from envs.render import Renderer
from pwl.core.track import Track
from envs.world import World
from pwl.app.evaluate import VideoWriter, save_snapshots, unflatten_row


def render_run(run_dir: Path, out_dir: Path | None = None, ppm: float | None = None) -> list[Path]:
    """One mp4 per `steps/<episode>.csv` of `run_dir`, written to `out_dir` (default run_dir/render)."""
    cfg_path = run_dir / "config.yaml"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{run_dir} has no config.yaml (not a pwl results folder)")
    cfg = yaml.safe_load(cfg_path.read_text())
    steps = sorted((run_dir / "steps").glob("*.csv"))
    if not steps:
        raise FileNotFoundError(f"{run_dir}/steps has no CSVs: run with eval.save_steps: true")
    tc = cfg["track"]
    raceline = tc.get("raceline_file") or tc.get("raceline")
    track = Track.load(map=tc.get("map"), raceline=raceline, centerline=tc.get("centerline"), name=tc.get("name"))
    env = cfg["env"]
    world = World([], lidar_beams=env["lidar_beams"], lidar_fov=np.radians(env["lidar_fov_deg"]),
                  lidar_range=env["lidar_range"], lidar_offset=env["lidar_offset"])
    renderer = Renderer(track, world.lidar, ppm=ppm or cfg.get("eval", {}).get("ppm", 30.0))
    out_dir = out_dir or run_dir / "render"
    written = []
    for csv in tqdm(steps, desc="render", unit="ep"):
        meta_path = csv.with_suffix(".json")
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        world.set_obstacles(np.array(meta.get("obstacles", []), dtype=float).reshape(-1, 2),
                            meta.get("obstacle_size", (0.35, 0.35)))
        corners = world.obstacle_corners()
        frames = [renderer.draw(unflatten_row(row), corners, rgb=False)
                  for row in pd.read_csv(csv).to_dict("records")]
        if not frames:
            continue
        h, w = frames[0].shape[:2]
        path = out_dir / f"episode_{csv.stem}.mp4"
        writer = VideoWriter(path, (w, h), env["planner_hz"])
        for f in frames:
            writer.add(f)
        writer.close()
        save_snapshots(frames, out_dir / "frames", f"ep{csv.stem}", cfg.get("eval", {}).get("frames", 3))
        written.append(path)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pwl.render", description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a results/<name> folder with steps/*.csv")
    parser.add_argument("-o", "--out", type=Path, default=None, help="output folder (default RUN/render)")
    parser.add_argument("--ppm", type=float, default=None, help="pixels per metre")
    args = parser.parse_args(argv)
    try:
        paths = render_run(args.run, args.out, args.ppm)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
