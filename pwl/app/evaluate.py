"""Stage `eval`: run N seeded episodes of an agent + controller, write episodes.csv, steps, video.

Per-step frames are flattened into `steps/<episode>.csv` (with the episode's obstacles in
`steps/<episode>.json`) so `python -m pwl.render` can redraw everything offline.
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from envs.path_env import PathPlanningEnv
from envs.render import Renderer
from pwl.core import registry
from pwl.core.interfaces import Agent
from pwl.core.results import CsvLog

EPISODE_COLUMNS = ["episode", "seed", "track", "controller", "agent", "obstacles", "lap_completed", "collided",
                   "lap_time_s", "progress", "mean_cte_m", "max_cte_m", "mean_abs_offset_m", "min_clearance_m",
                   "steps", "sim_time_s", "return"]


def flatten_frame(frame: dict[str, Any], reward: float, info: dict[str, Any]) -> dict[str, Any]:
    """One steps-CSV row from an env frame: scalars as they are, arrays as name_i / name_x_i columns."""
    row: dict[str, Any] = {}
    for key, value in frame.items():
        arr = np.asarray(value, dtype=float)
        if arr.ndim == 0:
            row[key] = float(arr)
        elif arr.ndim == 1 and key in ("lookahead_point",):
            row[f"{key}_x"], row[f"{key}_y"] = float(arr[0]), float(arr[1])
        elif arr.ndim == 1:
            row.update({f"{key}_{i}": float(v) for i, v in enumerate(arr)})
        else:
            row.update({f"{key}_x_{i}": float(p[0]) for i, p in enumerate(arr)})
            row.update({f"{key}_y_{i}": float(p[1]) for i, p in enumerate(arr)})
    row["reward"] = reward
    row["cte"] = info.get("cte", math.nan)
    row["collided"] = bool(info.get("collided", False))
    return row


_POINTS = re.compile(r"^(.+)_([xy])_(\d+)$")  # 2-D arrays: name_x_i, name_y_i
_VECTOR = re.compile(r"^(.+)_(\d+)$")  # 1-D arrays: name_i
_POINT = re.compile(r"^(lookahead_point)_([xy])$")


def unflatten_row(row: dict[str, Any]) -> dict[str, Any]:
    """Inverse of `flatten_frame`: arrays regrouped by column name, blank cells dropped."""
    frame: dict[str, Any] = {}
    points: dict[str, dict[int, list[float]]] = {}
    vectors: dict[str, dict[int, float]] = {}
    for col, value in row.items():
        if value is None or value == "" or (isinstance(value, float) and math.isnan(value)):
            continue
        if m := _POINTS.match(col):
            points.setdefault(m[1], {}).setdefault(int(m[3]), [math.nan, math.nan])["xy".index(m[2])] = float(value)
        elif m := _POINT.match(col):
            points.setdefault(m[1], {}).setdefault(0, [math.nan, math.nan])["xy".index(m[2])] = float(value)
        elif m := _VECTOR.match(col):
            vectors.setdefault(m[1], {})[int(m[2])] = float(value)
        else:
            frame[col] = value
    for name, values in vectors.items():
        frame[name] = np.array([values[i] for i in sorted(values)])
    for name, values in points.items():
        arr = np.array([values[i] for i in sorted(values)])
        frame[name] = arr[0] if name == "lookahead_point" else arr
    return frame


class VideoWriter:
    """mp4 from BGR frames with OpenCV (mp4v), plus a few PNG snapshots."""

    def __init__(self, path: Path, size: tuple[int, int], fps: float):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), size)
        if not self.writer.isOpened():
            raise RuntimeError(f"OpenCV cannot write {path} (mp4v codec unavailable)")

    def add(self, bgr: np.ndarray) -> None:
        self.writer.write(bgr)

    def close(self) -> None:
        self.writer.release()


def save_snapshots(frames: list[np.ndarray], folder: Path, prefix: str, count: int) -> list[Path]:
    """`count` evenly spaced frames as PNGs."""
    if count <= 0 or not frames:
        return []
    folder.mkdir(parents=True, exist_ok=True)
    picks = np.unique(np.linspace(0, len(frames) - 1, count + 2).round().astype(int)[1:-1]) if count < len(
        frames) else np.arange(len(frames))
    out = []
    for k in picks:
        p = folder / f"{prefix}_step{k:04d}.png"
        cv2.imwrite(str(p), frames[k])
        out.append(p)
    return out


def run_episode(env: PathPlanningEnv, agent: Agent, seed: int, deterministic: bool = True,
                on_step=None) -> tuple[dict[str, Any], dict[str, Any]]:
    """One episode; returns (episode stats + return, reset info). `on_step(frame, reward, info)`."""
    obs, reset_info = env.reset(seed=seed)
    agent.reset()
    total, done = 0.0, False
    while not done:
        action = agent.act(obs, deterministic=deterministic)
        obs, reward, terminated, truncated, info = env.step(action)
        total += reward
        done = terminated or truncated
        if on_step is not None:
            on_step(env.frame_data(), reward, info)
    stats = dict(info["episode_stats"])
    stats["return"] = total
    return stats, reset_info


def build_agent(exp, env: PathPlanningEnv, checkpoint: Path | None = None) -> Agent:
    """The experiment's agent for `env` (a checkpoint from an earlier stage overrides the file's)."""
    params = exp.agent.params
    ckpt = checkpoint or exp.agent.checkpoint
    if ckpt is not None and exp.agent.name != "zero":
        params = {**params, "checkpoint": Path(ckpt)}
    return registry.make("agent", exp.agent.name, obs_spec=env.obs_spec, action_dim=env.action_space.shape[0],
                         **params)


def _clear_previous(out_dir: Path) -> None:
    """Remove the per-episode outputs of an earlier eval in the same folder (no stale episodes)."""
    for pattern in ("steps/*.csv", "steps/*.json", "episode_*.mp4", "frames/*.png"):
        for p in out_dir.glob(pattern):
            p.unlink()


def evaluate(exp, env: PathPlanningEnv, agent: Agent, out_dir: Path) -> list[dict[str, Any]]:
    """Run `exp.eval.episodes` episodes, writing episodes.csv (+ steps, video, frames)."""
    ev = exp.eval
    seed0 = ev.seed if ev.seed is not None else exp.seed + 1_000_000
    record = ev.save_steps or (ev.video and ev.video_episodes > 0)
    env.record_frames = record
    renderer = Renderer(env.track, env.world.lidar, ppm=ev.ppm) if ev.video and ev.video_episodes > 0 else None
    _clear_previous(out_dir)
    rows = []
    layout = exp.obstacles.layout if exp.obstacles.layout != "random" else f"random{exp.obstacles.count}"
    with CsvLog(out_dir / "episodes.csv") as log:
        bar = tqdm(range(ev.episodes), desc=f"eval {exp.name}", unit="ep", disable=not ev.progress_bar,
                   dynamic_ncols=True)
        for ep in bar:
            seed = seed0 + ep
            steps_log = CsvLog(out_dir / "steps" / f"{ep:03d}.csv") if ev.save_steps else None
            video_frames: list[np.ndarray] = []
            want_video = renderer is not None and ep < ev.video_episodes

            def on_step(frame, reward, info):
                if steps_log is not None:
                    steps_log.write(flatten_frame(frame, reward, info))
                if want_video:
                    video_frames.append(renderer.draw(frame, env.world.obstacle_corners(), env.vehicle, rgb=False))

            stats, reset_info = run_episode(env, agent, seed, ev.deterministic, on_step if record else None)
            if steps_log is not None:
                steps_log.close()
                meta = {"episode": ep, "seed": seed, "obstacles": reset_info["obstacles"].tolist(),
                        "obstacle_size": list(env.world.obstacle_size)}
                (out_dir / "steps" / f"{ep:03d}.json").write_text(json.dumps(meta))
            if want_video and video_frames:
                h, w = video_frames[0].shape[:2]
                writer = VideoWriter(out_dir / f"episode_{ep:03d}.mp4", (w, h), env.cfg.env.planner_hz)
                for f in video_frames:
                    writer.add(f)
                writer.close()
                if ep == 0:
                    save_snapshots(video_frames, out_dir / "frames", f"ep{ep:03d}", ev.frames)
            row = {"episode": ep, "seed": seed, "track": env.track.name, "controller": exp.controller.name,
                   "agent": exp.agent.name, "obstacles": layout, **stats}
            if log.columns is None:
                log.columns = EPISODE_COLUMNS + [k for k in row if k not in EPISODE_COLUMNS]
            log.write({k: v for k, v in row.items() if k in log.columns})
            rows.append(row)
            laps = sum(r["lap_completed"] for r in rows)
            bar.set_postfix(laps=f"{laps}/{len(rows)}", cte=f"{np.mean([r['mean_cte_m'] for r in rows]):.3f}")
    return rows
