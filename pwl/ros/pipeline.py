"""The deployment pipeline as functions (what pwl.replay runs offline and pwl.ros.node online):

    each /scan, with the latest /odom -> observation -> policy -> modified path      (`Planner.plan`)
    each /odom -> Pure Pursuit on the latest modified path -> (steering angle, speed) (`Tracker.command`)

The observation is the simulator's (envs/observations.py), built from the messages: the scan's
ranges for `lidar` (beams matched to the policy's by angle; inf/NaN or beyond range_max read as
range_max, what the simulator gives where nothing is hit; then the policy's `lidar_filter`,
pwl/core/scans.py, as the env applies it), the horizon path cut from the raceline at
the car's projection and moved into the car frame for `horizon_path`, the rear axle's position for
`pose`, the previous offsets for `prev_offsets`, the last k scans (newest first, the first scan
repeated until there are k) for `lidar_history`, the scan's tracked obstacle clusters for `moving_objects`
(pwl/core/perception.py). A policy with either of those two saw scans one planning period apart: scans of a
faster lidar that come less than 0.9 of a period after the last planned one are not planned. The raceline is
projected as the env does: the first scan searches the whole loop, later ones a window around the last match.

`Pipeline.replay` orders a recording the way the simulator ran: messages in time order, and a scan
stamped at the same time as an odometry message is planned before that pose's command (the
simulator plans at the pose where the last planning step ended, then steers from it).
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pwl.core.interfaces import VehicleParams
from pwl.core.perception import ObjectFeatures
from pwl.core.planning import ReferencePath, modified_path, world_to_car
from pwl.core.scans import LIDAR_FILTERS, fill_dropouts
from pwl.ros.messages import MessageError
from pwl.ros.policy import OnnxPolicy

State = tuple[float, float, float, float]  # x, y, v, theta of the rear axle


class BeamSelector:
    """Which beams of a scan (angle_min, angle_increment, n) the policy's beams are: the nearest by angle,
    each within half a scan increment (or 1e-6 rad); the identity for the simulator's own scans."""

    def __init__(self, beams: int, fov: float):
        self.beams, self.fov = beams, fov
        self.angles = np.linspace(-fov / 2, fov / 2, beams) if beams > 1 else np.zeros(1)
        self._key: tuple | None = None
        self._index: np.ndarray | None = None

    def select(self, ranges: np.ndarray, angle_min: float, angle_increment: float) -> np.ndarray:
        n = len(ranges)
        key = (n, float(angle_min), float(angle_increment))
        if key != self._key:
            self._index = self._match(*key)
            self._key = key
        return ranges if self._index is None else ranges[self._index]

    def _match(self, n: int, angle_min: float, inc: float) -> np.ndarray | None:
        if n == self.beams:  # the same beams (the message carries its angles as float32)
            if n == 1 and abs(angle_min) <= 1e-6:
                return None
            if n > 1 and abs(angle_min - self.angles[0]) <= 1e-6 and \
                    abs(inc - (self.angles[1] - self.angles[0])) <= 1e-7:
                return None
        if n < 1 or (n > 1 and not inc > 0):
            raise MessageError(f"a scan of {n} beams with angle_increment {inc}: cannot match beams")
        index = np.rint((self.angles - angle_min) / inc).astype(int) if n > 1 else np.zeros(self.beams, int)
        tol = max(0.5 * inc, 1e-6)
        if index.min() < 0 or index.max() >= n or \
                np.abs(angle_min + index * inc - self.angles).max() > tol + 1e-9:
            raise MessageError(f"the scan (angle_min {angle_min:.4f} rad, {n} beams every {inc:.5f} rad) does not "
                               f"cover the policy's {self.beams} beams over {math.degrees(self.fov):g} deg")
        return index


class Planner:
    """Observation -> policy -> modified path, as the env plans one step (envs/path_env.py)."""

    def __init__(self, policy: OnnxPolicy, waypoints: np.ndarray):
        spec = policy.obs_spec
        self.policy, self.spec = policy, spec
        scale = float(spec.get("speed_scale", 1.0))
        if scale != 1.0:  # env.speed_scale: the raceline's speeds scaled, as the env scales them
            waypoints = np.asarray(waypoints, dtype=float) * [1.0, 1.0, scale, 1.0, 1.0]
        self.ref = ReferencePath(waypoints)
        self.components = [c["name"] for c in policy.layout]
        self.horizon_points, self.predict_time = int(spec["horizon"]), float(spec["predict_time"])
        self.speed = spec.get("speed")
        self.range_max = float(spec["lidar_range"])
        self.beams = BeamSelector(int(spec["lidar_beams"]), math.radians(float(spec["lidar_fov_deg"])))
        self.objects = None  # moving_objects: the scan's tracked obstacle clusters (pwl/core/perception.py)
        if "moving_objects" in self.components:
            self.objects = ObjectFeatures.of_spec(spec)
        self.lidar_filter = str(spec.get("lidar_filter", "none"))
        if self.lidar_filter not in LIDAR_FILTERS:
            raise MessageError(f"the policy's lidar_filter {self.lidar_filter!r} is none of {', '.join(LIDAR_FILTERS)}")
        reach = (self.speed or float(self.ref.waypoints[:, 2].max())) * self.predict_time
        if reach > 0.5 * self.ref.length:
            raise MessageError(f"the raceline's {self.ref.length:.1f} m lap is shorter than twice the policy's "
                               f"horizon path ({reach:.1f} m)")
        self.reset()

    def reset(self) -> None:
        self._idx: int | None = None
        self.last_offsets = np.zeros(self.horizon_points)
        self.horizon: np.ndarray | None = None
        self.scans: np.ndarray | None = None  # lidar_history: the last k scans, newest first
        if self.objects is not None:
            self.objects.reset()

    def observe(self, ranges: np.ndarray, state: State) -> np.ndarray:
        """The observation at `state` with scan `ranges` (the policy's beams); cuts the horizon path."""
        x, y, v, theta = state
        s, self._idx, _ = self.ref.project((x, y), hint=self._idx)
        speed = self.speed if self.speed is not None else float(self.ref.sample(np.array([s]))[0, 2])
        self.horizon = self.ref.horizon(s, speed * self.predict_time, self.horizon_points, speed)
        local = world_to_car(self.horizon, (x, y, theta))
        parts = {"lidar": lambda: ranges,
                 "horizon_path": lambda: local.ravel(),
                 "moving_objects": lambda: self.objects(np.asarray(ranges, np.float32), local.astype(np.float32),
                                                        float(np.float32(v))),
                 "pose": lambda: np.array([x, y]),
                 "prev_offsets": lambda: self.last_offsets,
                 "lidar_history": lambda: self._history(ranges),
                 "ego_speed": lambda: np.array([v])}
        return np.concatenate([parts[c]() for c in self.components], dtype=np.float32)

    def _history(self, ranges: np.ndarray) -> np.ndarray:
        """The last k scans, newest first, as envs/observations.py LidarHistory (the first scan fills it)."""
        scan = np.array(ranges, dtype=np.float32)[None]
        k = int(self.spec["lidar_history"])
        self.scans = np.repeat(scan, k, axis=0) if self.scans is None else np.concatenate([scan, self.scans[:-1]])
        return self.scans.ravel()

    def scan_ranges(self, ranges: np.ndarray, angle_min: float, angle_increment: float) -> np.ndarray:
        r = self.beams.select(np.asarray(ranges, dtype=np.float32), angle_min, angle_increment)
        if not (np.isfinite(r).all() and (r <= self.range_max).all() and (r >= 0).all()):
            r = np.where(np.isfinite(r) & (r <= self.range_max), r, np.float32(self.range_max))
            r = np.maximum(r, np.float32(0.0))
        if self.lidar_filter == "fill_dropouts":
            r = fill_dropouts(r, self.range_max)
        return r

    def plan(self, ranges: np.ndarray, angle_min: float, angle_increment: float, state: State) -> np.ndarray:
        """The modified path (H, 4) world [x, y, v, theta] for one scan and the pose it was taken at."""
        obs = self.observe(self.scan_ranges(ranges, angle_min, angle_increment), state)
        offsets = self.policy(obs)
        self.last_offsets = offsets
        return modified_path(self.horizon, offsets)


class Tracker:
    """Pure Pursuit on the latest modified path (controllers/pure_pursuit.py, the simulator's controller)."""

    def __init__(self, vehicle: VehicleParams, lookahead: float = 0.8, speed: float | None = None, dt: float = 0.01):
        from controllers.pure_pursuit import PurePursuit

        self.controller = PurePursuit(vehicle=vehicle, dt=dt, lookahead=lookahead, speed=speed)
        self.has_path = False

    def set_path(self, path: np.ndarray) -> None:
        self.controller.set_path(path)
        self.has_path = True

    def command(self, state: State) -> tuple[float, float] | None:
        """(steering angle, speed), or None before the first path."""
        return self.controller.control(state) if self.has_path else None


@dataclass
class Scan:
    ranges: np.ndarray
    angle_min: float
    angle_increment: float


@dataclass
class Command:
    t_ns: int
    steering_angle: float
    speed: float


class Pipeline:
    """A Planner and a Tracker fed with messages: `on_scan`, `on_odom` (a node's callbacks) or `replay`."""

    def __init__(self, planner: Planner, tracker: Tracker):
        self.planner, self.tracker = planner, tracker
        self.state: State | None = None
        # a policy that sees time (the last k scans, tracked objects) was trained on scans one planning period
        # apart: a faster lidar's scans in between are not planned (10 % of a period of jitter allowed)
        timed = {"lidar_history", "moving_objects"} & set(planner.components)
        self.min_period_ns = 0.9e9 / float(planner.spec.get("planner_hz", 10.0)) if timed else 0.0
        self._last_plan_ns: int | None = None
        self.paths: list[tuple[int, np.ndarray, np.ndarray]] = []  # (t_ns, horizon, modified) per plan
        self.keep_paths = False

    def on_odom(self, state: State) -> None:
        self.state = state

    def on_scan(self, t_ns: int, scan: Scan) -> bool:
        """Plan from the scan and the latest pose; False (nothing planned) before the first pose, and for a
        policy that sees time, for a scan less than 0.9 of its planning period after the last planned one."""
        if self.state is None:
            return False
        if self._last_plan_ns is not None and t_ns - self._last_plan_ns < self.min_period_ns:
            return False
        self._last_plan_ns = t_ns
        modified = self.planner.plan(scan.ranges, scan.angle_min, scan.angle_increment, self.state)
        self.tracker.set_path(modified)
        if self.keep_paths:
            self.paths.append((t_ns, self.planner.horizon.copy(), modified.copy()))
        return True

    def command(self, state: State) -> tuple[float, float] | None:
        return self.tracker.command(state)

    def replay(self, messages: Iterable[tuple[str, int, object]]) -> Iterator[Command]:
        """Commands of a recording: `messages` are (kind "scan" | "odom", t_ns, Scan | State) in time order;
        one command per odometry message once a path exists, stamped with its time."""
        pending: tuple[int, State] | None = None
        for kind, t_ns, value in messages:
            if pending is not None and t_ns > pending[0]:
                cmd = self.command(pending[1])
                if cmd is not None:
                    yield Command(pending[0], *cmd)
                pending = None
            if kind == "odom":
                if pending is not None:  # two poses at one time: the earlier gets its command first
                    cmd = self.command(pending[1])
                    if cmd is not None:
                        yield Command(pending[0], *cmd)
                self.on_odom(value)
                pending = (t_ns, value)
            elif kind == "scan":
                self.on_scan(t_ns, value)
        if pending is not None:
            cmd = self.command(pending[1])
            if cmd is not None:
                yield Command(pending[0], *cmd)


def build(policy: str | Path, raceline: str | Path, lookahead: float = 0.8, speed: float | None = None,
          runtime: str = "onnxruntime") -> Pipeline:
    """The pipeline of an exported policy and a raceline CSV: the car (wheelbase, steering limit) and the
    speed (unless `speed`) from the policy's obs spec, Pure Pursuit with `lookahead`."""
    from pwl.core.track import load_waypoints

    if not (lookahead > 0 and math.isfinite(lookahead)) or (speed is not None and not (speed > 0 and math.isfinite(speed))):
        raise ValueError(f"lookahead {lookahead} and speed {speed}: positive, finite numbers")
    net = OnnxPolicy(policy, runtime=runtime)
    waypoints, _ = load_waypoints(raceline)
    spec = net.obs_spec
    vehicle = VehicleParams.of(spec.get("vehicle", {}))
    return Pipeline(Planner(net, waypoints), Tracker(vehicle, lookahead, speed if speed is not None else spec.get("speed")))
