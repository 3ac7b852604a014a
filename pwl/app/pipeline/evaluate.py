"""Stage `eval`: run N seeded episodes of an agent + controller, write episodes.csv, steps, video.

Per-step records go to one typed `steps/<episode>.npz` each (pwl/app/results/steps.py: arrays keyed by
name, substep poses, the obstacles and metadata inside), so `python -m pwl.render` can redraw
everything offline. Videos stream to the encoder while the episode runs (pwl/app/media/video.py).
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from envs.path_env import PathPlanningEnv
from envs.render import Renderer
from pwl.app.pipeline.config import needs_checkpoint
from pwl.app.pipeline.tracks import eval_env_config
from pwl.core import registry
from pwl.core.interfaces import Agent
from pwl.core.results import CsvLog
from pwl.app.results.steps import StepRecorder
from pwl.app.media.video import EpisodeVideo, VideoWriter, draw_snapshots

EPISODE_COLUMNS = ["episode", "seed", "track", "controller", "agent", "obstacles", "lap_completed", "collided",
                   "lap_time_s", "progress", "mean_cte_m", "max_cte_m", "mean_abs_offset_m", "min_clearance_m",
                   "steps", "sim_time_s", "return", "mean_offset_d2_m"]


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
    if ckpt is not None and needs_checkpoint(exp.agent.name):
        params = {**params, "checkpoint": Path(ckpt)}
        if exp.agent.allow_model_mismatch:
            params["allow_model_mismatch"] = True
    return registry.make("agent", exp.agent.name, obs_spec=env.obs_spec, action_dim=env.action_space.shape[0],
                         **params)


def _clear_previous(out_dir: Path) -> None:
    """Remove the per-episode outputs of an earlier eval in the same folder (no stale episodes)."""
    for pattern in ("steps/*.npz", "steps/*.csv", "steps/*.json", "episode_*.mp4", "frames/*.png"):
        for p in out_dir.glob(pattern):
            p.unlink()


def make_renderer(env: PathPlanningEnv, ev) -> Renderer:
    """The eval section's renderer (view, ppm, frame cap) for `env`'s track and lidar."""
    return Renderer(env.track, env.world.lidar, ppm=ev.ppm, view=ev.view, max_frame=tuple(ev.max_frame))


def evaluate(exp, env: PathPlanningEnv, agent: Agent, out_dir: Path) -> list[dict[str, Any]]:
    """Run `exp.eval.episodes` episodes, writing episodes.csv (+ steps, video, frames)."""
    ev = exp.eval
    seed0 = exp.eval_seed0
    record = ev.save_steps or (ev.video and ev.video_episodes > 0)
    env.record_frames = record
    renderers: dict[str, Renderer] = {}  # per track: a pool draws one per episode
    dt, fps = env.cfg.env.dt, ev.fps
    _clear_previous(out_dir)
    rows = []
    with CsvLog(out_dir / "episodes.csv") as log:
        bar = tqdm(range(ev.episodes), desc=f"eval {exp.name}", unit="ep",
                   disable=None if ev.progress_bar else True,  # None: off unless stderr is a terminal
                   dynamic_ncols=True)
        for ep in bar:
            seed = seed0 + ep
            recorder = StepRecorder() if record else None
            want_video = ev.video and ep < ev.video_episodes
            video: list[EpisodeVideo] = []  # opened at the first step (the obstacles are placed by reset)

            def on_step(frame, reward, info):
                frame = recorder.add(frame, reward, info)  # with `collided`: a crash video ends marked
                if want_video:
                    if not video:
                        if env.track.name not in renderers:
                            renderers[env.track.name] = make_renderer(env, ev)
                        renderer = renderers[env.track.name]
                        writer = VideoWriter(out_dir / f"episode_{ep:03d}.mp4", renderer.size,
                                             fps or env.cfg.env.planner_hz)
                        video.append(EpisodeVideo(renderer, writer, env.world.obstacle_corners(), env.vehicle,
                                                  dt, fps))
                    video[0].add_step(frame)

            try:
                stats, reset_info = run_episode(env, agent, seed, ev.deterministic, on_step if record else None)
            except BaseException:
                for v in video:
                    v.discard()  # nothing half-encoded under the video's name
                raise
            for v in video:
                v.close()
            if ev.save_steps:
                recorder.save(out_dir / "steps" / f"{ep:03d}.npz", reset_info["obstacles"], env.world.obstacle_size,
                              episode=ep, seed=seed, track=env.track.name, dt=dt, planner_hz=env.cfg.env.planner_hz,
                              **({"randomize": reset_info["randomize"]} if "randomize" in reset_info else {}))
            if want_video and ep == 0 and video:
                draw_snapshots(video[0].renderer, recorder.frames, env.world.obstacle_corners(), env.vehicle,
                               out_dir / "frames", f"ep{ep:03d}", ev.frames)
            row = {"episode": ep, "seed": seed, "track": env.track.name, "controller": exp.controller.name,
                   "agent": exp.agent.name, "obstacles": exp.obstacles.layout if exp.obstacles.layout != "random"
                   else f"random{len(reset_info['obstacles'])}", **stats,
                   **{f"agent_{k}": v for k, v in getattr(agent, "stats", {}).items()},  # the agent's counters
                   **{f"dr_{k}": v for k, v in reset_info.get("randomize", {}).items()}}  # env.randomize's draws
            if log.columns is None:
                log.columns = EPISODE_COLUMNS + [k for k in row if k not in EPISODE_COLUMNS]
            log.write({k: v for k, v in row.items() if k in log.columns})
            rows.append(row)
            laps = sum(r["lap_completed"] for r in rows)
            bar.set_postfix(laps=f"{laps}/{len(rows)}", cte=f"{np.mean([r['mean_cte_m'] for r in rows]):.3f}")
    warn_fallbacks(exp.controller.name, rows)
    return rows


def warn_fallbacks(controller: str, rows: list[dict]) -> None:
    """A warning when the controller's solver fell back (kept its last plan) on more than a tenth of
    its solves (`controller_<x>_fallbacks` / `controller_<x>_solves` in episodes.csv): a controller
    that never solves drives nowhere, and the episodes alone read as a slow or timid car."""
    for key in {k for r in rows for k in r if k.startswith("controller_") and k.endswith("_fallbacks")}:
        solves = sum(r.get(key.removesuffix("_fallbacks") + "_solves", 0) for r in rows)
        fallbacks = sum(r[key] for r in rows)
        if solves and fallbacks > 0.1 * solves:
            logging.getLogger("pwl").warning(
                f"controller {controller}: {fallbacks} of {solves} solves fell back to the last plan "
                f"({100 * fallbacks / solves:.0f} %; the solver did not converge): check its horizon, dt and "
                "iteration limit (controller.*)")


def eval_track_sets(exp, ctx, agent) -> None:
    """Stage eval's extra track sets (`eval.tracks`): each into <output>/eval_<name>/episodes.csv."""
    for name in exp.eval.tracks:
        env = PathPlanningEnv(eval_env_config(exp, name, ctx.raceline))
        rows = evaluate(exp, env, agent, ctx.out_dir / f"eval_{name}")
        laps = sum(r["lap_completed"] for r in rows)
        cte = float(np.mean([r["mean_cte_m"] for r in rows]))
        logging.getLogger("pwl").info(f"eval {name}: {laps}/{len(rows)} laps, mean CTE {cte:.4f} m on "
                                      f"{len(env.tracks)} track(s) -> {ctx.out_dir / f'eval_{name}' / 'episodes.csv'}")
        env.close()
