"""Opponent cars: other cars on the track, each driven along a line by its own controller (issue 23).

`opponents: {count: 1, speed: {ratio: [0.5, 0.7]}, gap_m: [3, 8], behaviour: line}` puts `count` cars
`gap_m` ahead of the ego (along the raceline; the k-th a further gap ahead of the (k-1)-th), each a
kinematic bicycle (envs/vehicle.py) with a registered controller (default Pure Pursuit) tracking a
horizon path cut from its line (`line: raceline | centerline | lane`, a lane being the raceline moved
`lane_offset_m` to the left) at its own speed. Each is a pymunk kinematic body in the ego's space
(category CAT_OPPONENT): the ego's lidar sees it, and the ego's footprint touching it ends the episode as
a collision (`opponent_collisions` in episodes.csv). Opponents never touch walls or boxes: their line is
bent around the boxes of the layout (on the side with room), and every lateral move (a lane, a block) is
kept inside the room the walls leave (`Room`).

Behaviours: `line` ignores the ego; `block` moves towards the ego's lateral side while the ego is within
`block_range_m` behind, at most `block_lateral_speed_mps` sideways and `block_max_offset_m` off its line.
`brake: {rate_per_s, to_ratio, duration_s}` adds random braking events (a Poisson process per car).
Every draw comes from the env's seeded generator at reset, after the start and the boxes: an experiment
without opponents draws exactly what it drew before.
"""
from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pymunk

from envs.compiled import compiled_substeps
from envs.clearance import footprint_distance
from envs.config import OpponentError, OpponentsConfig, draw_count
from envs.fast_project import reference_path
from envs.room import Room, dedupe
from envs.world import reindex_moved
from pwl.core import registry
from pwl.core.interfaces import VehicleParams
from pwl.core.planning import ReferencePath, modified_path

if TYPE_CHECKING:  # pragma: no cover
    from pwl.core.track import Track

try:  # the C calls behind Body.position/angle and Space.reindex_shapes_for_body (see World.set_car_pose)
    from pymunk._chipmunk import lib as _cp
except ImportError:  # pragma: no cover
    _cp = None

class BoxInTheWay(OpponentError):
    """A box with no room beside it for an opponent (the env draws another random layout)."""


# --------------------------------------------------------------------------- one opponent


class Opponent:
    """One opponent car: model, controller, pymunk body, its line and its offset profile along it."""

    def __init__(self, index: int, space: pymunk.Space, vehicle: VehicleParams, controller, model, line: ReferencePath,
                 shape_filter: pymunk.ShapeFilter):
        from envs.world import box_corners

        self.index = index
        self.vehicle, self.controller, self.model, self.line = vehicle, controller, model, line
        self.compiled = None  # its compiled controller and model steps (Opponents._track_data), and this step's
        self.rows: list | None = None
        self.front, self.rear = vehicle.length - vehicle.rear_overhang, vehicle.rear_overhang
        self.half_width = vehicle.width / 2
        self.body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.shape = pymunk.Poly(self.body, [tuple(v) for v in box_corners(0.0, 0.0, 0.0, self.front, self.rear,
                                                                            self.half_width)])
        self.shape.filter = shape_filter
        self._shapes = [self.shape]
        self.stale = False  # the body and index lag `set_pose` (set_pose(index=False))
        space.add(self.body, self.shape)
        self.space = space
        self.speed = 1.0
        self.base_speed = 1.0
        self.s_line = 0.0  # arc length on its own line
        self.hint: int | None = None
        self.bumps = np.zeros((0, 3))  # (s on its line, offset, half-length of the plateau) around boxes
        self.block = 0.0  # the block behaviour's lateral offset now
        self.ratio: float | None = None  # speed: x the ego's reference speed, or
        self.mps: float | None = None  # in m/s
        self.brake_until = -1.0
        self.next_brake = math.inf
        # metrics (relative to the raceline the ego drives)
        self.progress = 0.0
        self.s_ref = 0.0
        self.ref_hint: int | None = None

    def place(self, pose: tuple[float, float, float], v: float) -> None:
        self.model.reset(*pose, v=v)
        self.controller.reset()
        self.path_s0, self.path_reach, self.path_v, self.path_block = 0.0, 0.0, math.nan, math.nan  # no path yet
        self.set_pose(*pose)
        self.from_pose = tuple(pose)

    def set_pose(self, x: float, y: float, theta: float, index: bool = True) -> None:
        """The body's pose (the model's may be a substep ahead). `index=False` leaves pymunk's body and spatial
        index where they were (`stale`) until `sync_index`: for a car no query can meet (`Opponents.advance_far`);
        the compiled lidar reads `lidar_pose`, never the index."""
        self.x, self.y, self.theta = x, y, theta
        if index:
            self.sync_index()
        else:
            self.stale = True

    def sync_index(self) -> None:
        """pymunk's body and spatial index at the pose `set_pose` gave."""
        self.stale = False
        x, y, theta = self.x, self.y, self.theta
        if _cp is not None:
            b = self.body._body
            _cp.cpBodySetPosition(b, (x, y))
            _cp.cpBodySetAngle(b, theta)
        else:  # pragma: no cover
            self.body.position = (x, y)
            self.body.angle = theta
        reindex_moved(self.space, self.body, self._shapes)

    @property
    def lidar_pose(self) -> tuple[float, float, float]:
        """The pose its body was given (`World.add_lidar_mover`)."""
        return self.x, self.y, self.theta

    def offsets_at(self, s: np.ndarray) -> np.ndarray:
        """Its lateral offset off its line at line stations s: the box bumps, plus the block offset."""
        out = np.full(len(s), self.block)
        L = self.line.length
        for sb, off, half in self.bumps:
            d = np.abs((s - sb + 0.5 * L) % L - 0.5 * L)  # distance along the loop
            ramp = 1.5
            w = np.clip((half + ramp - d) / ramp, 0.0, 1.0)
            w = w * w * (3 - 2 * w)  # smoothstep: no kink for the controller
            out = out + w * off
        return out


# --------------------------------------------------------------------------- all of them


class Opponents:
    """The opponents of an env: built once per track, drawn at reset, moved every substep."""

    def __init__(self, cfg: OpponentsConfig, env):
        self.cfg, self.env = cfg, env
        self.vehicle = cfg.vehicle(env.vehicle)
        self.cars: list[Opponent] = []
        self._per_track: dict[int, dict] = {}
        self.H = 10
        # the opponents' controller and model run every `every` substeps (at about control_hz), their bodies
        # move every substep along the straight line between (what the ego's queries and lidar meet)
        n = env.cfg.env.substeps
        self.every = max(1, min(n, round(1.0 / (cfg.control_hz * env.cfg.env.dt))))
        while n % self.every:
            self.every -= 1
        self._k = 0
        self._k0 = 0  # _k at the last plan
        self._stats: dict = {}

    # ---------------------------------------------------------------- per track

    def _track_data(self) -> dict:
        env = self.env
        k = env._track_index
        if k in self._per_track:
            return self._per_track[k]
        cfg, track = self.cfg, env.track
        from pwl.core.trackcheck import FootprintChecker

        checker = env._checkers[k]
        opp_checker = (FootprintChecker(track.occupancy, self.vehicle) if track.occupancy is not None else None)
        line = self._line(track)
        room = Room(line, opp_checker, cfg.wall_margin_m)
        if opp_checker is not None:  # the line itself must keep the opponent's footprint off the walls
            pts = line.sample(room.s)
            clear = opp_checker.clearance(np.column_stack([pts[:, 0], pts[:, 1], pts[:, 3]]))
            if (clear < 0.0).any():
                at = float(room.s[np.argmax(clear < 0.0)])
                raise OpponentError(f"track {track.name}: the opponents' line ({cfg.line}"
                                    + (f", lane_offset_m {cfg.lane_offset_m:g}" if cfg.line == "lane" else "")
                                    + f") runs into a wall at s = {at:.1f} m (the opponent's footprint)")
        space = env.world.space
        cars = []
        for i in range(max(cfg.count_choices)):
            ctrl = registry.make("controller", cfg.controller, vehicle=self.vehicle, dt=env.cfg.env.dt,
                                 **({"lookahead": cfg.lookahead_m} if cfg.controller == "pure_pursuit" else {}))
            from envs.vehicle import BicycleModel

            model = BicycleModel(self.vehicle, env.cfg.env.dt * self.every)
            car = Opponent(i, space, self.vehicle, ctrl, model, line, _opponent_filter())
            # its controller and model steps of a planning step, compiled (or None: in `substep`, in Python)
            car.compiled = compiled_substeps(ctrl, model, env.cfg.env.substeps // self.every)
            car.set_pose(1e6 + 10.0 * i, 1e6, 0.0)  # parked far away until drawn
            env.world.add_lidar_mover(car.shape, car)  # the compiled lidar sees it where its body is
            cars.append(car)
        data = {"line": line, "room": room, "cars": cars, "checker": checker}
        self._per_track[k] = data
        return data

    def _line(self, track: "Track") -> ReferencePath:
        cfg = self.cfg
        if cfg.line == "raceline":
            return self.env.ref  # the same loop: its projection is the raceline progress too
        if cfg.line == "lane":
            wp = track.waypoints.copy()
            wp[:, 0] -= cfg.lane_offset_m * np.sin(wp[:, 3])
            wp[:, 1] += cfg.lane_offset_m * np.cos(wp[:, 3])
            return reference_path(dedupe(wp))
        from pwl.core.track import load_waypoints

        file = cfg.line_file
        if file is None:
            src = track.meta.get("path")
            found = sorted(Path(src).parent.glob("*_centerline.csv")) if src else []
            if not found:
                raise OpponentError(f"track {track.name}: opponents.line centerline needs a *_centerline.csv beside "
                                    "the raceline, or opponents.line_file")
            file = found[0]
        wp, _ = load_waypoints(file)
        return reference_path(wp)

    # ---------------------------------------------------------------- reset

    def reset(self, rng: np.random.Generator, start_s: float, boxes: np.ndarray, box_size) -> None:
        """Draw this episode's opponents (count, speeds, gaps) and place them; nothing drawn for count 0."""
        cfg, env = self.cfg, self.env
        data = self._track_data()
        for car in self.cars:  # the previous track's (or episode's) cars leave the track
            car.set_pose(1e6 + 10.0 * car.index, 1e6, 0.0)
        count = draw_count(cfg.count_choices, rng)
        line: ReferencePath = data["line"]
        ref: ReferencePath = env.ref
        self.cars = data["cars"][:count]
        ahead = 0.0
        ego_front = env.vehicle.length - env.vehicle.rear_overhang
        min_gap = ego_front + self.vehicle.rear_overhang + 0.3
        for car in self.cars:
            gap = float(rng.uniform(*cfg.gap_m))
            ahead += max(gap, min_gap if car.index == 0 else self.vehicle.length + 0.5)
            s_ref = start_s + ahead
            xy = ref.sample(np.array([s_ref]))[0, :2]
            s_line, car.hint, _ = line.project(xy)
            car.s_line = s_line
            if cfg.speed.ratio is not None:
                car.ratio = float(rng.uniform(*cfg.speed.ratio))
                car.mps = None
            else:
                car.ratio = None
                car.mps = float(rng.uniform(*cfg.speed.mps))
            car.brake_until = -1.0
            car.next_brake = (float(rng.exponential(1.0 / cfg.brake.rate_per_s))
                              if cfg.brake is not None and cfg.brake.rate_per_s > 0 else math.inf)
            car.block = 0.0
            car.bumps = self._bumps(car, boxes, box_size, data["room"])
            s0 = np.array([car.s_line])
            x, y, _, th = line.sample(s0)[0]
            off = float(car.offsets_at(s0)[0])
            x, y = x - off * math.sin(th), y + off * math.cos(th)
            v = self._speed_command(car, 0.0)
            car.place((x, y, th), v)
            car.s_ref, car.ref_hint, _ = ref.project((x, y))
            car.progress = ref.advance(start_s, car.s_ref)  # ahead of the ego (a gap < half the lap)
        self._k = 0
        self._stats = {"caught": [False] * len(self.cars), "passed_at": [None] * len(self.cars),
                       "overtaken": [False] * len(self.cars), "time_behind": 0.0, "min_clearance": math.inf,
                       "collisions": 0}
        self._ego_front = ego_front  # after_step's gaps
        self._min_gate = 1.5 + math.hypot(ego_front, env.vehicle.width) + math.hypot(self.vehicle.length,
                                                                                     self.vehicle.width)
        # `clear_of`: the farthest body points from the rear axles, the ego's and an opponent's (+ rounding)
        opp = self.vehicle
        self._clear_pad = env.world._body_radius + math.hypot(max(opp.length - opp.rear_overhang, opp.rear_overhang),
                                                              0.5 * opp.width) + 1e-9

    def _bumps(self, car: Opponent, boxes: np.ndarray, box_size, room: Room) -> np.ndarray:
        """Offsets that take the opponent's line round each box near it, on the side with room."""
        line, cfg = car.line, self.cfg
        out = []
        for b in np.asarray(boxes, float).reshape(-1, 2):
            s, _, lat = line.project(b)
            th = float(line.sample(np.array([s]))[0, 3])
            across = 0.5 * (box_size[0] * abs(math.sin(th)) + box_size[1] * abs(math.cos(th)))  # along the normal
            need = across + car.half_width + cfg.wall_margin_m
            if abs(lat) >= need:
                continue
            left_target, right_target = lat + need, lat - need  # offsets passing left / right of the box
            span = np.linspace(s - 1.0, s + 1.0, 9)
            ok_left = left_target <= float(room.left(span).min())
            ok_right = -right_target <= float(room.right(span).min())
            if not (ok_left or ok_right):
                raise BoxInTheWay(f"track {self.env.track.name}: an opponent cannot pass the box at "
                                  f"({b[0]:.2f}, {b[1]:.2f}) (no room on either side of its line)")
            if ok_left and ok_right:
                off = left_target if abs(left_target) <= abs(right_target) else right_target
            else:
                off = left_target if ok_left else right_target
            out.append((s, off, 0.5 * box_size[0] + car.front + 0.2))
        return np.array(out, float).reshape(-1, 3)

    # ---------------------------------------------------------------- driving

    def _speed_command(self, car: Opponent, t: float) -> float:
        env = self.env
        if car.mps is not None:
            v = car.mps
        else:
            ref_v = env.cfg.env.speed if env.cfg.env.speed is not None else float(
                env.ref.sample(np.array([car.s_ref]))[0, 2])
            v = car.ratio * ref_v
        brake = self.cfg.brake
        if brake is not None:
            if t >= car.next_brake:
                car.brake_until = car.next_brake + brake.duration_s
                car.next_brake = car.brake_until + float(self.env.np_random.exponential(1.0 / brake.rate_per_s))
            if t < car.brake_until:
                v *= brake.to_ratio
        return min(v, self.vehicle.v_max)

    def plan(self) -> None:
        """Once per planning step: each car's horizon path (its line + offsets) and speed command."""
        env, cfg = self.env, self.cfg
        t = env._time
        dt_plan = 1.0 / env.cfg.env.planner_hz
        for car in self.cars:
            m = car.model
            if car.line is env.ref:  # projected at the end of the last step (after_step, reset)
                car.s_line = car.s_ref
            else:
                car.s_line, car.hint, _ = car.line.project((m.x, m.y), hint=car.hint)
            v = self._speed_command(car, t)
            if cfg.behaviour == "block":
                self._block(car, dt_plan)
            # the path is cut 2 x as long as the controller needs and kept until the car is halfway along it,
            # unless its speed or the block offset changed
            ahead = car.line.advance(car.path_s0, car.s_line)
            if ahead > 0.5 * car.path_reach or ahead < 0.0 or v != car.path_v or car.block != car.path_block:
                reach = 2.0 * (max(2.0 * cfg.lookahead_m, v * 1.0) + 1.0)
                S = car.s_line + np.linspace(0.0, reach, 2 * self.H)
                path = car.line.sample(S)
                path[:, 2] = v
                car.controller.set_path(modified_path(path, car.offsets_at(S)))
                car.path_s0, car.path_reach, car.path_v, car.path_block = car.s_line, reach, v, car.block
            # the steps this planning step will take (nothing but its path and its state moves them)
            car.rows = car.compiled.run(car.controller.path, m) if car.compiled is not None else None
        self._k0 = self._k

    def _block(self, car: Opponent, dt_plan: float) -> None:
        """Towards the ego's lateral side while it is within block_range_m behind; held while the ego is beside
        it (a car alongside is not driven into); back to the line once the ego is a car length ahead or out
        of range."""
        env, cfg = self.env, self.cfg
        gap = car.progress - env._progress - (car.rear + env.vehicle.length - env.vehicle.rear_overhang)
        target = 0.0
        if -(car.front + car.rear + env.vehicle.length) < gap < 0.0:  # overlapping along the track: hold
            return
        if 0.0 <= gap <= cfg.block_range_m:
            m = env.model
            _, _, lat_ego = car.line.project((m.x, m.y), hint=car.hint)
            target = min(max(lat_ego, -cfg.block_max_offset_m), cfg.block_max_offset_m)
        room = self._per_track[env._track_index]["room"]
        S = car.s_line + np.linspace(-car.rear - 0.3, car.front + 1.5, 6)
        base = car.offsets_at(S) - car.block  # the bumps alone
        hi = float((room.left(S) - base).min())  # block + bumps within [-right, left] of the room
        lo = float((-room.right(S) - base).max())
        target = min(max(target, lo), max(hi, lo))
        step = cfg.block_lateral_speed_mps * dt_plan
        car.block += min(max(target - car.block, -step), step)

    def substep(self) -> None:
        """Every substep, before the ego moves: every `every` substeps each car's controller and model advance
        (one step of `every` x dt); its body follows, interpolated between the model's poses, every substep
        while it is within `_min_gate` of the ego (a contact or a clearance below 1.5 m is possible), else at
        the model's poses (the lidar casts at the planning steps, which end on one)."""
        j = self._k % self.every
        self._k += 1
        every = self.every
        ex, ey, _ = self.env.world.pose
        gate2 = self._min_gate * self._min_gate
        near = False
        for car in self.cars:  # the clearance of where the last substep left the ego and the cars
            if (car.x - ex) ** 2 + (car.y - ey) ** 2 <= gate2:
                near = True
        if near:
            self.observe_clearance()
        for car in self.cars:
            m = car.model
            if j == 0:
                car.from_pose = (m.x, m.y, m.theta)
                if car.rows is not None:
                    row = car.rows[(self._k - 1 - self._k0) // every]
                    car.compiled.set_model(m, row)
                    car.controller.debug["lookahead_point"] = (row[6], row[7])
                else:
                    steer, speed = car.controller.control((m.x, m.y, m.v, m.theta))
                    m.step(steer, speed)
            if every == 1 or j == every - 1:
                car.set_pose(m.x, m.y, m.theta)
            elif (car.x - ex) ** 2 + (car.y - ey) ** 2 < gate2:  # in between only where the ego could meet it
                x0, y0, th0 = car.from_pose
                f = (j + 1) / every
                turn = math.pi - (math.pi - (m.theta - th0)) % (2.0 * math.pi)
                car.set_pose(x0 + f * (m.x - x0), y0 + f * (m.y - y0), th0 + f * turn)

    def advance_far(self, start: tuple, rows: list, n: int) -> bool:
        """All `n` substeps of a planning step at once, as `substep` n times, where no car can come within
        `_min_gate` of the ego in them: the ego's compiled rows (`rows`, axle x, y first) and each car's (from
        `plan`) stay within their largest distance from where they start, and the two starts are farther
        apart than the gate plus both. Then `substep` never observes the clearance nor interpolates a body:
        only the model steps and the bodies' moves to the model poses remain. False (nothing done) otherwise,
        or where a car's steps are not compiled."""
        ex, ey = start[0], start[1]
        hypot = math.hypot
        reach = 0.0
        for r in rows[:n]:
            d = hypot(r[0] - ex, r[1] - ey)
            if d > reach:
                reach = d
        for car in self.cars:
            if car.rows is None:
                return False
            cx, cy = car.x, car.y
            own = hypot(car.model.x - cx, car.model.y - cy)
            for r in car.rows:
                d = hypot(r[0] - cx, r[1] - cy)
                if d > own:
                    own = d
            if hypot(cx - ex, cy - ey) - reach - own <= self._min_gate + 1e-9:
                return False
        # substep k steps the model at k % every == 0 (row (k - _k0) // every) and moves the body to the model's
        # pose at k % every == every - 1: only the last of each is seen (nothing queries in between)
        every, k0 = self.every, self._k
        steps, last_done, has_moves = _far_pattern(k0 % every, n, every)  # offsets from k0
        # no query meets a far car: its pymunk body and index follow at the next step that queries (`sync_index`);
        # the compiled lidar reads the poses (without it the lidar queries pymunk: indexed now)
        index = self.env.world.lidar.scene is None
        self._k = k0 + n
        base = k0 - self._k0
        for car in self.cars:
            m = car.model
            pose = (m.x, m.y, m.theta)  # the model's before this step's rows
            body = None
            if has_moves:  # the model's pose at the last move: the row of the last step at or before it
                body = tuple(car.rows[(base + last_done) // every][:3]) if last_done is not None else pose
            if steps:
                if len(steps) > 1:
                    pose = tuple(car.rows[(base + steps[-2]) // every][:3])
                car.from_pose = pose
                row = car.rows[(base + steps[-1]) // every]
                car.compiled.set_model(m, row)
                car.controller.debug["lookahead_point"] = (row[6], row[7])
            if body is not None:
                car.set_pose(*body, index=index)
        return True

    def sync_index(self) -> None:
        """Every car's pymunk body and spatial index at its pose (`Opponent.set_pose`): before the ego's queries."""
        for car in self.cars:
            if car.stale:
                car.sync_index()

    def clear_of(self, x: float, y: float, margin: float) -> bool:
        """Whether every car (where its body is now) is farther from the ego's rear axle at (x, y) than both
        bodies reach from their axles plus `margin` (`World.clear_substeps`): then the ego's queries of this
        substep cannot meet a car."""
        r = self._clear_pad + margin
        r2 = r * r
        for car in self.cars:
            dx, dy = car.x - x, car.y - y
            if dx * dx + dy * dy <= r2:
                return False
        return True

    def observe_clearance(self) -> None:
        """The running minimum of `clearance`, over the reset and every substep the ego survived (`substep` takes
        the one the previous substep left, `after_step` the last one of a step)."""
        d = self.clearance()
        if d < self._stats["min_clearance"]:
            self._stats["min_clearance"] = d

    def after_step(self, step_time: float, collided: bool) -> None:
        """Once per planning step, after the substeps: progress along the raceline and the metrics."""
        env = self.env
        ref = env.ref
        st = self._stats
        if collided and self.touching():  # the ego's collision was with an opponent (also walls at once: both)
            st["collisions"] = 1
            st["min_clearance"] = 0.0
        elif not collided:
            self.observe_clearance()
        ego_front, length = self._ego_front, env.vehicle.length
        for car in self.cars:
            m = car.model
            s_new, car.ref_hint, _ = ref.project((m.x, m.y), hint=car.ref_hint)
            car.progress += ref.advance(car.s_ref, s_new)
            car.s_ref = s_new
            rel = car.progress - env._progress  # rear axle to rear axle, + ahead of the ego
            gap = rel - car.rear - ego_front  # ego front to opponent rear
            i = car.index
            if 0.0 <= gap <= self.cfg.block_range_m:
                st["caught"][i] = True
                st["time_behind"] += step_time
            passed = -rel - car.front >= length  # its front a car length behind the ego's rear axle
            if passed:
                if st["passed_at"][i] is None:
                    st["passed_at"][i] = env._time
                if env._time - st["passed_at"][i] >= 2.0 - 1e-9:
                    st["overtaken"][i] = True
            else:
                st["passed_at"][i] = None

    def clearance(self) -> float:
        """The smallest distance (m) between the ego's footprint and an opponent's now (inf if none is near)."""
        env = self.env
        ex, ey, eth = env.world.pose
        best = math.inf
        for car in self.cars:
            if (car.x - ex) ** 2 + (car.y - ey) ** 2 > self._min_gate ** 2:
                continue
            best = min(best, footprint_distance((ex, ey, eth), env.world._front, env.world._rear, env.world._half_w,
                                                (car.x, car.y, car.theta), car.front, car.rear, car.half_width))
        return best

    def touching(self) -> bool:
        """Whether the ego's footprint touches an opponent (pymunk, the same query as collisions)."""
        world = self.env.world
        self.sync_index()
        mine = {id(car.shape) for car in self.cars}
        return any(id(hit.shape) in mine for hit in world.space.shape_query(world.car_shape)) or self.clearance() < 2e-3

    def stats(self, lap_completed: bool) -> dict:
        st = self._stats
        overtaken = list(st["overtaken"])
        if lap_completed:  # a pass still held when the lap ends counts (there are no 2 s left to hold it)
            overtaken = [o or p is not None for o, p in zip(overtaken, st["passed_at"])]
        return {"opponents": len(self.cars), "overtakes": int(sum(overtaken)), "opponents_caught": int(sum(st["caught"])),
                "opponent_collisions": int(st["collisions"]), "time_behind_s": float(st["time_behind"]),
                "min_opponent_clearance_m": st["min_clearance"] if math.isfinite(st["min_clearance"]) else math.nan}

    def frame(self) -> np.ndarray:
        """What the renderer and the step records keep of each opponent: (k, 7) [x, y, theta, v, front, rear,
        half_width]."""
        return np.array([[c.x, c.y, c.theta, c.model.v, c.front, c.rear, c.half_width]
                         for c in self.cars], dtype=float).reshape(-1, 7)


@functools.lru_cache(maxsize=None)
def _far_pattern(phase: int, n: int, every: int) -> tuple[tuple[int, ...], int | None, bool]:
    """For `n` substeps from one whose index is `phase` mod `every`: the offsets of those that step the model
    (index % every == 0), the offset of the last of them at or before the last body move (None: none), and
    whether a move happens (index % every == every - 1, or every substep when every == 1) in them."""
    steps = [d for d in range(n) if (phase + d) % every == 0]
    moves = [d for d in range(n) if every == 1 or (phase + d) % every == every - 1]
    done = [d for d in steps if moves and d <= moves[-1]]
    return tuple(steps), (done[-1] if done else None), bool(moves)


def _opponent_filter() -> pymunk.ShapeFilter:
    from envs.world import CAT_CAR, CAT_OPPONENT

    return pymunk.ShapeFilter(categories=CAT_OPPONENT, mask=CAT_CAR)
