"""The lattice planner at racing speed (`swerve_lat_accel_mps2`): the speed of a swerve against closed forms, and in
the env on the single-track car at 0.8 of the raceline's speed profile."""
from __future__ import annotations

import math

import numpy as np
import pytest

from agents.lattice import LatticeAgent, LatticeError
from agents.lattice_geometry import swerve_ratios
from helpers import run_episode
from pwl.core import registry

H, T = 10, 2.0


def straight(v: float) -> tuple[np.ndarray, np.ndarray]:
    """A straight car-frame horizon path driven at v: H points predict_time / (H - 1) apart in time."""
    S = np.linspace(0.0, v * T, H)
    return np.column_stack([S, np.zeros(H)]), S


def arc(radius: float, v: float) -> tuple[np.ndarray, np.ndarray]:
    """A left arc of `radius` from the origin along +x, driven at v."""
    S = np.linspace(0.0, v * T, H)
    phi = S / radius
    return np.column_stack([radius * np.sin(phi), radius * (1.0 - np.cos(phi))]), S


@pytest.mark.parametrize("v, amplitude, wavelength, a", [(5.0, 0.3, 6.0, 3.0), (6.0, 0.5, 8.0, 4.0)])
def test_a_sine_swerve_on_a_straight_is_driven_at_the_speed_of_its_peak_curvature(v, amplitude, wavelength, a):
    """l = A sin(2 pi s / lambda): peak curvature A k^2 (k = 2 pi / lambda; the second differences give
    A (2 - 2 cos kh) / h^2), so the ratio is sqrt(a / (v^2 A k^2))."""
    path, S = straight(v)
    stations = np.linspace(0.0, S[-1], 321)
    plan = amplitude * np.sin(2.0 * math.pi * stations / wavelength)[None, :]
    k, h = 2.0 * math.pi / wavelength, stations[1] - stations[0]
    peak = amplitude * (2.0 - 2.0 * math.cos(k * h)) / h ** 2
    (ratio,) = swerve_ratios(plan, stations, path, S, T, a)
    assert ratio == pytest.approx(math.sqrt(a / (v * v * peak)), rel=1e-3)
    assert ratio == pytest.approx(math.sqrt(a / (v * v * amplitude * k * k)), rel=0.01)
    gentle = swerve_ratios(plan * 1e-3, stations, path, S, T, a)
    assert gentle[0] == 1.0  # within the limit at full speed: never faster than the reference


@pytest.mark.parametrize("offset", [0.3, -0.3])
def test_an_offset_on_an_arc_the_reference_takes_at_its_limit(offset):
    """On a circle of radius R at v with v^2 / R above the limit, the raceline itself keeps its speed (ratio 1),
    a constant offset d to the inside (left) needs sqrt((R - d) / R) of it (curvature 1 / (R - d)), and one to the
    outside keeps it."""
    R, v = 3.0, 5.0
    path, S = arc(R, v)
    stations = np.linspace(0.0, S[-1], 32)
    plans = np.vstack([np.zeros(32), np.full(32, offset)])
    ratios = swerve_ratios(plans, stations, path, S, T, 4.0)
    assert ratios[0] == pytest.approx(1.0)
    expect = math.sqrt((R - offset) / R) if offset > 0 else 1.0
    assert ratios[1] == pytest.approx(expect, rel=2e-3)


SPEC = {"observation": ["lidar", "horizon_path", "ego_speed"], "lidar_beams": 108, "lidar_fov_deg": 270.0,
        "lidar_range": 30.0, "lidar_offset": 0.0, "horizon": H, "predict_time": T, "speed": None, "max_offset": 1.0,
        "planner_hz": 10.0, "action": "offsets_speed", "min_speed_ratio": 0.2,
        "vehicle": {"lf": 0.15875, "lr": 0.17145, "width": 0.31, "length": 0.58}}


def test_the_chosen_plan_is_driven_at_its_own_swerve_speed():
    """A box ahead on a straight at 5 m/s: the plan bends, and its speed entry is the ratio swerve_ratios gives
    for exactly that plan; on an empty straight the speed entry is 1."""
    agent = LatticeAgent(SPEC, H + 1, swerve_lat_accel_mps2=3.0)
    path, S = straight(5.0)
    angles = np.radians(np.linspace(-135.0, 135.0, 108))
    free = np.full(108, 30.0)
    assert agent.act(np.concatenate([free, path.ravel(), [5.0]]))[-1] == 1.0
    # a 0.4 m box on the path 6 m ahead: the beams that hit its front face
    hit = np.abs(6.0 * np.tan(angles)) < 0.2
    scan = np.where(hit & (np.abs(angles) < 0.5), 6.0 / np.cos(angles), 30.0)
    agent.reset()
    action = agent.act(np.concatenate([scan, path.ravel(), [5.0]]))
    plan, ratio = action[:-1], action[-1]
    assert np.abs(plan).max() > 0.2 and ratio < 1.0
    assert agent.last["hold"] > 1e8  # a transition to the target, held: 10 u^3 - 15 u^4 + 6 u^5 of it, u = s / L
    stations = np.linspace(0.0, S[-1], 32)
    u = np.clip(stations / agent.last["transition"], 0.0, 1.0)
    swerve = agent.last["target"] * (10 * u ** 3 - 15 * u ** 4 + 6 * u ** 5)
    assert ratio == pytest.approx(float(swerve_ratios(swerve[None], stations, path, S, T, 3.0)[0]), rel=1e-9)


def test_a_swerve_speed_needs_a_speed_entry():
    spec = {k: v for k, v in SPEC.items() if k not in ("action", "min_speed_ratio")}
    with pytest.raises(LatticeError, match="offsets_speed"):
        LatticeAgent(spec, H, swerve_lat_accel_mps2=3.0)
    with pytest.raises(Exception):
        LatticeAgent(SPEC, H + 1, swerve_lat_accel_mps2=0.0)


def test_at_racing_speed_the_swerve_speed_keeps_the_car_within_its_grip_and_off_the_boxes():
    """skir, single-track car, 0.8 of the profile, 3 random boxes, 8 fixed episodes: the lattice that drives its
    swerves at full speed asks the tyres for 20+ m/s^2 and crashes often; with swerve_lat_accel_mps2 3 it keeps
    the median episode's peak under 12 m/s^2 and laps more."""
    from envs.path_env import PathPlanningEnv

    env = PathPlanningEnv({"env": {"predict_time": T, "observation": SPEC["observation"], "action": "offsets_speed",
                                   "speed": None, "speed_scale": 0.8, "vehicle": {"model": "single_track"}},
                           "controller": {"name": "pure_pursuit", "lookahead": {"min": 0.6, "max": 2.5, "gain": 0.12}},
                           "obstacles": {"layout": "random", "count": 3}})
    results = {}
    for limit in (None, 3.0):
        agent = registry.make("agent", "lattice", obs_spec=env.obs_spec, action_dim=H + 1,
                              **({"swerve_lat_accel_mps2": limit} if limit else {}))
        laps, peaks = 0, []
        for seed in range(5_555_000, 5_555_008):
            stats = run_episode(env, agent, seed)
            laps += bool(stats["lap_completed"])
            peaks.append(stats["max_lat_accel_mps2"])
        results[limit] = (laps, float(np.median(peaks)))
    assert results[None][1] > 20.0 and results[3.0][1] < 12.0
    assert results[3.0][0] >= 7 and results[3.0][0] > results[None][0]
