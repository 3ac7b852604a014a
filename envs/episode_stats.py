"""The per-episode figures of episodes.csv (docs/design.md §5), from an env's running statistics."""
from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from envs.single_track import SingleTrackModel

# What a real car's tyres hold (friction coefficient x gravity): the kinematic model turns at any lateral
# acceleration v^2 tan(steer) / wheelbase, so an episode past it gets a warning (once per process).
TYRE_MU = 1.05
GRAVITY = 9.81
_warned: set[str] = set()


def episode_stats(env, collided: bool, lap_completed: bool) -> dict[str, Any]:
    """The per-episode figures of episodes.csv (docs/design.md §5)."""
    st = env._stats
    return {
        "lap_completed": bool(lap_completed),
        "collided": bool(collided),
        "lap_time_s": float(env._lap_time) if lap_completed else math.nan,
        "progress": float(min(max(env._progress / (env.cfg.env.laps * env.ref.length), 0.0), 1.0)),
        "mean_cte_m": st["cte_sum"] / st["cte_n"],
        "max_cte_m": st["cte_max"],
        "mean_abs_offset_m": st["abs_offset_sum"] / max(env._steps, 1),
        "mean_offset_d2_m": st["offset_d2_sum"] / max(env._steps, 1),
        "min_clearance_m": st["min_clearance"] if math.isfinite(st["min_clearance"]) else math.nan,
        "steps": env._steps,
        "sim_time_s": env._time,
        **{f"controller_{k}": v for k, v in env.controller.stats.items()},
        "min_wall_clearance_m": min_wall_clearance(env),
        "max_lat_accel_mps2": max_lat_accel(env),
        # the single-track model's largest |slip angle| at the centre of gravity (no column for the kinematic one)
        **({"max_slip_angle_deg": math.degrees(env.model.max_slip_angle)}
           if isinstance(env.model, SingleTrackModel) else {}),
        # overtakes, opponents_caught, opponent_collisions, ... (no columns without opponents)
        **(env.opponents.stats(lap_completed) if env.opponents is not None else {}),
    }


def min_wall_clearance(env) -> float:
    """The episode's smallest distance (m) from the car footprint to an occupied cell of the map, over
    the reset pose and every substep pose (`World.min_wall_clearance`); nan without a map."""
    if env._wall_poses is None:
        return math.nan
    d = env.world.min_wall_clearance(np.fromiter(env._wall_poses, np.float64, len(env._wall_poses)))
    return d if math.isfinite(d) else math.nan


def max_lat_accel(env) -> float:
    """The episode's largest lateral acceleration v^2 tan(steer) / wheelbase (m/s^2, `BicycleModel`), with a
    warning (once per process) above what tyres hold, TYRE_MU x GRAVITY. The single-track model's is
    |v x yaw rate| (`SingleTrackModel`); with Pacejka tyres, which saturate, there is no warning."""
    a = env.model.max_lat_accel
    limit = TYRE_MU * GRAVITY
    vc = env.cfg.env.vehicle
    if vc.model == "single_track" and vc.tyre == "pacejka":
        return a
    if a > limit and "lat_accel" not in _warned:
        _warned.add("lat_accel")
        logging.getLogger("pwl").warning(
            f"track {env.track.name}: the car turned at a lateral acceleration of {a:.1f} m/s^2 "
            + (f"(speed^2 x tan(steer) / wheelbase), above the {limit:.1f} m/s^2 tyres hold (mu {TYRE_MU:g} x g); "
               "the kinematic model does not slide, so such laps are not physical: lower env.speed, or drive "
               "the raceline's speed profile (env.speed: null)" if vc.model == "kinematic" else
               f"(speed x yaw rate), above the {limit:.1f} m/s^2 tyres hold (mu {TYRE_MU:g} x g); the single-track "
               "model's linear tyres do not saturate, so such laps are not physical: lower env.speed or "
               "env.speed_scale, or use env.vehicle.tyre: pacejka"))
    return a
