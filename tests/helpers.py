"""Test helpers: small synthetic ROS maps and racelines written to tmp folders, and one episode of an agent."""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np


def write_map(folder: Path, occupied: np.ndarray, resolution: float = 0.05, origin=(0.0, 0.0, 0.0),
              negate: int = 0, name: str = "map") -> Path:
    """Write a ROS map (pgm + yaml) whose occupied[row, col] has row 0 at the BOTTOM."""
    img = np.where(occupied, 0, 254).astype(np.uint8)[::-1]  # image row 0 is the top
    if negate:
        img = 255 - img
    cv2.imwrite(str(folder / f"{name}.pgm"), img)
    (folder / f"{name}.yaml").write_text(
        f"image: {name}.pgm\nresolution: {resolution}\norigin: [{origin[0]}, {origin[1]}, {origin[2]}]\n"
        f"negate: {negate}\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return folder / f"{name}.yaml"


def write_circle_track(folder: Path, radius: float = 4.0, width: float = 2.0, resolution: float = 0.05,
                       n: int = 200, ccw: bool = True) -> tuple[Path, Path]:
    """A ring track (map + raceline CSV in the x convention) centred at (6, 6)."""
    size = int(12 / resolution)
    c = (np.arange(size) + 0.5) * resolution
    X, Y = np.meshgrid(c, c)
    r = np.hypot(X - 6, Y - 6)
    occupied = (r < radius - width / 2) | (r > radius + width / 2)
    yaml_path = write_map(folder, occupied, resolution, name="ring")
    t = np.linspace(0, 2 * np.pi, n, endpoint=False) * (1 if ccw else -1)
    x, y = 6 + radius * np.cos(t), 6 + radius * np.sin(t)
    psi = t + (np.pi / 2 if ccw else -np.pi / 2)
    s = radius * np.abs(t)
    rows = np.column_stack([s, x, y, np.angle(np.exp(1j * psi)), np.full(n, 1 / radius), np.full(n, 2.0),
                            np.zeros(n)])
    csv = folder / "ring_raceline.csv"
    np.savetxt(csv, rows, delimiter="; ", fmt="%.7f", header="s_m; x_m; y_m; psi_rad; kappa_radpm; vx_mps; ax_mps2")
    return yaml_path, csv


def straight_path(heading=0.0, length=4.0, n=10, v=2.0, x0=-1.0, y0=0.0):
    """A straight controller path (n, 4) [x, y, v, theta] from (x0, y0) along `heading`."""
    s = np.linspace(0.0, length, n)
    return np.column_stack([x0 + s * math.cos(heading), y0 + s * math.sin(heading),
                            np.full(n, v), np.full(n, heading)])


def car_side_planner(tmp_path: Path, env, seed: int = 0):
    """The car-side Planner (pwl/ros/pipeline.py) of a random policy for `env`, through pwl.export and the numpy
    ONNX runtime, on skir's raceline."""
    import torch

    from agents.networks import Actor
    from agents.policy import save_policy
    from pwl.app.deploy import export as export_cli
    from pwl.core.track import load_waypoints
    from pwl.ros.pipeline import Planner
    from pwl.ros.policy import OnnxPolicy

    torch.manual_seed(seed)
    save_policy(tmp_path / "p.pt", Actor(env.obs_spec["obs_dim"], env.action_space.shape[0]), env.obs_spec, "bc")
    assert export_cli.main([str(tmp_path / "p.pt"), "-o", str(tmp_path / "p.onnx")]) == 0
    raceline = Path(__file__).resolve().parent.parent / "assets" / "tracks" / "skir" / "skir_raceline.csv"
    return Planner(OnnxPolicy(tmp_path / "p.onnx", runtime="numpy"), load_waypoints(raceline)[0])


def run_episode(env, agent, seed: int) -> dict:
    """One episode of `agent` in `env` from `seed` (the agent reset first); its episode_stats."""
    obs, _ = env.reset(seed=seed)
    agent.reset()
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(agent.act(obs))
        done = term or trunc
    return info["episode_stats"]
