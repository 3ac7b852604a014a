"""The env's configuration: defaults that run out of the box on skir, validated overrides.

The same sections appear in an experiment YAML (`track`, `obstacles`, `env`, `controller`) and in
`gym.make("pwl/PathPlanning-v0", config={...})`. Unknown keys and wrong types are errors.

The env-facing sections; `pwl/app/pipeline/config.py` is the same concept one level up: the whole experiment file,
which embeds these.
"""
from __future__ import annotations

from dataclasses import asdict, fields
from pathlib import Path
from typing import Annotated, Literal, Optional

import pydantic

from envs.realism import LidarNoiseConfig, check_randomize
from envs.single_track import GRAVITY, Pacejka, SingleTrackParams
from pwl.core import registry
from pwl.core.errors import UserError
from pwl.core.interfaces import StrictModel, VehicleParams
from pwl.core.paths import SKIR

ObservationPart = Literal["lidar", "horizon_path", "pose", "prev_offsets", "lidar_history", "ego_speed",
                          "moving_objects"]


class TrackConfig(StrictModel):
    """Where the track comes from: a ROS map (walls) and a raceline or centerline CSV, or a pool.

    The skir defaults apply only when `track` is absent: a section naming any of map, raceline,
    centerline or pool gets no default for the others (`{map: X, centerline: Y}` drives Y on X,
    `{raceline: Y}` drives Y with no map: no walls). A pool is a list of
    track folders or glob patterns (`track: [a, b]`, `track: "gen/*"` or `track: {pool: [...]}`);
    each episode draws one of its tracks (env seed).
    """

    map: Optional[Path] = SKIR / "skir_map.yaml"
    raceline: Optional[Path] = SKIR / "skir_raceline.csv"
    centerline: Optional[Path] = None
    name: Optional[str] = None
    pool: Optional[list[Path]] = None
    order: Literal["random", "cycle"] = "random"  # a pool's track per episode: seeded draw, or each in turn
    # order random: relative draw weights by track (folder) name, 1 for a track not named ({skir: 8})
    weights: dict[str, Annotated[float, pydantic.Field(ge=0)]] = {}
    clearance_margin: float = pydantic.Field(0.02, ge=0)  # m, car body to wall along the line (track check)

    @pydantic.model_validator(mode="before")
    @classmethod
    def _defaults_only_when_absent(cls, data):
        if isinstance(data, (str, Path)):
            data = [data]
        if isinstance(data, (list, tuple)):
            data = {"pool": list(data)}
        if isinstance(data, dict) and any(k in data for k in ("map", "raceline", "centerline", "pool", "generate")):
            data = dict(data)  # a track named in part is that track: none of skir's files fill the rest
            data.setdefault("raceline", None)
            data.setdefault("map", None)
        return data

    @pydantic.model_validator(mode="after")
    def _needs_waypoints(self):
        if self.pool is not None:
            if not self.pool:
                raise ValueError("track.pool is empty")
            if self.map is not None or self.raceline is not None or self.centerline is not None:
                raise ValueError("track.pool names whole track folders: drop track.map/raceline/centerline")
        elif self.raceline is None and self.centerline is None and getattr(self, "generate", None) is None:
            raise ValueError("track needs a raceline or a centerline (or raceline: optimize)")
        return self


class CountRange(StrictModel):
    """`count: {min: 2, max: 4}`: a uniform draw from min..max (inclusive) per episode."""

    min: int = pydantic.Field(ge=0, le=1000)
    max: int = pydantic.Field(ge=0, le=1000)


def count_choices(c) -> list[int]:
    """The counts an episode may draw from (uniformly) for a `count` setting: an int (one entry), a range
    `[lo, hi]` or `{min, max}` (inclusive), `{choices: [...]}` or a list of 3 or more."""
    if isinstance(c, int):
        return [c]
    if isinstance(c, CountRange):
        return list(range(c.min, c.max + 1))
    if isinstance(c, dict):
        return list(c["choices"])
    return list(range(c[0], c[1] + 1)) if len(c) == 2 else list(c)


def draw_count(choices: list[int], rng) -> int:
    """One count of `choices` from `rng`; a fixed count draws nothing (the same streams as without a draw)."""
    return choices[0] if len(choices) == 1 else int(choices[rng.integers(len(choices))])


class BoxMotion(StrictModel):
    """Moving boxes (envs/moving_boxes.py): `along` the raceline, or `across` the track from wall to wall and
    back, each at a speed drawn per episode from `speed` [lo, hi] m/s."""

    kind: Literal["along", "across"]
    speed: tuple[float, float] = (0.3, 0.6)

    @pydantic.field_validator("speed")
    @classmethod
    def _speed(cls, v):
        if not 0 <= v[0] <= v[1] <= 20:
            raise ValueError(f"[lo, hi] with 0 <= lo <= hi <= 20 m/s, got {list(v)}")
        return v


class ObstaclesConfig(StrictModel):
    """Box obstacles: `layout: none | <name in file> | random` (random: `count` boxes per episode).

    `count`: an int, a range `[lo, hi]` / `{min: lo, max: hi}` (inclusive), or `{choices: [a, b, ...]}`
    (also a list of 3 or more: `[2, 3, 5]`), drawn per episode from the env's generator, and scaled
    with the track's length if `count_length_m` is set. Random
    layouts leave a lane of car width + 2 `passage_margin_m` beside every box (redrawn otherwise).
    """

    layout: str = "none"
    file: Optional[Path] = None  # default: obstacles.yaml next to the track's map
    count: int | list[int] | CountRange | dict[Literal["choices"], list[int]] = 0
    passage_margin_m: float = pydantic.Field(0.1, ge=0, le=10)
    size: float = pydantic.Field(0.35, gt=0, le=10)
    min_spacing_m: float = pydantic.Field(3.0, gt=0, le=1000)
    start_clearance_m: float = pydantic.Field(2.0, ge=0, le=1000)
    lateral_jitter_m: float = pydantic.Field(0.0, ge=0, le=10)
    # random: the drawn count is per this many metres of raceline (a track of length L gets
    # max(1, round(count * L / count_length_m)) boxes): one density on a pool of short and long tracks
    count_length_m: Optional[float] = pydantic.Field(None, gt=0, le=1e6)
    # random: this share of the layouts puts one box where a wall hides it from the raceline point
    # occluded_view_m before it (envs/obstacles.py occluded_layout); the eval stage draws without it
    occluded_share: float = pydantic.Field(0.0, ge=0, le=1)
    motion: Optional[BoxMotion] = None  # moving boxes; None: static
    occluded_view_m: float = pydantic.Field(3.0, gt=0, le=100)

    @pydantic.model_validator(mode="after")
    def _occluded_for_random(self):
        if self.motion is not None and self.layout == "none":
            raise ValueError("motion moves the boxes of a layout: set obstacles.layout too (random or a named one)")
        if self.occluded_share > 0 and self.layout != "random":
            raise ValueError(f"occluded_share {self.occluded_share:g} is only read by layout 'random' "
                             f"(layout is {self.layout!r})")
        return self

    @property
    def occlusion(self) -> tuple[float, float] | None:
        """(occluded_share, occluded_view_m) for envs.obstacles.random_layout; None when off."""
        return (self.occluded_share, self.occluded_view_m) if self.occluded_share > 0 else None

    @pydantic.model_validator(mode="after")
    def _count_for_random(self):
        choices = self.count_choices
        if not choices:
            raise ValueError(f"obstacles.count: empty range {self.count!r} (needs lo <= hi)")
        if any(not 0 <= c <= 1000 for c in choices):
            raise ValueError(f"obstacles.count: every count must be in 0..1000, got {self.count!r}")
        if self.layout == "random" and min(choices) < 1:
            raise ValueError("layout 'random' needs obstacles.count >= 1")
        if self.layout != "random" and "count" in self.model_fields_set and choices != [0]:
            # eval.obstacles replaces obstacles whole: `eval.obstacles.count=3` alone would evaluate without boxes
            raise ValueError(f"count {self.count!r} is only read by layout 'random' (layout is {self.layout!r}): "
                             "set layout: random too")
        return self

    @property
    def count_choices(self) -> list[int]:
        """The counts an episode may draw from (uniformly); one entry for a fixed count."""
        return count_choices(self.count)


# ---- other cars (envs/opponents.py)


class OpponentError(UserError):
    """Opponents that cannot be placed or driven on this track."""


def _range(lo_name: str):
    def check(v: tuple[float, float]) -> tuple[float, float]:
        if v[0] > v[1]:
            raise ValueError(f"{lo_name}: [lo, hi] needs lo <= hi, got {list(v)}")
        return v
    return check


class OpponentSpeed(StrictModel):
    """The opponent's speed, drawn per episode and car: `ratio` x the ego's reference speed at the opponent's
    place (env.speed, or the raceline's vx there with env.speed: null: the profile scaled), or `mps`."""

    ratio: Optional[tuple[float, float]] = None
    mps: Optional[tuple[float, float]] = None

    @pydantic.model_validator(mode="after")
    def _one(self):
        given = [k for k in ("ratio", "mps") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"needs exactly one of ratio, mps (got {', '.join(given) or 'none'})")
        lo, hi = getattr(self, given[0])
        if not 0 < lo <= hi or hi > (5.0 if given[0] == "ratio" else 100.0):
            raise ValueError(f"{given[0]}: [lo, hi] with 0 < lo <= hi <= "
                             f"{5 if given[0] == 'ratio' else 100}, got {[lo, hi]}")
        return self


class BrakeConfig(StrictModel):
    """Random braking: events start at `rate_per_s` (Poisson), each `duration_s` at `to_ratio` of the speed."""

    rate_per_s: float = pydantic.Field(0.1, ge=0, le=100)
    to_ratio: float = pydantic.Field(0.3, ge=0, le=1)
    duration_s: float = pydantic.Field(1.0, gt=0, le=100)


class OpponentsConfig(StrictModel):
    """Other cars on the track (module docstring); `count: 0` (the default) is an empty track."""

    count: int | list[int] | dict[Literal["choices"], list[int]] = 0
    line: Literal["raceline", "centerline", "lane"] = "raceline"
    lane_offset_m: float = pydantic.Field(0.0, ge=-10, le=10)  # line: lane, to the left of the raceline
    line_file: Optional[Path] = None  # line: centerline; default: the *_centerline.csv beside the raceline
    speed: OpponentSpeed = OpponentSpeed(ratio=(0.5, 0.7))
    gap_m: tuple[float, float] = (3.0, 8.0)
    behaviour: Literal["line", "block"] = "line"
    block_range_m: float = pydantic.Field(2.0, gt=0, le=100)  # also what "caught" means (episodes.csv)
    block_lateral_speed_mps: float = pydantic.Field(0.5, gt=0, le=100)
    block_max_offset_m: float = pydantic.Field(0.5, ge=0, le=10)
    brake: Optional[BrakeConfig] = None
    lookahead_m: float = pydantic.Field(0.8, gt=0, le=100)  # of the opponents' Pure Pursuit
    control_hz: float = pydantic.Field(20.0, gt=0, le=10_000)  # the opponents' controller and model rate
    controller: str = "pure_pursuit"
    wall_margin_m: float = pydantic.Field(0.05, ge=0, le=10)  # opponents' footprint to walls and boxes, at least
    # the opponents' footprint and limits; default: the ego's (env.vehicle)
    length: Optional[float] = pydantic.Field(None, gt=0, le=20)
    width: Optional[float] = pydantic.Field(None, gt=0, le=10)

    _gap = pydantic.field_validator("gap_m")(_range("gap_m"))

    @pydantic.model_validator(mode="after")
    def _checks(self):
        choices = self.count_choices
        if not choices or any(not 0 <= c <= 20 for c in choices):
            raise ValueError(f"count: every count must be in 0..20, got {self.count!r}")
        if self.gap_m[0] <= 0:
            raise ValueError(f"gap_m: the gaps must be > 0 m, got {list(self.gap_m)}")
        if self.line != "lane" and self.lane_offset_m != 0.0:
            raise ValueError(f"lane_offset_m is only read by line: lane (line is {self.line})")
        if self.line != "centerline" and self.line_file is not None:
            raise ValueError(f"line_file is only read by line: centerline (line is {self.line})")
        return self

    @property
    def count_choices(self) -> list[int]:
        return count_choices(self.count)

    @property
    def enabled(self) -> bool:
        return max(self.count_choices) > 0

    def vehicle(self, ego: VehicleParams) -> VehicleParams:
        """The opponents' car: the ego's, with `length` / `width` if given."""
        import dataclasses

        out = dataclasses.replace(ego, **{k: getattr(self, k) for k in ("length", "width") if getattr(self, k)})
        if out.length < out.wheelbase:
            raise OpponentError(f"opponents.length {out.length:g} is shorter than the wheelbase {out.wheelbase:g}")
        return out


class RewardConfig(StrictModel):
    """Coefficients of the named reward terms (paper eq. 10 with the extra L1 term)."""

    survival: float = 100.0  # per simulated second survived (= 1 per 0.01 s substep)
    offset_l2: float = 1.0  # times -||o||_2
    offset_l1: float = 0.0  # times -||o||_1 (1.0 in the nudging experiments)
    collision: float = 1000.0  # paid once, on collision
    progress: float = 0.0  # per metre of raceline progress (off in the paper)
    smoothness: float = 0.0  # times -sum |o[i+1] - 2 o[i] + o[i-1]| (zig-zag of the plan; issue 9)


class PacejkaAxle(StrictModel):
    """Magic formula coefficients of one axle (envs/single_track.py `Pacejka`)."""

    B: float = pydantic.Field(gt=0, le=1000)  # stiffness factor (1/rad)
    C: float = pydantic.Field(gt=0, le=10)  # shape factor
    D: float = pydantic.Field(gt=0, le=10)  # peak factor: peak force / (mu x vertical load)
    E: float = pydantic.Field(ge=-100, le=10)  # curvature factor


class PacejkaConfig(StrictModel):
    """`tyre: pacejka`'s coefficients per axle (defaults: ForzaETH's NUC2 identification, envs/single_track.py)."""

    front: PacejkaAxle = PacejkaAxle(**asdict(SingleTrackParams.front))
    rear: PacejkaAxle = PacejkaAxle(**asdict(SingleTrackParams.rear))


class VehicleConfig(StrictModel):
    """The car (pwl.core.interfaces.VehicleParams): used by the model, the controllers, the collision
    footprint, the raceline's clearance and the track checks; and the model that moves it: `kinematic`
    (envs/vehicle.py) or `single_track` (envs/single_track.py, with the parameters below lf, lr, max_steer,
    max_steer_rate, max_accel (its a_max), v_min and v_max)."""

    lf: float = pydantic.Field(VehicleParams.lf, gt=0, le=10)
    lr: float = pydantic.Field(VehicleParams.lr, gt=0, le=10)
    width: float = pydantic.Field(VehicleParams.width, gt=0, le=10)
    length: float = pydantic.Field(VehicleParams.length, gt=0, le=20)
    max_steer: float = pydantic.Field(VehicleParams.max_steer, gt=0, lt=1.5)
    max_steer_rate: float = pydantic.Field(VehicleParams.max_steer_rate, gt=0, le=100)
    max_accel: float = pydantic.Field(VehicleParams.max_accel, gt=0, le=100)
    v_min: float = pydantic.Field(VehicleParams.v_min, ge=-100, le=0)
    v_max: float = pydantic.Field(VehicleParams.v_max, gt=0, le=100)
    model: Literal["kinematic", "single_track"] = "kinematic"
    # single_track only (CommonRoad's ST model with f1tenth_gym's F1TENTH parameters, envs/single_track.py)
    tyre: Literal["linear", "pacejka"] = "linear"
    mu: float = pydantic.Field(SingleTrackParams.mu, gt=0, le=10)  # friction coefficient
    C_Sf: float = pydantic.Field(SingleTrackParams.C_Sf, gt=0, le=1000)  # cornering stiffness per unit load, 1/rad
    C_Sr: float = pydantic.Field(SingleTrackParams.C_Sr, gt=0, le=1000)
    h: float = pydantic.Field(SingleTrackParams.h, ge=0, le=10)  # centre of gravity height, m
    m: float = pydantic.Field(SingleTrackParams.m, gt=0, le=1e5)  # mass, kg
    I_z: float = pydantic.Field(SingleTrackParams.I_z, gt=0, le=1e6)  # yaw inertia, kg m^2
    v_switch: float = pydantic.Field(SingleTrackParams.v_switch, gt=0, le=100)  # m/s, see accel_constraint
    pacejka: PacejkaConfig = PacejkaConfig()
    # actuation errors (envs/realism.py): the car steers steer_gain x command + steer_offset_rad, drives speed_gain x command
    steer_gain: float = pydantic.Field(1.0, gt=0, le=10)
    steer_offset_rad: float = pydantic.Field(0.0, ge=-1.5, le=1.5)
    speed_gain: float = pydantic.Field(1.0, gt=0, le=10)

    @pydantic.model_validator(mode="after")
    def _fits(self):
        if self.length < self.lf + self.lr:
            raise ValueError(f"vehicle.length {self.length} is shorter than the wheelbase lf + lr")
        if self.model == "single_track":  # load transfer at full acceleration / braking must leave both axles loaded
            for axle, arm in (("front", self.lr), ("rear", self.lf)):
                if self.max_accel * self.h >= GRAVITY * arm:
                    raise ValueError(f"vehicle.h {self.h:g}: at max_accel {self.max_accel:g} the load transfer "
                                     f"lifts the {axle} axle (needs max_accel x h < g x {'lr' if axle == 'front' else 'lf'})")
        return self

    @property
    def params(self) -> VehicleParams:
        """The car's geometry and limits (the fields VehicleParams has)."""
        return VehicleParams(**self.geometry())

    def geometry(self) -> dict:
        """The VehicleParams entries: what the obs spec records as `vehicle` (for every model)."""
        return {f.name: getattr(self, f.name) for f in fields(VehicleParams)}

    def single_track(self) -> SingleTrackParams:
        """The single-track model's own parameters."""
        pj = self.pacejka
        return SingleTrackParams(mu=self.mu, C_Sf=self.C_Sf, C_Sr=self.C_Sr, h=self.h, m=self.m, I_z=self.I_z,
                                 v_switch=self.v_switch, tyre=self.tyre, front=Pacejka(**pj.front.model_dump()),
                                 rear=Pacejka(**pj.rear.model_dump()))

    def steady_cornering(self) -> dict[str, float]:
        """The car's steady cornering for a controller's prediction model (controllers/mpc.py `steady_state`):
        the understeer gradient K [rad per m/s^2] (the circle's curvature tan(delta) / (L + K v^2)) and the rear
        axle's slip angle per m/s^2 of lateral acceleration, from the tyres' cornering stiffness per unit load
        (linear: C_S; Pacejka: the slope at zero slip, B C D) with the static loads. Zeros for the kinematic car."""
        if self.model == "kinematic":
            return {"understeer_gradient": 0.0, "rear_slip_gain": 0.0}
        if self.tyre == "linear":
            front, rear = self.C_Sf, self.C_Sr
        else:
            front, rear = (t.B * t.C * t.D for t in (self.pacejka.front, self.pacejka.rear))
        grip = self.mu * GRAVITY
        return {"understeer_gradient": (1.0 / front - 1.0 / rear) / grip, "rear_slip_gain": 1.0 / (rear * grip)}

    def model_spec(self) -> dict | None:
        """What a policy's spec records of the model (`vehicle_model`): None for the kinematic model (specs
        from before the single-track model hold no such entry), else the model and all its parameters."""
        if self.model == "kinematic":
            return None
        keep = ("model", "tyre", "mu", "C_Sf", "C_Sr", "h", "m", "I_z", "v_switch", "pacejka")
        return {k: v for k, v in self.model_dump().items() if k in keep}


def controller_params(name: str, params: dict, speed: float | None, action: str, vehicle: VehicleConfig) -> dict:
    """The parameters an env builds controller `name` with: `params`, plus what it left to the env (None):
    `speed` = env.speed (with `action: offsets`; with offsets_speed the controller drives the path's scaled
    speed), and a prediction model's car constants (`understeer_gradient`, `rear_slip_gain`) = the env's car."""
    params = dict(params)
    fields_ = getattr(registry.params_model("controller", name), "model_fields", {})
    if params.get("speed") is None and speed is not None and "speed" in fields_ and action == "offsets":
        params["speed"] = speed
    for key, value in vehicle.steady_cornering().items():
        if key in fields_ and params.get(key) is None:
            params[key] = value
    return params


def vehicle_spec(vehicle: VehicleConfig) -> dict:
    """The obs spec's vehicle entries: `vehicle` (the geometry) and, for a dynamic model, `vehicle_model`."""
    model = vehicle.model_spec()
    return {"vehicle": vehicle.geometry(), **({"vehicle_model": model} if model is not None else {})}


class EnvConfig(StrictModel):
    """Planning loop, sensors, action bounds and episode limits."""

    planner_hz: float = pydantic.Field(10.0, gt=0, le=1000)
    dt: float = pydantic.Field(0.01, ge=1e-4, le=1)
    horizon: int = pydantic.Field(10, ge=2, le=1000)
    predict_time: float = pydantic.Field(1.0, gt=0, le=100)
    speed: Optional[float] = pydantic.Field(2.0, gt=0, le=100)  # the reference speed; None: the raceline's vx
    speed_scale: float = pydantic.Field(1.0, gt=0, le=10)  # with speed: null, this fraction of the raceline's vx
    lidar_beams: int = pydantic.Field(108, ge=1, le=10_000)
    lidar_fov_deg: float = pydantic.Field(270.0, gt=0, le=360)
    lidar_range: float = pydantic.Field(30.0, gt=0, le=1000)
    lidar_offset: float = pydantic.Field(0.0, ge=-20, le=20)  # m ahead of the rear axle
    max_offset: float = pydantic.Field(1.0, gt=0, le=10)
    laps: int = pydantic.Field(1, ge=1, le=1000)
    time_limit_s: Optional[float] = pydantic.Field(None, gt=0, le=1e6)  # None: 2x the nominal lap time + 10 s
    start_speed: float = pydantic.Field(0.0, ge=0, le=100)
    random_start: bool = True
    observation: list[ObservationPart] = ["lidar", "horizon_path", "pose"]
    # scans in the observation component lidar_history (newest first; 1: the same values as lidar)
    lidar_history: int = pydantic.Field(2, ge=1, le=16)
    # objects in the observation component moving_objects (the scan's tracked obstacle clusters, nearest first)
    moving_objects: int = pydantic.Field(3, ge=1, le=16)
    reward: RewardConfig = RewardConfig()
    vehicle: VehicleConfig = VehicleConfig()
    # sensor and actuation realism, domain randomisation (envs/realism.py); all off by default
    lidar_noise: Optional[LidarNoiseConfig] = None
    # what the policy's lidar passes through first (pwl/core/scans.py): fill_dropouts fills a no-return beam
    # beside a return with the nearer neighbour's range; the car-side pipeline applies the same filter
    lidar_filter: Literal["none", "fill_dropouts"] = "none"
    observation_delay_s: float = pydantic.Field(0.0, ge=0, le=10)  # rounded to whole planning periods
    control_delay_s: float = pydantic.Field(0.0, ge=0, le=10)  # rounded to whole substeps (dt)
    randomize: dict[str, tuple[float, float]] = {}  # {dotted env key: [lo, hi]}, drawn per episode
    # offsets_speed: one more action entry, the speed as a fraction in [min_speed_ratio, 1] of the reference
    action: Literal["offsets", "offsets_speed"] = "offsets"
    min_speed_ratio: float = pydantic.Field(0.2, ge=0, le=1)

    @pydantic.model_validator(mode="after")
    def _randomize(self):
        check_randomize(self)
        return self

    @pydantic.model_validator(mode="after")
    def _substeps(self):
        n = 1.0 / (self.planner_hz * self.dt)
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ValueError(f"1 / (planner_hz * dt) must be a whole number of substeps, got {n:g}")
        if round(n) > 10_000:
            raise ValueError(f"1 / (planner_hz * dt) = {n:g} substeps per planning step; at most 10000")
        if self.predict_time < 1.0 / self.planner_hz - 1e-9:  # the car would drive past its plan's end
            raise ValueError(f"predict_time {self.predict_time:g} s is shorter than a planning period "
                             f"(1 / planner_hz = {1.0 / self.planner_hz:g} s): the car would drive past the end "
                             "of each plan before the next")
        if not self.observation:
            raise ValueError("observation needs at least one component")
        twice = sorted({o for o in self.observation if self.observation.count(o) > 1})
        if twice:
            raise ValueError(f"observation: {', '.join(twice)} listed twice")
        if self.lidar_history != 2 and "lidar_history" not in self.observation:  # 2: the default (dumped configs)
            raise ValueError(f"lidar_history {self.lidar_history} is only read by the observation component "
                             "lidar_history: add it to env.observation")
        if self.moving_objects != 3 and "moving_objects" not in self.observation:  # 3: the default
            raise ValueError(f"moving_objects {self.moving_objects} is only read by the observation component "
                             "moving_objects: add it to env.observation")
        if self.time_limit_s is not None and self.time_limit_s < 1.0 / self.planner_hz - 1e-9:
            raise ValueError(f"time_limit_s {self.time_limit_s:g} s is shorter than one planning step "
                             f"(1 / planner_hz = {1.0 / self.planner_hz:g} s)")
        if self.speed_scale != 1.0 and self.speed is not None:
            raise ValueError(f"speed_scale {self.speed_scale:g} scales the raceline's speed profile, which only "
                             f"env.speed: null drives (env.speed is {self.speed:g})")
        if self.min_speed_ratio != type(self).model_fields["min_speed_ratio"].default and self.action != "offsets_speed":
            raise ValueError(f"min_speed_ratio {self.min_speed_ratio:g} is only read by action: offsets_speed")
        for key in ("speed", "start_speed"):
            if (getattr(self, key) or 0.0) > self.vehicle.v_max:
                raise ValueError(f"{key} {getattr(self, key)} exceeds vehicle.v_max {self.vehicle.v_max}")
        return self

    @property
    def substeps(self) -> int:
        return int(round(1.0 / (self.planner_hz * self.dt)))


class ControllerConfig(registry.RegisteredConfig):
    """`name` of a registered controller plus its own parameters (validated once by its Params)."""

    kind = "controller"
    name: str = "pure_pursuit"


class PathEnvConfig(StrictModel):
    """Everything the env reads: the env-facing sections of an experiment."""

    model_config = pydantic.ConfigDict(**StrictModel.model_config, title="env config")  # how its errors begin

    track: TrackConfig = pydantic.Field(default_factory=TrackConfig)
    obstacles: ObstaclesConfig = pydantic.Field(default_factory=ObstaclesConfig)
    env: EnvConfig = pydantic.Field(default_factory=EnvConfig)
    controller: ControllerConfig = pydantic.Field(default_factory=ControllerConfig)
    opponents: OpponentsConfig = pydantic.Field(default_factory=OpponentsConfig)  # other cars (envs/opponents.py)

    @pydantic.model_validator(mode="after")
    def _controller_speed(self):
        speed, v_max = self.controller.params.get("speed"), self.env.vehicle.v_max
        if self.obstacles.motion is not None and self.opponents.enabled:
            raise ValueError("obstacles.motion and opponents: the opponents bend round where boxes stand, not round "
                             "moving ones; use one of the two")
        if speed is not None and self.env.action == "offsets_speed":
            raise ValueError(f"controller.speed {speed:g} fixes the speed that env.action offsets_speed decides: "
                             "drop controller.speed (env.speed is the reference)")
        if speed is not None and speed > v_max:  # as env.speed (EnvConfig): the car would never reach it
            raise ValueError(f"controller.speed {speed} exceeds env.vehicle.v_max {v_max}")
        return self


class EnvConfigError(UserError):
    """A bad env config (`gym.make("pwl/PathPlanning-v0", config=...)`), in one line naming the key."""


def parse_env_config(config) -> PathEnvConfig:
    """`config` (a PathEnvConfig, a dict of sections, or None) as a PathEnvConfig; EnvConfigError in
    one line (pydantic's own message spans several) for anything else."""
    if isinstance(config, PathEnvConfig):
        return config
    if config is None:
        config = {}
    if not isinstance(config, dict):
        raise EnvConfigError(f"env config must be a mapping of sections ({', '.join(PathEnvConfig.model_fields)}), "
                             f"got {type(config).__name__}")
    try:
        return PathEnvConfig(**config)
    except pydantic.ValidationError as e:
        err, more = e.errors()[0], e.error_count() - 1
        loc = ".".join(str(p) for p in err["loc"])
        raise EnvConfigError(f"env config: {loc + ': ' if loc else ''}{err['msg'].removeprefix('Value error, ')}"
                             + (f" (and {more} more)" if more else "")) from None
