"""The observation vector's layout: how many entries each component adds and where it sits.

One table for every reader of an observation: the env (envs/observations.py `component_size`, from its
config), the lattice planner and the networks (agents/lattice.py `observation_slices`, from a run's obs
spec) and an exported policy's metadata (pwl/ros/policy.py `observation_layout`). The components
themselves are envs/observations.py's; a new one adds its size here.
"""
from __future__ import annotations

from typing import Any

from pwl.core.errors import UserError

OBJECT_FEATURES = ("present", "s", "l", "vs", "vl", "moving")  # per moving_objects slot (pwl/core/perception.py)


class ObsSpecError(UserError):
    """An obs spec's components cannot be laid out (an unknown one, or a depth missing)."""


def component_sizes(lidar_beams: int, horizon: int, lidar_history: int = 1, moving_objects: int = 3) -> dict[str, int]:
    """{component: entries} for every component, at these settings."""
    return {"lidar": int(lidar_beams), "horizon_path": 2 * int(horizon), "pose": 2, "prev_offsets": int(horizon),
            "lidar_history": int(lidar_history) * int(lidar_beams), "ego_speed": 1,
            "moving_objects": len(OBJECT_FEATURES) * int(moving_objects)}


def spec_layout(spec: dict[str, Any]) -> list[tuple[str, int, int]]:
    """[(component, start, size), ...] of an obs spec's observation, in order.

    A spec with `lidar_history` in its observation records its depth (`lidar_history: k`); `moving_objects`
    defaults to 3 slots, as env.moving_objects (specs written before the key existed)."""
    names = list(spec["observation"])
    if "lidar_history" in names and "lidar_history" not in spec:
        raise ObsSpecError("observation component lidar_history without its depth (lidar_history: k) in the obs spec")
    sizes = component_sizes(spec["lidar_beams"], spec["horizon"], spec.get("lidar_history", 1),
                            spec.get("moving_objects", 3))
    out, start = [], 0
    for name in names:
        if name not in sizes:
            raise ObsSpecError(f"unknown observation component {name!r} (known: {', '.join(sizes)})")
        out.append((name, start, sizes[name]))
        start += sizes[name]
    return out
