"""Sensor and actuation realism, and domain randomisation (docs/experiments.md, docs/deploy.md).

Everything here changes only what the policy and the controller sense, or what reaches the actuators;
the collision test and the clearance statistics always use the true pose and the true walls.

- `env.lidar_noise: {std_m, dropout, range_scale, angle_offset_rad}`: each beam reads
  `clip(range_scale x r + N(0, std_m^2), 0, lidar_range)`, a share `dropout` of the beams reads
  `lidar_range` (no return), and the scanner is cast `angle_offset_rad` off the car's heading (a yaw
  misalignment: the policy still takes beam i to be at its nominal angle).
- `env.observation_delay_s`: the observation's lidar is the scan of `round(delay x planner_hz)` planning
  steps ago (a ring buffer filled with the reset scan).
- `env.control_delay_s`: the controller's (steer, speed) commands reach the car `round(delay / dt)`
  substeps late (a FIFO filled, at reset, with the reset state's steering angle and speed).
- `env.vehicle.steer_gain`, `steer_offset_rad`, `speed_gain`: the car steers towards
  `steer_gain x command + steer_offset_rad` and drives towards `speed_gain x command`.
- `env.randomize: {<dotted env key>: [lo, hi]}`: each of those numeric keys (and, for the single-track model,
  `vehicle.mu` and `vehicle.m`) drawn uniformly per episode at reset from the env's seeded generator.

Every random draw comes from the env's `np_random`, so episodes stay reproducible by seed.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
import pydantic

from pwl.core.interfaces import StrictModel


class LidarNoiseConfig(StrictModel):
    """`env.lidar_noise`: range noise, dropouts, a range scale error and a scanner yaw offset."""

    std_m: float = pydantic.Field(0.0, ge=0, le=10)  # Gaussian range noise (m, standard deviation)
    dropout: float = pydantic.Field(0.0, ge=0, le=1)  # share of the beams that read max range
    range_scale: float = pydantic.Field(1.0, gt=0, le=10)  # the sensor reads range_scale x the true range
    angle_offset_rad: float = pydantic.Field(0.0, ge=-math.pi, le=math.pi)  # scanner yaw against the heading


# The keys env.randomize may draw: section (None: EnvConfig itself) and field. Single-track only: mu, m.
RANDOMIZABLE = ("lidar_noise.std_m", "lidar_noise.dropout", "lidar_noise.range_scale", "lidar_noise.angle_offset_rad",
                "observation_delay_s", "control_delay_s", "vehicle.steer_gain", "vehicle.steer_offset_rad",
                "vehicle.speed_gain", "vehicle.mu", "vehicle.m")
SINGLE_TRACK_ONLY = ("vehicle.mu", "vehicle.m")


def _field(env_cfg, key: str):
    """The pydantic FieldInfo of dotted env key `key` (None if no such key), and whether it is numeric."""
    sections = {"lidar_noise": LidarNoiseConfig, "vehicle": type(env_cfg.vehicle)}
    head, _, tail = key.partition(".")
    model = type(env_cfg)
    if tail:
        if head not in sections:
            return None
        model, head = sections[head], tail
    info = model.model_fields.get(head)
    return info


def check_randomize(env_cfg) -> None:
    """ValueError (one line) for an env.randomize entry that is unknown, not numeric, not randomisable,
    an empty range, or outside the key's own bounds."""
    for key, (lo, hi) in env_cfg.randomize.items():
        info = _field(env_cfg, key)
        if info is None:
            raise ValueError(f"randomize: unknown env key {key!r}; randomisable: {', '.join(RANDOMIZABLE)}")
        if info.annotation not in (float, int):
            raise ValueError(f"randomize: env.{key} is not numeric; randomisable: {', '.join(RANDOMIZABLE)}")
        if key not in RANDOMIZABLE:
            raise ValueError(f"randomize: env.{key} cannot be randomised; randomisable: {', '.join(RANDOMIZABLE)}")
        if key in SINGLE_TRACK_ONLY and env_cfg.vehicle.model != "single_track":
            raise ValueError(f"randomize: env.{key} is a parameter of vehicle.model single_track "
                             f"(the model is {env_cfg.vehicle.model})")
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ValueError(f"randomize: env.{key}: [{lo:g}, {hi:g}] is not a range lo <= hi")
        check = pydantic.TypeAdapter(Annotated[float, *info.metadata])
        for v in (lo, hi):
            try:
                check.validate_python(v)
            except pydantic.ValidationError as e:
                raise ValueError(f"randomize: env.{key}: {v:g} is out of bounds "
                                 f"({e.errors()[0]['msg']})") from None


def draw(env_cfg, rng: np.random.Generator) -> dict[str, float]:
    """One episode's values of env.randomize's keys (in the order given), uniform in [lo, hi]."""
    return {key: float(rng.uniform(lo, hi)) for key, (lo, hi) in env_cfg.randomize.items()}


@dataclass
class Realism:
    """The effective sensor and actuation settings of an episode, and their per-episode state."""

    noise: LidarNoiseConfig = field(default_factory=LidarNoiseConfig)  # the scans' noise (env.lidar_noise)
    obs_delay_steps: int = 0
    control_delay_substeps: int = 0
    steer_gain: float = 1.0
    steer_offset_rad: float = 0.0
    speed_gain: float = 1.0

    @classmethod
    def of(cls, env_cfg, drawn: dict[str, float] | None = None) -> "Realism | None":
        """The settings of `env_cfg` with `drawn` (env.randomize's values) over them; None when every
        setting is at its default and nothing is randomised (the env's plain, unchanged path)."""
        drawn = drawn or {}
        noise = env_cfg.lidar_noise or LidarNoiseConfig()
        veh = env_cfg.vehicle

        def value(key: str, default: float) -> float:
            return float(drawn.get(key, default))

        noise = LidarNoiseConfig(**{k: value(f"lidar_noise.{k}", v) for k, v in noise.model_dump().items()})
        obs_delay = value("observation_delay_s", env_cfg.observation_delay_s)
        ctrl_delay = value("control_delay_s", env_cfg.control_delay_s)
        r = cls(noise=noise, obs_delay_steps=int(round(obs_delay * env_cfg.planner_hz)),
                control_delay_substeps=int(round(ctrl_delay / env_cfg.dt)),
                steer_gain=value("vehicle.steer_gain", veh.steer_gain),
                steer_offset_rad=value("vehicle.steer_offset_rad", veh.steer_offset_rad),
                speed_gain=value("vehicle.speed_gain", veh.speed_gain))
        if r == cls() and not env_cfg.randomize:
            return None
        return r

    @property
    def actuates(self) -> bool:
        """Whether the commands are changed on their way to the car (a delay, a gain or an offset)."""
        return (self.control_delay_substeps > 0 or self.steer_gain != 1.0 or self.steer_offset_rad != 0.0
                or self.speed_gain != 1.0)

    # ---------------------------------------------------------------- per episode

    def reset(self, lidar, model, rng: np.random.Generator, max_range: float) -> None:
        """Fill the scan ring buffer with the reset scan and the command FIFO with the reset state."""
        self._rng, self._lidar, self._max_range = rng, lidar, max_range
        first = self.sense(model)
        self._scans = deque([first] * (self.obs_delay_steps + 1), maxlen=self.obs_delay_steps + 1)
        d = self.control_delay_substeps
        self._commands = deque([(model.steer, model.v)] * d) if d else None
        self._fresh = True  # the reset's observation is the buffer as filled

    def sense(self, model) -> np.ndarray:
        """One scan as the sensor reads it at the model's current (true) pose."""
        lidar, theta = self._lidar, model.theta
        x, y = model.x, model.y
        noise = self.noise
        a = noise.angle_offset_rad
        if a != 0.0:  # the beams turn by a about the mounting point, which stays on the car's axis
            off = lidar.offset
            x += off * (math.cos(theta) - math.cos(theta + a))
            y += off * (math.sin(theta) - math.sin(theta + a))
            theta = theta + a
        r = np.array(lidar.scan(x, y, theta), dtype=float)
        if noise.range_scale != 1.0:
            r *= noise.range_scale
        if noise.std_m > 0.0:
            r += self._rng.normal(0.0, noise.std_m, r.shape)
        if noise.dropout > 0.0:
            r[self._rng.random(r.shape) < noise.dropout] = self._max_range
        np.clip(r, 0.0, self._max_range, out=r)
        return r

    def observe(self, model) -> np.ndarray:
        """This planning step's scan into the ring buffer; the one `obs_delay_steps` steps old out."""
        if self._fresh:
            self._fresh = False
        else:
            self._scans.append(self.sense(model))
        return self._scans[0]

    def actuate(self, steer: float, speed: float) -> tuple[float, float]:
        """The command that reaches the car this substep (delayed, then through the gains)."""
        q = self._commands
        if q is not None:
            q.append((steer, speed))
            steer, speed = q.popleft()
        return self.steer_gain * steer + self.steer_offset_rad, self.speed_gain * speed


def spec_entry(env_cfg) -> dict[str, Any]:
    """What a policy's obs spec records of randomisation: the ranges, only when set."""
    return {"randomize": {k: [float(lo), float(hi)] for k, (lo, hi) in env_cfg.randomize.items()}} \
        if env_cfg.randomize else {}
