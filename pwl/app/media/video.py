"""Episode videos: frames drawn at a fixed fps from the recorded substeps, streamed to an H.264 mp4.

`VideoWriter` encodes H.264 (yuv420p, `+faststart`: plays in browsers) through PyAV's bundled
libx264; without it, OpenCV's MPEG-4 Part 2 (`mp4v`, not browser-playable) is used and a warning
is logged once. `EpisodeVideo` takes the planning steps one by one as the episode runs and writes
every video frame that falls inside that step right away (nothing is held), the car at the last
simulated substep at or before the frame's instant, the paths and the lidar of the planning step
in force. Snapshots (PNG) are redrawn from the per-step records (`draw_snapshots`), so a live run
and an offline re-render (`python -m pwl.render`) give identical pictures.
"""
from __future__ import annotations

import logging
import math
import os
from fractions import Fraction
from functools import partial
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from envs.render import Renderer
from envs.world import box_polygons
from pwl.core.interfaces import VehicleParams
from pwl.core.results import temp_path

log = logging.getLogger("pwl")
_warned: set[str] = set()


def _warn_once(key: str, message: str) -> None:
    if key not in _warned:
        _warned.add(key)
        log.warning(message)


class VideoWriter:
    """mp4 from BGR frames: H.264 through PyAV, or OpenCV mp4v as a fallback (logged once).

    `threads` = encoder threads. It is fixed (1 by default), never libx264's automatic choice: that
    depends on the CPUs a process may use, and with it the bytes of the mp4, so a sweep variant run
    by another worker or machine would write another file (measured: `taskset -c 0` changes them)."""

    def __init__(self, path: Path, size: tuple[int, int], fps: float, crf: int = 28, preset: str = "ultrafast",
                 threads: int = 1, backend: str | None = None):
        w, h = size
        if w % 2 or h % 2:
            raise ValueError(f"video frame size must be even for yuv420p, got {w}x{h}")
        if not (math.isfinite(fps) and fps > 0):  # else PyAV fails and OpenCV's fallback names the codec
            raise ValueError(f"video frame rate must be finite and > 0, got {fps}")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        # Encoded under a temporary name and renamed by `close`: a kill or a full disk mid-episode
        # never leaves an unplayable mp4 under the final name (clean_temp_files removes the rest).
        self.path, self.size, self.frames = path, (w, h), 0
        self._tmp = temp_path(path, keep_suffix=True)
        self.codec = None
        if backend in (None, "av"):
            try:
                self._open_av(fps, crf, preset, threads)
            except Exception as e:  # no PyAV, or no libx264 in its FFmpeg build
                if backend == "av":
                    raise
                _warn_once("av", f"H.264 through PyAV unavailable ({e}); writing OpenCV mp4v videos, "
                                 "which browsers do not play")
        if self.codec is None:
            self.writer = cv2.VideoWriter(str(self._tmp), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"mp4v"),
                                          float(fps), (w, h))
            if not self.writer.isOpened():
                raise RuntimeError(f"OpenCV cannot write {path} (mp4v codec unavailable)")
            self.codec = "mp4v"

    def _open_av(self, fps: float, crf: int, preset: str, threads: int) -> None:
        import av

        self.container = av.open(str(self._tmp), mode="w", format="mp4", options={"movflags": "+faststart"})
        try:
            stream = self.container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
            stream.width, stream.height = self.size
            stream.pix_fmt = "yuv420p"
            stream.options = {"crf": str(crf), "preset": preset}
            stream.codec_context.thread_count = max(int(threads), 1)
        except Exception:
            self.container.close()
            raise
        self.stream, self._av = stream, av
        self.codec = "h264"

    def add(self, bgr: np.ndarray) -> None:
        if bgr.shape[1::-1] != self.size:
            raise ValueError(f"frame is {bgr.shape[1]}x{bgr.shape[0]}, video is {self.size[0]}x{self.size[1]}")
        if self.codec == "h264":
            yuv = cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV_I420)  # faster than swscale's bgr24 -> yuv420p
            frame = self._av.VideoFrame.from_ndarray(yuv, format="yuv420p")
            frame.pts = self.frames
            self.container.mux(self.stream.encode(frame))
        else:
            self.writer.write(bgr)
        self.frames += 1

    def close(self) -> None:
        """Finish the file and give it its name."""
        try:
            if self.codec == "h264":
                self.container.mux(self.stream.encode(None))
                self.container.close()
            else:
                self.writer.release()
            os.replace(self._tmp, self.path)  # replaces a symbolic link, never writes through it
        except BaseException:
            self.discard()
            raise

    def discard(self) -> None:
        """Drop the video (an episode that failed): nothing under the final name."""
        try:
            if self.codec == "h264":
                self.container.close()
            elif self.codec is not None:
                self.writer.release()
        except Exception:  # noqa: BLE001 (the encoder's own error is already being raised)
            pass
        self._tmp.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:
            self.close()
        else:
            self.discard()


def pose_at(frame: dict[str, Any], k: int) -> tuple[float, float, float, float]:
    """(x, y, theta, v) `k` substeps into a planning step (0: the step's own pose)."""
    sub = frame.get("substeps")
    if k <= 0 or sub is None or not len(sub):
        return frame["x"], frame["y"], frame["theta"], frame.get("v", 0.0)
    return tuple(float(a) for a in sub[min(k, len(sub)) - 1])


def opponents_at(frame: dict[str, Any], k: int) -> np.ndarray | None:
    """The opponents (k, 7) `k` substeps into a planning step (None without opponents)."""
    opp = frame.get("opponents")
    sub = frame.get("opponent_substeps")
    if opp is None or k <= 0 or sub is None or not len(sub):
        return opp
    out = np.array(opp, dtype=float).reshape(-1, 7)
    out[:, :4] = np.asarray(sub, float)[min(k, len(sub)) - 1].reshape(-1, 4)
    return out


HOLD_S = 1.5  # a crash video ends on the marked collision for this long
HOLD_FRAMES_PER_STEP = 10  # the same, in frames of a video drawn one frame per planning step


class EpisodeVideo:
    """Streams one episode to `writer`: `add_step(frame)` per planning step, then `close()`.

    `fps=None` draws one frame per planning step (the old behaviour, also for records without
    substeps). Otherwise frame j shows the instant j / fps; an episode of T simulated seconds gives
    ceil(T * fps) frames. Only the trail (one point per planning step) grows with the episode."""

    def __init__(self, renderer: Renderer, writer: VideoWriter | None, obstacle_corners: np.ndarray,
                 vehicle: VehicleParams, dt: float, fps: float | None):
        if fps is not None and not (math.isfinite(fps) and fps > 0):  # an infinite fps never reaches a step's end
            raise ValueError(f"video frame rate must be finite and > 0, got {fps}")
        self.renderer, self.writer, self.corners, self.vehicle = renderer, writer, obstacle_corners, vehicle
        self.dt, self.fps = dt, fps
        renderer.new_episode()
        self.trail: list[tuple[float, float]] = []
        self.opponent_trails: list[list[tuple[float, float]]] = []
        self.frames = 0

    def _emit(self, img: np.ndarray) -> None:
        if self.writer is not None:
            self.writer.add(img)
        self.frames += 1

    def add_step(self, frame: dict[str, Any]) -> None:
        """The video frames of one planning step; a step that ended in a collision (`frame["collided"]`,
        as the step records hold it) ends on the car ringed and labelled, held for HOLD_S seconds."""
        self.trail.append((frame["x"], frame["y"]))
        opp = frame.get("opponents")
        if opp is not None:
            opp = np.asarray(opp, float).reshape(-1, 7)
            while len(self.opponent_trails) < len(opp):
                self.opponent_trails.append([])
            for tr, row in zip(self.opponent_trails, opp):
                tr.append((row[0], row[1]))
        trails = self.opponent_trails or None
        draw = partial(self.renderer.draw, opponent_trails=trails)
        corners = self.corners
        if "box_centres" in frame and len(corners):  # moving boxes: where they are at this step
            corners = box_polygons(frame["box_centres"], corners[0].max(axis=0) - corners[0].min(axis=0))
        if self.fps is None or "substeps" not in frame:
            img = draw(frame, corners, self.vehicle, rgb=False, trail=np.array(self.trail))
            self._emit(img)
            if frame.get("collided"):
                self._hold(self.renderer.collision_marker(img, frame), HOLD_FRAMES_PER_STEP)
            return
        t0, n = float(frame["t"]), len(frame["substeps"])
        t_end = t0 + n * self.dt
        trail = np.array(self.trail)
        while self.frames / self.fps < t_end - 1e-9:
            tau = self.frames / self.fps
            k = int(math.floor((tau - t0) / self.dt + 1e-9))
            x, y, th, v = pose_at(frame, k)
            here = np.vstack([trail, [(x, y)]])
            self._emit(draw(frame, corners, self.vehicle, rgb=False, pose=(x, y, th), trail=here, t=tau, v=v,
                            opponents=opponents_at(frame, k)))
        if frame.get("collided"):  # the pose of contact: the last substep
            x, y, th, v = (float(a) for a in frame["substeps"][-1])
            img = draw(frame, corners, self.vehicle, rgb=False, pose=(x, y, th),
                       trail=np.vstack([trail, [(x, y)]]), t=t_end, v=v, opponents=opponents_at(frame, n))
            self._hold(self.renderer.collision_marker(img, frame, pose=(x, y, th)), math.ceil(HOLD_S * self.fps))

    def _hold(self, img: np.ndarray, count: int) -> None:
        for _ in range(count):
            self._emit(img)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()

    def discard(self) -> None:
        """The episode failed: no video of it."""
        if self.writer is not None:
            self.writer.discard()


def snapshot_steps(n_steps: int, count: int) -> list[int]:
    """`count` evenly spaced planning steps of an episode of `n_steps` (the ends left out)."""
    if count <= 0 or n_steps <= 0:
        return []
    if count >= n_steps:
        return list(range(n_steps))
    return sorted(set(np.linspace(0, n_steps - 1, count + 2).round().astype(int)[1:-1].tolist()))


def draw_snapshots(renderer: Renderer, frames: Sequence[dict[str, Any]], obstacle_corners: np.ndarray,
                   vehicle: VehicleParams, folder: Path, prefix: str, count: int) -> list[Path]:
    """`count` PNGs drawn from the records: the collision if the episode ended in one
    (`<prefix>_stepNNNN_collision.png`, the car ringed), the step where the car came closest to a box
    (`<prefix>_stepNNNN_closest.png`), then evenly spaced planning steps (`<prefix>_stepNNNN.png`) for
    the rest; the first two are what a reader looks for, so they come first."""
    if count <= 0 or not frames:
        return []
    from pwl.app.results.lap import closest_approach  # the lap module draws on the same records

    picks: dict[int, str] = {}
    if frames[-1].get("collided"):
        picks[len(frames) - 1] = "_collision"
    closest = closest_approach(list(frames), obstacle_corners, vehicle)
    if closest is not None:
        picks.setdefault(closest, "_closest")
    picks = dict(list(picks.items())[:count])
    for k in snapshot_steps(len(frames), count - len(picks)):
        picks.setdefault(k, "")
    folder.mkdir(parents=True, exist_ok=True)
    renderer.new_episode()
    trail = np.array([(f["x"], f["y"]) for f in frames])
    out = []
    for k, tag in sorted(picks.items(), key=lambda kv: (kv[1] == "", kv[0])):
        img = renderer.draw(frames[k], obstacle_corners, vehicle, rgb=False, trail=trail[:k + 1])
        if tag == "_collision":
            img = renderer.collision_marker(img, frames[k])
        p = folder / f"{prefix}_step{k:04d}{tag}.png"
        cv2.imwrite(str(p), img)
        out.append(p)
    return out


def write_gif(frames_bgr, path: Path, fps: float) -> Path:
    """An animated GIF (Pillow, adaptive palette) from BGR frames; for README figures."""
    from PIL import Image

    images = [Image.fromarray(f[..., ::-1]).convert("P", palette=Image.Palette.ADAPTIVE, colors=64)
              for f in frames_bgr]
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=0,
                   optimize=True)
    return path


def bench_render(frames_n: int = 300, size: tuple[int, int] = (1280, 720)) -> dict[str, float]:
    """Drawing + H.264 encoding frames per CPU second of the follow view at `size` on skir (4 boxes,
    lidar, paths, inset), one encoder thread, frames streamed as in an eval episode."""
    import tempfile
    import time

    from envs.path_env import PathPlanningEnv

    env = PathPlanningEnv({"obstacles": {"layout": "4obs"}})
    env.record_frames = True
    env.reset(seed=0)
    steps = []
    per_step = env.substeps * env.cfg.env.dt * 30.0  # video frames per planning step at 30 fps
    while len(steps) * per_step < frames_n:
        _, _, term, trunc, _ = env.step(np.zeros(env.action_space.shape))
        steps.append(env.frame_data())
        if term or trunc:
            break
    renderer = Renderer(env.track, env.world.lidar, ppm=30.0, view="follow", max_frame=size)
    with tempfile.TemporaryDirectory() as tmp:
        writer = VideoWriter(Path(tmp) / "bench.mp4", renderer.size, 30.0, threads=1)
        video = EpisodeVideo(renderer, writer, env.world.obstacle_corners(), env.vehicle, env.cfg.env.dt, 30.0)
        t0 = time.process_time()  # CPU time of this (single-threaded) process: robust to other load
        for f in steps:
            video.add_step(f)
        video.close()
        cpu = time.process_time() - t0
    return {f"render_fps_{size[0]}x{size[1]}": video.frames / cpu}
