"""Observation components, each defined once: its size, its bounds and its value (HighwayEnv-style).

`env.observation: [lidar, horizon_path, pose]` names components in order; the env's observation
space and every observation are the concatenation of theirs. A new component is a subclass
registered in `COMPONENTS`. Policies that should generalise to layouts and tracks they never saw
use `[lidar, horizon_path]` (what the car senses, where it is asked to go; docs/design.md).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

import numpy as np

from pwl.core.obs_layout import component_sizes

if TYPE_CHECKING:  # pragma: no cover
    from envs.path_env import PathPlanningEnv


class Component:
    """One part of the observation vector."""

    name: ClassVar[str]

    def __init__(self, env: "PathPlanningEnv"):
        self.env = env

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high), each of the component's size."""
        raise NotImplementedError

    def value(self) -> np.ndarray:
        """The component at the env's current state (after the horizon path was cut)."""
        raise NotImplementedError


class Lidar(Component):
    """Ranges of the lidar beams [m], beam i at -fov/2 + i * fov/(n-1) from the car's heading."""

    name = "lidar"

    def bounds(self):
        cfg = self.env.cfg.env
        return np.zeros(cfg.lidar_beams), np.full(cfg.lidar_beams, cfg.lidar_range)

    def value(self):
        return self.env.policy_scan()


class HorizonPath(Component):
    """The horizon path t_h in the car frame, (x, y) x H, flattened point by point."""

    name = "horizon_path"

    def bounds(self):
        env, cfg = self.env, self.env.cfg.env
        reach = env.reference_speed_max * cfg.predict_time + 10.0
        return np.full(2 * cfg.horizon, -reach), np.full(2 * cfg.horizon, reach)

    def value(self):
        return self.env.local_horizon_path.ravel()


class Pose(Component):
    """The rear axle's world position (x, y): lets a policy memorise a fixed layout, nothing more."""

    name = "pose"

    def bounds(self):
        boxes = []
        for track in self.env.tracks:  # a pool: the union of its tracks
            if track.occupancy is not None:
                boxes.append(track.occupancy.extent)
            else:
                wp = track.waypoints[:, :2]
                boxes.append((*(wp.min(0) - 10), *(wp.max(0) + 10)))
        lo, hi = np.min(boxes, axis=0)[:2], np.max(boxes, axis=0)[2:]
        return lo - 5.0, hi + 5.0

    def value(self):
        return np.array([self.env.model.x, self.env.model.y])


class PrevOffsets(Component):
    """The offsets of the previous planning step [m] (zeros after a reset): the plan being followed.

    A classic planner keeps its previous plan (agents/lattice.py: consistency, no side switching
    mid-pass); a policy that imitates it sees that memory only through this component."""

    name = "prev_offsets"

    def bounds(self):
        cfg = self.env.cfg.env
        return np.full(cfg.horizon, -cfg.max_offset), np.full(cfg.horizon, cfg.max_offset)

    def value(self):
        return self.env.last_offsets


class LidarHistory(Component):
    """The last k scans at the planning rate (`env.lidar_history: k`), newest first: [S_t, S_t-1, ...,
    S_t-k+1], k x lidar_beams ranges [m]; after a reset every slot holds the first scan. k = 1 is `lidar`.

    The history lives here, not in the env: a step is a call at a new `env._steps` (a repeated call in
    the same step returns the same values, a call at step 0 refills)."""

    name = "lidar_history"

    def __init__(self, env: "PathPlanningEnv"):
        super().__init__(env)
        self.k = int(env.cfg.env.lidar_history)
        self._scans: np.ndarray | None = None  # (k, beams), newest first
        self._step = -1

    def bounds(self):
        cfg = self.env.cfg.env
        return np.zeros(self.k * cfg.lidar_beams), np.full(self.k * cfg.lidar_beams, cfg.lidar_range)

    def value(self):
        step = self.env._steps
        if step != self._step or self._scans is None:
            scan = np.array(self.env.policy_scan(), dtype=float)  # a copy: the lidar may reuse its buffer
            if step == 0 or self._scans is None:
                self._scans = np.repeat(scan[None], self.k, axis=0)
            else:
                self._scans = np.concatenate([scan[None], self._scans[:-1]])
            self._step = step
        return self._scans.ravel()


class EgoSpeed(Component):
    """The car's own speed [m/s] (what its wheel odometry measures): a planner that decides its speed
    (env.action: offsets_speed) or follows moving objects needs it (agents/tracking.py)."""

    name = "ego_speed"

    def bounds(self):
        veh = self.env.cfg.env.vehicle
        return np.array([veh.v_min]), np.array([veh.v_max])

    def value(self):
        return np.array([self.env.model.v])


class MovingObjects(Component):
    """The scan's obstacle clusters, tracked across planning steps (pwl/core/perception.py, the lattice planner's
    own perception): `env.moving_objects` slots, nearest first, each [present, s, l, vs, vl, moving] in the
    horizon path's frame (s along it from the car, l to its left [m]; their rates [m/s]). Computed from the
    policy's scan, the horizon path and the car's own speed: nothing a car does not sense. A step is a call at a
    new `env._steps` (as `lidar_history`); step 0 starts the tracks afresh."""

    name = "moving_objects"

    def __init__(self, env: "PathPlanningEnv"):
        super().__init__(env)
        from pwl.core.perception import ObjectFeatures

        c = env.cfg.env
        self.features = ObjectFeatures(c.lidar_beams, np.radians(c.lidar_fov_deg), c.lidar_range, c.lidar_offset,
                                       c.planner_hz, c.moving_objects)
        self._step = -1
        self._value = np.zeros(self.features.size)

    def bounds(self):
        c = self.env.cfg.env
        per = np.array([1.0, c.lidar_range, c.lidar_range, 20.0, 20.0, 1.0])
        lo = np.tile(per * np.array([0, -1, -1, -1, -1, 0]), c.moving_objects)
        return lo, np.tile(per, c.moving_objects)

    def value(self):
        env = self.env
        step = env._steps
        if step != self._step:
            if step == 0:
                self.features.reset()
            # from the values the policy sees (float32), so that the car side computes the same to the last bit
            f32 = np.float32
            self._value = self.features(np.asarray(env.policy_scan(), f32), env.local_horizon_path.astype(f32),
                                        float(f32(env.model.v)))
            self._step = step
        return self._value


def component_size(name: str, env_cfg) -> int:
    """How many entries component `name` adds to the observation under an env config (no env needed)."""
    c = env_cfg
    return component_sizes(c.lidar_beams, c.horizon, c.lidar_history, c.moving_objects)[name]


COMPONENTS: dict[str, type[Component]] = {c.name: c for c in (Lidar, HorizonPath, Pose, PrevOffsets, LidarHistory,
                                                               EgoSpeed, MovingObjects)}


class Observation:
    """The configured components in order: the Box space and the concatenated values."""

    def __init__(self, env: "PathPlanningEnv", names: list[str]):
        self.components = [COMPONENTS[n](env) for n in names]
        lows, highs = zip(*(c.bounds() for c in self.components))
        self.low = np.concatenate(lows).astype(np.float32)
        self.high = np.concatenate(highs).astype(np.float32)

    def spec_entry(self) -> dict:
        """What the obs spec records of the components' own settings (only when used)."""
        return {"lidar_history": c.k for c in self.components if isinstance(c, LidarHistory)}

    def __call__(self) -> np.ndarray:
        return np.concatenate([c.value() for c in self.components], dtype=np.float32)  # cast as astype does
