"""The gymnasium env `pwl/PathPlanning-v0`: one step = one planning step (paper Fig. 3-4).

action  = H lateral offsets o in [-max_offset, max_offset] (left positive)
step    : t_m = modified_path(t_h, o) -> controller every substep -> bicycle model -> collisions
obs     = [lidar ranges, local horizon path (x, y) x H, pose (x, y)] (components configurable)
reward  = named terms (survival, offset_l2, offset_l1, smoothness, collision, progress; paper eq. 10), in info
"""
from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from envs.compiled import compiled_substeps
from envs.episode_stats import episode_stats
from envs.fast_project import reference_path
from envs.config import PathEnvConfig, controller_params, draw_count, parse_env_config, vehicle_spec
from envs.observations import Observation, component_size
from envs.moving_boxes import MovingBoxes
from envs.opponents import BoxInTheWay, OpponentError, Opponents
from envs.realism import SINGLE_TRACK_ONLY, Realism, draw, spec_entry
from envs.obstacles import check_layouts, load_layouts, random_layout, start_is_clear
from pwl.core.track import Track, TrackError, draw_weights, expand_pool, load_track_folder
from pwl.core.trackcheck import FootprintChecker, check_track
from envs.single_track import SingleTrackModel
from envs.vehicle import BicycleModel
from envs.world import World
from pwl.core import registry
from pwl.core.planning import ReferencePath, modified_path, world_to_car
from pwl.core.scans import fill_dropouts

_warned: set[str] = set()  # the settings warned about (once per process)


def obs_spec_of(cfg) -> dict[str, Any]:
    """The obs spec of an env config (`PathPlanningEnv.obs_spec`; also what a run folder's config.yaml gives,
    pwl/app/results/failures.py): every setting that changes what a policy sees or what its action means."""
    return {"observation": list(cfg.observation), "obs_dim": sum(component_size(n, cfg) for n in cfg.observation),
            "lidar_beams": cfg.lidar_beams, "lidar_fov_deg": cfg.lidar_fov_deg, "lidar_range": cfg.lidar_range,
            "lidar_offset": cfg.lidar_offset, "horizon": cfg.horizon, "predict_time": cfg.predict_time,
            "speed": cfg.speed, "max_offset": cfg.max_offset, "planner_hz": cfg.planner_hz,
            **({"speed_scale": cfg.speed_scale} if cfg.speed_scale != 1.0 else {}), **vehicle_spec(cfg.vehicle),
            **({"action": cfg.action, "min_speed_ratio": cfg.min_speed_ratio} if cfg.action != "offsets" else {}),
            **({"lidar_filter": cfg.lidar_filter} if cfg.lidar_filter != "none" else {}),
            **spec_entry(cfg), **({"lidar_history": cfg.lidar_history} if "lidar_history" in cfg.observation else {}),
            **({"moving_objects": cfg.moving_objects} if "moving_objects" in cfg.observation else {})}


class PathPlanningEnv(gym.Env):
    """Learned path planning on an F1TENTH track: offsets bend the horizon path, a controller tracks it.

    ## Action space
    `Box(-max_offset, max_offset, (H,))`: H lateral offsets o (m, positive to the left) of the horizon
    path's points along their left normals; the modified path is t_m = T_c^w (T_w^c t_h + o) (paper
    eq. 4, `pwl.core.planning.modified_path`). Non-finite actions raise, out-of-range ones are clipped.

    ## Observation space
    `Box` of the components in `env.observation` (`envs/observations.py`), by default
    `[lidar ranges (beams), local horizon path (x, y) x H, pose (x, y)]`; the ranges are the scan S_p
    (paper eq. 1 turns them into car-frame points), the path is in the car frame (T_w^c t_h).

    ## Rewards
    Per planning step, the sum of named terms (`info["reward_terms"]`, coefficients in `env.reward`):
    r = survival * n_substeps * dt - offset_l2 * ||o||_2 - offset_l1 * ||o||_1
        - smoothness * sum_i |o_{i+1} - 2 o_i + o_{i-1}| - collision * [collided] + progress * ds,
    which with the defaults (survival 100 per simulated second, offset_l2 1, collision 1000, the
    others 0) is the paper's eq. 10, r = 100 n - ||o||_2 - C.

    ## Starting state
    A random pose on the raceline (`reset(seed)`), headed along it, at `start_speed`, where the
    footprint is clear and never on or just before a box; boxes per `obstacles` (a named or a
    random passable layout).

    ## Episode end
    Terminated on a collision (the footprint, or its sweep between substeps, overlaps a wall or a
    box) or after `laps` laps; truncated at `time_limit_s` (default 2x the lap at the speed driven +
    10 s). `info["episode_stats"]` on the last step holds the episodes.csv row.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: dict | PathEnvConfig | None = None, render_mode: str | None = None,
                 track: Track | None = None):
        self.cfg = parse_env_config(config)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} not supported; allowed: rgb_array")
        self.render_mode = render_mode
        cfg, tc = self.cfg.env, self.cfg.track
        self.metadata = {**self.metadata, "render_fps": cfg.planner_hz}

        self.vehicle = cfg.vehicle.params
        if track is not None:
            self.tracks = [track]
        elif tc.pool is not None:  # a pool: every track loaded and checked now, one drawn per episode
            self.tracks = [load_track_folder(folder) for folder in expand_pool(tc.pool)]
        else:
            self.tracks = [Track.load(map=tc.map, raceline=tc.raceline, centerline=tc.centerline, name=tc.name)]
        if cfg.speed is None and cfg.speed_scale != 1.0:  # a fraction of the raceline's speed profile, everywhere
            self.tracks = [dataclasses.replace(t, waypoints=t.waypoints * [1.0, 1.0, cfg.speed_scale, 1.0, 1.0])
                           for t in self.tracks]
        self._resets = -1  # resets so far that drew a track (order: cycle)
        self._draw_p = draw_weights(self.tracks, tc.weights)
        self._checkers = [FootprintChecker(t.occupancy, self.vehicle) if t.occupancy is not None else None
                          for t in self.tracks]
        for t, checker in zip(self.tracks, self._checkers):
            check_track(t, self.vehicle, tc.clearance_margin, checker)
            reach = (cfg.speed or float(t.waypoints[:, 2].max())) * cfg.predict_time  # the horizon path's length
            if reach > 0.5 * t.length:  # it would wrap round the loop towards the car's own position
                raise TrackError(f"track {t.name}: the horizon path (speed x env.predict_time = {reach:.1f} m) is "
                                 f"longer than half the {t.length:.1f} m lap; lower env.predict_time")
        self.controller = self._make_controller()
        self._own_controller = self.controller  # wrappers (e.g. BC's noisy expert) may replace self.controller
        if cfg.speed is None and getattr(self.controller.params, "speed", None) is None:  # the raceline's vx is driven
            for t in self.tracks:
                if not (t.waypoints[:, 2] > 0).all():
                    raise TrackError(f"track {t.name}: the raceline's speeds (vx_mps) go down to "
                                     f"{t.waypoints[:, 2].min():g} m/s, and with env.speed: null they are driven; "
                                     "give speeds > 0 or set env.speed")
        self._track_index = -1
        self._built: dict[int, tuple[ReferencePath, World]] = {}  # per pool track, see _use_track
        self._use_track(0)
        self.model = (BicycleModel(self.vehicle, cfg.dt) if cfg.vehicle.model == "kinematic"
                      else SingleTrackModel(self.vehicle, cfg.dt, single_track=cfg.vehicle.single_track()))
        self.substeps = cfg.substeps
        self.horizon_points = cfg.horizon
        self._compiled = compiled_substeps(self._own_controller, self.model, self.substeps)
        # sensor / actuation realism (envs/realism.py): None unless a setting is on (the plain path)
        self._realism = Realism.of(cfg)
        self.randomized: dict[str, float] = {}  # this episode's env.randomize draws
        for key, v, period in (("observation_delay_s", cfg.observation_delay_s, 1.0 / cfg.planner_hz),
                               ("control_delay_s", cfg.control_delay_s, cfg.dt)):
            if abs(v / period - round(v / period)) > 1e-9 and key not in _warned:
                _warned.add(key)
                logging.getLogger("pwl").warning(f"env.{key} {v:g} s is not a multiple of {period:g} s: rounded to "
                                                 f"{round(v / period) * period:g} s")

        self._layouts, self._obstacle_size = self._load_obstacles()
        # other cars (envs/opponents.py): None without any, the plain path; moving boxes likewise
        self.opponents = Opponents(self.cfg.opponents, self) if self.cfg.opponents.enabled else None
        motion = self.cfg.obstacles.motion
        self.box_motion = MovingBoxes(motion.kind, motion.speed) if motion is not None else None
        self.action_space = gym.spaces.Box(-cfg.max_offset, cfg.max_offset, (cfg.horizon,), np.float32)
        if cfg.action == "offsets_speed":  # + the speed ratio
            self.action_space = gym.spaces.Box(
                np.append(np.full(cfg.horizon, -cfg.max_offset), cfg.min_speed_ratio).astype(np.float32),
                np.append(np.full(cfg.horizon, cfg.max_offset), 1.0).astype(np.float32), dtype=np.float32)
        self.speed_ratio = 1.0  # the last action's speed entry (1 without one)
        self._scan: np.ndarray | None = None
        self._filtered: np.ndarray | None = None  # the scan through env.lidar_filter, cached per step
        self._ended = False  # the last step ended the episode (step() then needs a reset())
        self.last_offsets = np.zeros(cfg.horizon)  # the offsets applied last (observation prev_offsets)
        self.observe = Observation(self, list(cfg.observation))
        self.observation_space = gym.spaces.Box(self.observe.low, self.observe.high, dtype=np.float32)
        self._renderer = None
        # Keep a drawable snapshot of each planning step (rendering, steps CSVs); off for training.
        self.record_frames = render_mode is not None
        # Keep the rear-axle positions of every substep of the last step (demonstration labels).
        self.record_trajectory = False
        self.trajectory: list[tuple[float, float]] = []
        self._frame: dict[str, Any] = {}

    # ------------------------------------------------------------------ set-up helpers

    def _make_controller(self):
        """One speed: the controller tracks env.speed unless its own `speed` is set explicitly (envs/config.py
        `controller_params`)."""
        cfg, ctrl = self.cfg.env, self.cfg.controller
        params = controller_params(ctrl.name, ctrl.params, cfg.speed, cfg.action, cfg.vehicle)
        return registry.make("controller", ctrl.name, vehicle=self.vehicle, dt=cfg.dt, **params)

    def _use_track(self, index: int) -> None:
        """Make pool track `index` current: reference path, pymunk world (built once per track and
        kept, like `_checkers`: reset sets its obstacles and car pose), time limit."""
        if index == self._track_index:
            return
        cfg = self.cfg.env
        self._track_index = index
        self.track = self.tracks[index]
        if index not in self._built:
            world = World(self.track.walls, self.vehicle, cfg.lidar_beams, math.radians(cfg.lidar_fov_deg),
                          cfg.lidar_range, cfg.lidar_offset, occupancy=self.track.occupancy)
            # a dynamic model's rear axle slides sideways: World.drive_car's gap bound then takes that in
            world.side_slip = getattr(cfg.vehicle, "model", "kinematic") != "kinematic"
            self._built[index] = (reference_path(self.track.waypoints), world)
        self.ref, self.world = self._built[index]
        # The time limit follows the speed actually driven (the controller's, see _make_controller).
        reference = cfg.speed if cfg.speed is not None else float(np.mean(self.track.waypoints[:, 2]))
        self.drive_speed = self._own_controller.cruise_speed(reference)
        self.time_limit = cfg.time_limit_s or (2.0 * cfg.laps * self.ref.length / max(self.drive_speed, 0.1) + 10.0)
        self._renderer = None

    @property
    def track_set(self) -> str:
        """The track, or the pool's tracks (comma-separated): what demonstrations were collected on."""
        return ",".join(t.name for t in self.tracks)

    def _clear_start(self, rng, start_s: float | None = None) -> float:
        """`start_s` (or a random arc length) where the car's footprint is clear of the walls."""
        checker = self._checkers[self._track_index]
        for _ in range(1000):
            s = float(rng.uniform(0.0, self.ref.length)) if start_s is None else start_s
            x, y, _, theta = self.ref.sample(np.array([s]))[0]
            if checker is None or checker.is_clear(x, y, theta):
                return s
            if start_s is not None:
                break
        raise TrackError(f"track {self.track.name}: no start pose with the car clear of the walls")

    def _load_obstacles(self) -> tuple[dict[str, np.ndarray], tuple[float, float]]:
        oc = self.cfg.obstacles
        size = (oc.size, oc.size)
        if oc.layout in ("none", "random"):
            return {}, size
        file = oc.file
        if file is None:
            if self.cfg.track.map is None or len(self.tracks) > 1:
                raise TrackError("obstacles.layout needs obstacles.file when the track has no map")
            file = Path(self.cfg.track.map).parent / "obstacles.yaml"
        layouts, size = load_layouts(file)
        for track, checker in zip(self.tracks, self._checkers):  # on every map the layout is used on
            check_layouts(layouts, size, checker, file, track.name)
        if oc.layout not in layouts:
            raise TrackError(f"obstacles.layout {oc.layout!r} is not in {file}; "
                             f"allowed: none, random, {', '.join(layouts)}")
        return layouts, size

    def _random_boxes(self, rng, count: int, start_s: float) -> np.ndarray:
        """`count` random passable boxes (envs/obstacles.py random_layout) for a start at `start_s`."""
        oc = self.cfg.obstacles
        lane = (self.vehicle.width + 2 * oc.passage_margin_m, self.vehicle.length)
        return random_layout(self.ref, count, rng, start_s, oc.min_spacing_m, oc.start_clearance_m,
                             oc.lateral_jitter_m, walls=self.track.walls, size=self._obstacle_size, lane=lane,
                             occluded=oc.occlusion)

    @property
    def obs_spec(self) -> dict[str, Any]:
        """Every setting that changes what a policy sees or what its action means (checked on load)."""
        return obs_spec_of(self.cfg.env)

    # ------------------------------------------------------------------ gym API

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        cfg, oc = self.cfg.env, self.cfg.obstacles
        rng = self.np_random
        if len(self.tracks) > 1:  # a pool: draw this episode's track (options={"track": k} picks one)
            k = (options or {}).get("track")
            if k is not None and not (isinstance(k, (int, np.integer)) and not isinstance(k, bool)
                                      and 0 <= k < len(self.tracks)):
                raise ValueError(f"reset options track: an index 0..{len(self.tracks) - 1} into the pool "
                                 f"({', '.join(t.name for t in self.tracks[:4])}, ...), got {k!r}")
            if k is None:
                self._resets += 1
                if self.cfg.track.order == "cycle":
                    k = self._resets
                elif self._draw_p is None:
                    k = rng.integers(len(self.tracks))
                else:
                    k = rng.choice(len(self.tracks), p=self._draw_p)
            self._use_track(int(k) % len(self.tracks))
        start_s = self._clear_start(rng, None if cfg.random_start else 0.0)
        if oc.layout == "random":
            count = draw_count(oc.count_choices, rng)
            if oc.count_length_m is not None:  # a density: boxes per count_length_m metres of raceline
                count = max(1, round(count * self.ref.length / oc.count_length_m))
            obstacles = self._random_boxes(rng, count, start_s)
        elif oc.layout == "none":
            obstacles = np.zeros((0, 2))
        else:
            obstacles = self._layouts[oc.layout]
            for _ in range(1000):
                if start_is_clear(self.ref, start_s, obstacles, oc.start_clearance_m):
                    break
                start_s = self._clear_start(rng)
            else:
                raise TrackError(f"no start pose clear of the obstacles of layout {oc.layout!r}")
        self.world.set_obstacles(obstacles, self._obstacle_size, moving=self.box_motion is not None)
        if cfg.randomize:  # drawn after the start and the boxes: the same episodes as without randomisation
            self.randomized = draw(cfg, rng)
            self._realism = Realism.of(cfg, self.randomized)
            if any(k in self.randomized for k in SINGLE_TRACK_ONLY):
                tyres = dataclasses.replace(cfg.vehicle.single_track(), **{k.split(".")[1]: self.randomized[k]
                                                                           for k in SINGLE_TRACK_ONLY if k in self.randomized})
                self.model = SingleTrackModel(self.vehicle, cfg.dt, single_track=tyres)
                self._compiled = compiled_substeps(self._own_controller, self.model, self.substeps)

        x, y, _, theta = self.ref.sample(np.array([start_s]))[0]
        self.model.reset(x, y, theta, v=cfg.start_speed)
        self.world.set_car_pose(x, y, theta)
        self.controller.reset()
        if self.opponents is not None:  # drawn after everything else: the same episodes as without them
            for attempt in range(100):
                try:
                    self.opponents.reset(rng, start_s, obstacles, self._obstacle_size)
                    break
                except BoxInTheWay as e:  # a random box with no room for an opponent beside it: another layout
                    if oc.layout != "random" or attempt == 99:
                        raise OpponentError(str(e)) from None
                    obstacles = self._random_boxes(rng, len(obstacles), start_s)
                    self.world.set_obstacles(obstacles, self._obstacle_size, moving=self.box_motion is not None)
        if self.box_motion is not None:  # the boxes' speeds and directions: the last draws of the reset
            self.box_motion.reset(rng, self.ref, obstacles, self._obstacle_size, self._checkers[self._track_index])
        if self._realism is not None:
            self._realism.reset(self.world.lidar, self.model, rng, cfg.lidar_range)

        self._s, self._idx, lateral = self.ref.project((x, y))
        self._ended = False
        self._progress = 0.0
        self._time = 0.0
        self._steps = 0
        self._lap_time = math.nan
        self._stats = {"cte_sum": abs(lateral), "cte_max": abs(lateral), "cte_n": 1, "abs_offset_sum": 0.0,
                       "offset_d2_sum": 0.0,
                       "min_clearance": self.world.obstacle_clearance(near=math.inf) if len(obstacles) else math.inf}
        # every pose of the episode, flat [x, y, theta, ...], for the wall clearance (a map's walls only)
        self._wall_poses = [x, y, theta] if self.track.occupancy is not None else None
        self.last_offsets = np.zeros(cfg.horizon)
        self.speed_ratio = 1.0
        obs = self._observe()
        self._frame = self._snapshot(np.zeros(cfg.horizon), self._horizon) if self.record_frames else {}
        # Layouts of different sizes (a count drawn per episode) batch in the vector envs (agents/vector.py)
        info = {"s": self._s, "start_s": start_s, "track": self.track.name, "obstacles": obstacles.copy()}
        if cfg.randomize:
            info["randomize"] = dict(self.randomized)
        return obs, info

    def step(self, action):
        if self._ended:  # gymnasium leaves this undefined; here it would keep counting laps and penalties
            raise RuntimeError("step() after the episode ended (terminated or truncated): call reset() first")
        cfg, rew = self.cfg.env, self.cfg.env.reward
        o = np.asarray(action, dtype=np.float64).reshape(-1)
        with_speed = cfg.action == "offsets_speed"
        if o.shape != (cfg.horizon + with_speed,):
            raise ValueError(f"action must have {cfg.horizon} offsets{' and a speed ratio' if with_speed else ''}, "
                             f"got shape {np.shape(action)}")
        if not np.isfinite(o).all():
            raise ValueError(f"action contains non-finite entries: {o.tolist()}")
        if with_speed:
            self.speed_ratio = min(max(float(o[-1]), cfg.min_speed_ratio), 1.0)
            o = o[:-1]
        o = np.minimum(np.maximum(o, -cfg.max_offset), cfg.max_offset)  # np.clip (finite o), 2x cheaper
        self.last_offsets = o
        modified = modified_path(self._horizon, o)
        if with_speed:
            modified[:, 2] *= self.speed_ratio
        self.controller.set_path(modified)

        model, world, controller = self.model, self.world, self.controller
        have_obstacles = len(world.obstacles) > 0
        survived, collided = 0, False
        trajectory = self.trajectory = [] if self.record_trajectory else None
        poses = [] if self.record_frames else None  # substep poses, for smooth videos
        opp_poses: list = []  # the opponents' at each substep (when recording)
        boxes = self.box_motion
        if boxes is not None:  # this step's box motion, interpolated over the substeps
            boxes.advance(self.substeps * cfg.dt)
        # surviving substep poses, for the clearance stat (moving boxes: taken at each substep instead)
        visited = [] if have_obstacles and boxes is None else None
        wall_poses = self._wall_poses
        control, drive, move = controller.control, model.step, world.drive_car  # bound once per step
        actuate = self._realism.actuate if self._realism is not None and self._realism.actuates else None
        opponents = self.opponents
        if opponents is not None:
            opponents.plan()
        # The compiled controller + model substeps (envs/fast_substeps.py, the same numbers) where only the path
        # and the car move them (the world never does: a contact ends the episode): each row is the car's state
        # after that substep.
        rows = clear = None
        if self._compiled is not None and poses is None and actuate is None and controller is self._own_controller:
            rows = self._compiled.run(controller.path, model)
            if rows is not None and visited is not None:
                visited = None  # the compiled clearance reads the rows (below)
            # Where the car is far from every wall, (static) box and other car, the world's queries are skipped:
            # they would find nothing (envs/free_space.py). All substeps clear and every other car far off (the
            # opponents then advance in one go, `Opponents.advance_far`): no loop at all.
            if rows is not None and boxes is None:
                n_clear = world.clear_substeps(self._compiled.out, self.substeps, self._compiled.clear,
                                               self._compiled.margin)
                if n_clear == self.substeps and self._all_clear(rows, wall_poses, trajectory):
                    survived = self.substeps
                elif n_clear:  # the loop below skips the clear substeps' queries
                    clear = self._compiled.clear.tolist()
                    margin = self._compiled.margin.tolist()
        k = -1 if survived == 0 else self.substeps - 1
        if opponents is not None and survived == 0:  # the loop queries pymunk: every car's body where it is
            opponents.sync_index()
        for k in range(k + 1, self.substeps):
            if rows is None:
                steer, speed = control(model.state)
                if k == 0 and poses is not None:  # poses is a list exactly when record_frames
                    self._frame = self._snapshot(o, modified)
                if actuate is not None:  # the command on its way to the car: delayed, through the gains
                    steer, speed = actuate(steer, speed)
            if opponents is not None:  # the other cars move first: the ego's query meets them where they are
                opponents.substep()
            if boxes is not None:
                world.move_obstacles(boxes.at((k + 1) / self.substeps))
            if rows is None:
                drive(steer, speed)
                x, y, theta = model.x, model.y, model.theta
            else:
                row = rows[k]
                x, y, theta = row[0], row[1], row[2]
            if clear is not None and clear[k] and (opponents is None or opponents.clear_of(x, y, margin[k])):
                world.pass_through(x, y, theta)
                touching = False
            else:
                touching = move(x, y, theta)  # pose set, then the shape query (and the sweep's, World.drive_car)
            if touching:  # where the car met the wall or box: the new pose, or the contact in its sweep
                x, y, theta = world.pose
                if rows is None:
                    model.x, model.y, model.theta = x, y, theta
            if wall_poses is not None:
                wall_poses += (x, y, theta)
            if trajectory is not None:
                trajectory.append((x, y))
            if poses is not None:
                poses.append((x, y, theta, model.v))
                if opponents is not None:
                    opp_poses.append([(c.x, c.y, c.theta, c.model.v) for c in opponents.cars])
            if touching or (k == 0 and world.car_in_solid()):  # see World.car_touches
                collided = True
                break
            survived += 1
            if visited is not None:
                visited.append((x, y, theta))
            elif boxes is not None and have_obstacles:
                self._stats["min_clearance"] = world.min_clearance_along([(x, y, theta)], self._stats["min_clearance"])
        if clear is not None:  # the body where the last substep left the car (pass_through leaves it behind)
            world.set_car_pose(*world.pose)
        if rows is not None:  # the car as the last substep left it (at the contact, if there was one)
            if have_obstacles and boxes is None:  # the clearance over the surviving substeps, as below
                self._stats["min_clearance"] = self._compiled.box_clearance(world, survived,
                                                                            self._stats["min_clearance"])
            row = rows[k]
            self._compiled.set_model(model, row)
            if collided:
                model.x, model.y, model.theta = x, y, theta
            controller.debug["lookahead_point"] = (row[6], row[7])
        if visited:  # the running minimum over the substeps, visiting only poses near a box (exact)
            self._stats["min_clearance"] = world.min_clearance_along(visited, self._stats["min_clearance"])
        if poses is not None:
            self._frame["substeps"] = np.array(poses, dtype=float).reshape(-1, 4)  # x, y, theta, v after each
            if opponents is not None:  # (n, k, 4) the opponents' x, y, theta, v after each
                self._frame["opponent_substeps"] = np.array(opp_poses, dtype=float).reshape(len(poses), -1, 4)
        if collided and have_obstacles:
            self._stats["min_clearance"] = min(self._stats["min_clearance"], max(world.obstacle_clearance(), 0.0))
        step_time = (survived + (1 if collided else 0)) * cfg.dt
        self._time += step_time
        self._steps += 1
        if opponents is not None:
            opponents.after_step(step_time, collided)

        s_new, self._idx, lateral = self.ref.project((model.x, model.y), hint=self._idx)
        ds = self.ref.advance(self._s, s_new)
        self._s = s_new
        goal = cfg.laps * self.ref.length
        lap_completed = False
        if not collided and self._progress + ds >= goal:
            frac = (goal - self._progress) / ds if ds > 0 else 1.0
            self._lap_time = self._time - step_time * (1.0 - frac)
            lap_completed = True
        self._progress += ds
        st = self._stats
        st["cte_sum"] += abs(lateral)
        st["cte_max"] = max(st["cte_max"], abs(lateral))
        st["cte_n"] += 1
        l1 = float(np.abs(o).sum())  # np.mean is this sum / n, bit for bit
        st["abs_offset_sum"] += l1 / len(o)
        d2 = np.abs(o[2:] - 2.0 * o[1:-1] + o[:-2])  # zig-zag of the plan along the horizon
        d2_sum = float(d2.sum())
        st["offset_d2_sum"] += d2_sum / len(d2) if len(d2) else 0.0

        terms = {
            "survival": rew.survival * survived * cfg.dt,
            "offset_l2": -rew.offset_l2 * math.sqrt(o @ o),
            "offset_l1": -rew.offset_l1 * l1,
            "smoothness": -rew.smoothness * d2_sum,
            "collision": -rew.collision if collided else 0.0,
            "progress": rew.progress * ds,
        }
        reward = float(sum(terms.values()))
        terminated = collided or lap_completed
        truncated = (not terminated) and self._time >= self.time_limit - 1e-9
        obs = self._observe()
        info = {"reward_terms": terms, "collided": collided, "lap_completed": lap_completed,
                "cte": abs(lateral), "progress": self._progress / goal, "sim_time": self._time}
        if terminated or truncated:
            info["episode_stats"] = self.episode_stats(collided, lap_completed)
            self._ended = True
        return obs, reward, terminated, truncated, info

    def _all_clear(self, rows: list, wall_poses: list | None, trajectory: list | None) -> bool:
        """A step whose substeps `World.clear_substeps` found clear, in one go: unless the first leaves the car
        in a wall (`car_in_solid`) or an opponent may come near (`Opponents.advance_far`, which then advances
        them); the car's body at the last pose, the poses recorded."""
        world, opponents = self.world, self.opponents
        if world.car_in_solid(rows[0][0], rows[0][1]):
            return False
        if opponents is not None and not opponents.advance_far(world.pose, rows, self.substeps):
            return False
        last = rows[-1]
        world.set_car_pose(last[0], last[1], last[2])
        if wall_poses is not None:
            wall_poses += self._compiled.out[:, :3].ravel().tolist()
        if trajectory is not None:
            trajectory += [(r[0], r[1]) for r in rows]
        return True

    def episode_stats(self, collided: bool, lap_completed: bool) -> dict[str, Any]:
        """The per-episode figures of episodes.csv (envs/episode_stats.py)."""
        return episode_stats(self, collided, lap_completed)

    # ------------------------------------------------------------------ observation

    @property
    def reference_speed_max(self) -> float:
        """The fastest speed the horizon path is cut for (env.speed, or the raceline's top vx)."""
        return self.cfg.env.speed or float(max(t.waypoints[:, 2].max() for t in self.tracks))

    def _observe(self) -> np.ndarray:
        """Cut the horizon path at the current pose, then the observation (lidar cast at most once)."""
        cfg = self.cfg.env
        speed = cfg.speed if cfg.speed is not None else float(self.ref.sample(np.array([self._s]))[0, 2])
        self._horizon = self.ref.horizon(self._s, speed * cfg.predict_time, cfg.horizon, speed)
        r = self._realism
        self._scan = None if r is None else r.observe(self.model)  # the sensed scan (noise, delay)
        self._filtered = None
        return self.observe()

    def scan(self) -> np.ndarray:
        """The lidar ranges at the current planning step (cast once per step, on first use)."""
        if self._scan is None:
            m = self.model
            self._scan = self.world.lidar.scan(m.x, m.y, m.theta)
        return self._scan

    def policy_scan(self) -> np.ndarray:
        """The scan as the policy sees it: `scan()` through `env.lidar_filter` (pwl/core/scans.py)."""
        if self.cfg.env.lidar_filter == "none":
            return self.scan()
        if self._filtered is None:
            self._filtered = fill_dropouts(self.scan(), self.cfg.env.lidar_range)
        return self._filtered

    @property
    def local_horizon_path(self) -> np.ndarray:
        """The current horizon path in the car frame (H, 2), as the policy sees it."""
        m = self.model
        return world_to_car(self._horizon, (m.x, m.y, m.theta))

    @property
    def horizon_path(self) -> np.ndarray:
        """The current horizon path t_h in the world frame (H, 4) [x, y, v, theta]."""
        return self._horizon

    # ------------------------------------------------------------------ rendering

    def _snapshot(self, offsets: np.ndarray, modified: np.ndarray) -> dict[str, Any]:
        """The planning step as decided: pose, horizon path, offsets, modified path, controller aims.

        `step` adds `substeps`: (n, 4) [x, y, theta, v] after each simulated substep (dt apart)."""
        m = self.model
        scan = self.scan()
        frame = {
            "t": self._time, "x": m.x, "y": m.y, "theta": m.theta, "v": m.v, "steer": m.steer,
            "offsets": np.array(offsets, dtype=float),
            "horizon_path": self._horizon[:, :2].copy(),
            "modified_path": modified[:, :2].copy(),
            "lidar": np.array(scan, dtype=float),
        }
        for key, value in self.controller.debug.items():  # lookahead_point, predicted_path, reference_path, ...
            frame[key] = np.array(value, dtype=float)
        if self.opponents is not None:  # (k, 7) [x, y, theta, v, front, rear, half_width] and their trails
            frame["opponents"] = self.opponents.frame()
        if self.box_motion is not None:  # the moving boxes' centres at the planning step
            frame["box_centres"] = self.world.obstacles.copy()
        return frame

    def frame_data(self) -> dict[str, Any]:
        """The last planning step (see `_snapshot`); needs `record_frames` (on when rendering)."""
        if not self._frame:
            raise RuntimeError("no frame recorded: set env.unwrapped.record_frames = True before reset()")
        return self._frame

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from envs.render import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.track, self.world.lidar)
        return self._renderer.draw(self.frame_data(), self.world.obstacle_corners(), self.vehicle)
