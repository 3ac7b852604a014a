"""The single-track model (envs/single_track.py) against CommonRoad's implementation, closed forms and the
kinematic model; its place in the env (config, obs spec, the policy spec check)."""
from __future__ import annotations

import math
import random

import numpy as np
import pytest

from agents.networks import Actor
from agents.policy import CheckpointError, check_obs_spec, save_policy
from envs.config import EnvConfigError, VehicleConfig, parse_env_config
from envs import single_track_kernel as kernel
from envs.path_env import PathPlanningEnv
from envs.single_track import (GRAVITY, KINEMATIC_BELOW, SingleTrackModel, SingleTrackParams, derivatives,
                               magic_formula)
from envs.vehicle import BicycleModel
from pwl.core.interfaces import VehicleParams

VP, SP = VehicleParams(), SingleTrackParams()
L = VP.lf + VP.lr


class _AxleStiffness:
    """CommonRoad's ST reads one stiffness for both axles (C_Sf = C_Sr = -p_ky1 / p_dy1, front first, then
    rear): this tyre object answers p_ky1 with the front value, then the rear one, so the package computes
    with F1TENTH's two axles. `reads` counts the reads (two per call, else the trick does not hold)."""

    def __init__(self, mu: float, c_front: float, c_rear: float):
        self.p_dy1 = mu
        self._k = (-c_front * mu, -c_rear * mu)
        self.reads = 0

    @property
    def p_ky1(self) -> float:
        value = self._k[self.reads % 2]
        self.reads += 1
        return value


def commonroad_params(c_front: float = SP.C_Sf, c_rear: float = SP.C_Sr):
    """A CommonRoad parameter object with the F1TENTH numbers."""
    from vehiclemodels.parameters_vehicle2 import parameters_vehicle2

    p = parameters_vehicle2()
    p.tire = _AxleStiffness(SP.mu, c_front, c_rear)
    p.a, p.b, p.h_s, p.m, p.I_z = VP.lf, VP.lr, SP.h, SP.m, SP.I_z
    p.steering.min, p.steering.max = -VP.max_steer, VP.max_steer
    p.steering.v_min, p.steering.v_max = -VP.max_steer_rate, VP.max_steer_rate
    lo = p.longitudinal
    lo.v_min, lo.v_max, lo.v_switch, lo.a_max = VP.v_min, VP.v_max, SP.v_switch, VP.max_accel
    return p


def random_state(rng: random.Random) -> tuple[list, list]:
    v = rng.choice([rng.uniform(-KINEMATIC_BELOW, KINEMATIC_BELOW), rng.uniform(0.1, 20.0),
                    rng.uniform(-5.0, -0.1), rng.uniform(7.0, 21.0)])
    x = [rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-0.45, 0.45), v, rng.uniform(-4, 4),
         rng.uniform(-4, 4), rng.uniform(-0.5, 0.5)]
    if rng.random() < 0.1:
        x[2] = rng.choice([-VP.max_steer, VP.max_steer])  # at the steering limit
    u = [rng.uniform(-5, 5), rng.uniform(-15, 15)]  # beyond the rate and acceleration limits too
    return x, u


@pytest.mark.parametrize("stiffness", [(SP.C_Sf, SP.C_Sr), (SP.C_Sf, SP.C_Sf)])
def test_derivatives_equal_commonroads(stiffness):
    vehicle_dynamics_st = pytest.importorskip("vehiclemodels.vehicle_dynamics_st").vehicle_dynamics_st
    p = commonroad_params(*stiffness)
    sp = SingleTrackParams(C_Sf=stiffness[0], C_Sr=stiffness[1])
    rng = random.Random(0)
    branches = {"kinematic": 0, "dynamic": 0}
    for i in range(3000):
        x, u = random_state(rng)
        reads = p.tire.reads
        theirs = vehicle_dynamics_st(x, u, p)
        assert p.tire.reads in (reads, reads + 2)  # the kinematic branch reads none, the dynamic one both
        ours = derivatives(x, u, VP, sp)
        branches["kinematic" if abs(x[3]) < KINEMATIC_BELOW else "dynamic"] += 1
        for a, b in zip(theirs, ours):
            assert abs(a - b) <= 1e-9 * max(1.0, abs(a)), (x, u, theirs, ours)
    assert min(branches.values()) > 300


def _actuators(model, steer_des: float, speed_des: float) -> tuple[float, float]:
    """The steering velocity and acceleration `step` holds over a substep (BicycleModel's speed loop)."""
    p, dt = model.p, model.dt
    steer_des = min(max(steer_des, -p.max_steer), p.max_steer)
    sv = min(max((steer_des - model.steer) / dt, -p.max_steer_rate), p.max_steer_rate)
    speed_des = min(max(speed_des, p.v_min), p.v_max)
    a = min(max(model.speed_gain * (speed_des - model.v), -p.max_accel), p.max_accel)
    if abs(a * dt) > abs(speed_des - model.v):
        a = (speed_des - model.v) / dt
    return sv, a


def _rk4(x: list, u: list, dt: float, sp: SingleTrackParams) -> list:
    f = lambda s: derivatives(s, u, VP, sp)  # noqa: E731
    k1 = f(x)
    k2 = f([a + 0.5 * dt * b for a, b in zip(x, k1)])
    k3 = f([a + 0.5 * dt * b for a, b in zip(x, k2)])
    k4 = f([a + dt * b for a, b in zip(x, k3)])
    return [a + dt / 6.0 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]


@pytest.mark.parametrize("tyre", ["linear", "pacejka"])
def test_a_step_is_rk4_of_the_derivatives_at_the_centre_of_gravity(tyre):
    """Random commands at 2-12 m/s (one RK4 step per substep; steering inside the limits, where CommonRoad's
    steering constraint is discontinuous and the last bit decides): the model's step equals RK4 of
    `derivatives` on the CG state, and its pose is the rear axle, lr behind the CG."""
    sp = SingleTrackParams(tyre=tyre)
    model = SingleTrackModel(VP, 0.01, single_track=sp)
    model.reset(1.0, -2.0, 0.3, v=4.0)
    cx, cy = model.cg
    ref = [cx, cy, model.steer, model.v, model.theta, model.yaw_rate, model.slip_angle]
    rng = random.Random(1)
    steer, speed = 0.0, 4.0
    for k in range(1500):
        if k % 20 == 0:
            steer, speed = rng.uniform(-0.41, 0.41), rng.uniform(2.5, 12.0)
        sv, a = _actuators(model, steer, speed)
        ref = _rk4(ref, [sv, a], 0.01, sp)
        model.step(steer, speed)
        assert kernel.splits(model._prm, model.v) == 1
        assert math.hypot(model.x + VP.lr * math.cos(ref[4]) - ref[0], model.y + VP.lr * math.sin(ref[4]) - ref[1]) \
            < 1e-9 * (1 + abs(ref[0]) + abs(ref[1]))
        assert math.remainder(model.theta - ref[4], 2 * math.pi) == pytest.approx(0.0, abs=1e-10)
        for got, want in zip((model.steer, model.v, model.yaw_rate, model.slip_angle), ref[2:4] + ref[5:]):
            assert got == pytest.approx(want, rel=1e-10, abs=1e-11)
    assert model.max_slip_angle > 0.05 and model.max_lat_accel > 5.0  # it cornered hard


def test_low_speed_is_split_into_stable_rk4_steps():
    """Near 0.1 m/s the tyre terms are stiff (rates ~1/v): one RK4 step of 0.01 s would diverge; the split
    steps follow a fine RK4 reference (dt / 200) and nothing blows up from rest to walking speed."""
    sp = SingleTrackParams()
    model = SingleTrackModel(VP, 0.01)
    assert kernel.splits(model._prm, 0.15) > 1 and kernel.splits(model._prm, 3.0) == 1
    model.reset(0.0, 0.0, 0.0)
    cx, cy = model.cg
    ref = [cx, cy, 0.0, 0.0, 0.0, 0.0, 0.0]
    for k in range(300):
        steer, speed = 0.3 * math.sin(k / 40.0), 0.4 if k < 200 else 0.12
        sv, a = _actuators(model, steer, speed)
        for _ in range(200):
            ref = _rk4(ref, [sv, a], 0.01 / 200, sp)
        model.step(steer, speed)
        assert math.isfinite(model.yaw_rate) and abs(model.slip_angle) < 0.5
        assert math.hypot(*np.subtract(model.cg, ref[:2])) < 1e-6
        assert model.yaw_rate == pytest.approx(ref[5], abs=2e-4)  # most where a step crosses 0.1 m/s
        assert model.slip_angle == pytest.approx(ref[6], abs=2e-5)


@pytest.mark.parametrize("speed, steer", [(2.0, 0.1), (4.0, 0.1), (6.0, 0.05), (3.0, -0.2)])
def test_steady_circle_is_the_linear_closed_form(speed, steer):
    """Constant steering and speed, linear tyres, no load transfer at a = 0: the yaw rate and slip angle
    converge to the steady state of the ST equations, r = v delta / (L + K v^2) with the understeer gradient
    K = m / L (lr / C_f - lf / C_r), C_f = mu C_Sf m g lr / L, C_r = mu C_Sr m g lf / L (N/rad), and
    beta = lr r / v - m v r lf / (L C_r)."""
    model = SingleTrackModel(VP, 0.01)
    model.reset(0.0, 0.0, 0.0, v=speed, steer=steer)
    for _ in range(3000):
        model.step(steer, speed)
    c_f = SP.mu * SP.C_Sf * SP.m * GRAVITY * VP.lr / L
    c_r = SP.mu * SP.C_Sr * SP.m * GRAVITY * VP.lf / L
    K = SP.m / L * (VP.lr / c_f - VP.lf / c_r)
    r = speed * steer / (L + K * speed ** 2)
    beta = VP.lr * r / speed - SP.m * speed * r * VP.lf / (L * c_r)
    assert model.v == pytest.approx(speed, rel=1e-12)
    assert model.yaw_rate == pytest.approx(r, rel=0.01)
    assert model.slip_angle == pytest.approx(beta, rel=0.01, abs=1e-6)
    assert K > 0  # F1TENTH's parameters understeer: the circle is wider than the kinematic L / delta
    # the rear axle runs on a circle of radius sqrt(R_cg^2 - lr^2)... checked through the CG path's radius
    xs = []
    for _ in range(300):
        model.step(steer, speed)
        xs.append(model.cg)
    xs = np.array(xs)
    centre = np.linalg.lstsq(np.c_[2 * xs, np.ones(len(xs))], (xs ** 2).sum(1), rcond=None)[0]
    radius = math.sqrt(centre[2] + centre[0] ** 2 + centre[1] ** 2)
    assert radius == pytest.approx(speed / abs(r), rel=1e-3)  # v / (psi' + beta'), beta' = 0


def test_low_speed_follows_the_kinematic_model():
    """At 0.3 m/s the tyres barely slip: the rear axle drives the kinematic model's (BicycleModel) path, up
    to the small-angle steering of the ST equations (delta where the kinematic model has tan(delta))."""
    st, kin = SingleTrackModel(VP, 0.01), BicycleModel(VP, 0.01)
    st.reset(0.0, 0.0, 0.0)
    kin.reset(0.0, 0.0, 0.0)
    worst = 0.0
    for k in range(2000):  # 6 m
        steer = 0.05 * math.sin(k * 0.0045)
        st.step(steer, 0.3)
        kin.step(steer, 0.3)
        worst = max(worst, math.hypot(st.x - kin.x, st.y - kin.y))
    assert math.hypot(kin.x, kin.y) > 5.5
    assert worst < 0.005
    assert st.theta == pytest.approx(kin.theta, abs=2e-3)


def test_beyond_the_friction_limit_the_car_slides_out():
    """Pacejka tyres, steering 0.3 rad (kinematic radius L / tan 0.3 = 1.07 m): at 1 m/s the car follows
    about that circle; at 5 m/s (25 m/s^2 on that circle, beyond mu D g ~ 6.7 m/s^2) its path widens to the
    radius the tyres can hold, v^2 / (mu D g), instead of following the circle."""
    sp = SingleTrackParams(tyre="pacejka")
    r_kin = L / math.tan(0.3)
    peak = sp.mu * max(sp.front.D, sp.rear.D) * GRAVITY
    radii = {}
    for speed in (1.0, 5.0):
        model = SingleTrackModel(VP, 0.01, single_track=sp)
        model.reset(0.0, 0.0, 0.0, v=speed, steer=0.3)
        xs = []
        for k in range(2000):
            model.step(0.3, speed)
            if k >= 1700:
                xs.append(model.cg)
        xs = np.array(xs)
        centre = np.linalg.lstsq(np.c_[2 * xs, np.ones(len(xs))], (xs ** 2).sum(1), rcond=None)[0]
        radii[speed] = math.sqrt(centre[2] + centre[0] ** 2 + centre[1] ** 2)
    assert radii[1.0] == pytest.approx(r_kin, rel=0.1)
    assert radii[5.0] > 3.0 * r_kin
    assert 25.0 / radii[5.0] <= peak * 1.001  # the lateral acceleration the tyres hold, no more


def test_magic_formula_slope_and_peak():
    t = SP.front
    assert magic_formula(1e-7, t) / 1e-7 == pytest.approx(t.B * t.C * t.D, rel=1e-6)
    alphas = np.linspace(-1.0, 1.0, 20001)
    values = [magic_formula(a, t) for a in alphas]
    assert max(values) == pytest.approx(t.D, rel=1e-6)
    assert magic_formula(-0.1, t) == -magic_formula(0.1, t)


# ---------------------------------------------------------------------------------------------- the env


def test_the_env_drives_a_lap_on_the_single_track_model():
    env = PathPlanningEnv({"env": {"vehicle": {"model": "single_track"}, "random_start": False}})
    assert isinstance(env.model, SingleTrackModel)
    env.reset(seed=0)
    for _ in range(400):
        _, _, terminated, truncated, info = env.step(np.zeros(env.action_space.shape))
        if terminated or truncated:
            break
    stats = info["episode_stats"]
    assert stats["lap_completed"] and not stats["collided"]
    assert 0.0 < stats["max_lat_accel_mps2"] < 6.0 and env.model.max_slip_angle > 0.0


def test_the_kinematic_spec_is_unchanged_and_the_single_track_one_records_the_model():
    kin = PathPlanningEnv().obs_spec
    assert "vehicle_model" not in kin
    assert kin["vehicle"] == {"lf": VP.lf, "lr": VP.lr, "width": VP.width, "length": VP.length,
                              "max_steer": VP.max_steer, "max_steer_rate": VP.max_steer_rate,
                              "max_accel": VP.max_accel, "v_min": VP.v_min, "v_max": VP.v_max}
    st = PathPlanningEnv({"env": {"vehicle": {"model": "single_track", "tyre": "pacejka", "mu": 0.9}}}).obs_spec
    assert st["vehicle"] == kin["vehicle"]
    assert st["vehicle_model"]["model"] == "single_track" and st["vehicle_model"]["tyre"] == "pacejka"
    assert st["vehicle_model"]["mu"] == 0.9


def test_a_policy_of_one_model_is_refused_on_the_other_unless_allowed():
    kin = PathPlanningEnv().obs_spec
    st = PathPlanningEnv({"env": {"vehicle": {"model": "single_track"}}}).obs_spec
    for saved, current in ((kin, st), (st, kin)):
        with pytest.raises(CheckpointError, match="vehicle_model.*allow_model_mismatch"):
            check_obs_spec(saved, current)
        check_obs_spec(saved, current, allow_model_mismatch=True)
    with pytest.raises(CheckpointError, match="vehicle.width"):  # the car itself still has to match
        check_obs_spec({**kin, "vehicle": {**kin["vehicle"], "width": 0.5}}, st, allow_model_mismatch=True)
    other = {**st, "vehicle_model": {**st["vehicle_model"], "mu": 0.5}}
    with pytest.raises(CheckpointError, match="vehicle_model.mu"):
        check_obs_spec(other, st)


@pytest.mark.usefixtures("fresh_log_handler")
def test_the_run_refuses_and_then_allows_a_kinematic_policy_on_the_single_track_car(tmp_path, capsys):
    import yaml

    from pwl.app.pipeline.run import main
    from pwl.core.paths import SKIR

    spec = PathPlanningEnv().obs_spec
    ckpt = tmp_path / "policy.pt"
    save_policy(ckpt, Actor(spec["obs_dim"], 10, hidden=8, layers=1), spec, "bc")
    exp = {"name": "transfer", "output": str(tmp_path / "out"),
           "track": {"map": str(SKIR / "skir_map.yaml"), "raceline": str(SKIR / "skir_raceline.csv")},
           "env": {"time_limit_s": 0.5, "vehicle": {"model": "single_track"}},
           "agent": {"name": "bc", "checkpoint": str(ckpt)},
           "eval": {"episodes": 1, "video": False, "progress_bar": False}}
    path = tmp_path / "exp.yaml"
    path.write_text(yaml.safe_dump(exp))
    assert main([str(path)]) == 2
    err = capsys.readouterr().err
    assert "vehicle_model" in err and "allow_model_mismatch" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()
    assert main([str(path), "--set", "agent.allow_model_mismatch=true"]) == 0
    assert (tmp_path / "out" / "episodes.csv").is_file()
    saved = yaml.safe_load((tmp_path / "out" / "config.yaml").read_text())
    assert saved["env"]["vehicle"]["model"] == "single_track" and saved["agent"]["allow_model_mismatch"] is True


@pytest.mark.parametrize("vehicle, expect", [
    ({"model": "dynamic"}, "env.vehicle.model"),
    ({"tyre": "slick"}, "env.vehicle.tyre"),
    ({"mu": -1.0}, "env.vehicle.mu"),
    ({"mu": float("nan")}, "env.vehicle.mu"),
    ({"C_Sr": 0.0}, "env.vehicle.C_Sr"),
    ({"m": float("inf")}, "env.vehicle.m"),
    ({"I_z": 0}, "env.vehicle.I_z"),
    ({"h": -0.1}, "env.vehicle.h"),
    ({"v_switch": True}, "env.vehicle.v_switch"),
    ({"pacejka": {"front": {"B": -1, "C": 1, "D": 1, "E": 0}}}, "env.vehicle.pacejka.front.B"),
    ({"pacejka": {"rear": {"B": 1, "C": 1, "D": 1}}}, "env.vehicle.pacejka.rear.E"),
    ({"model": "single_track", "h": 0.3}, "lifts the front axle"),
])
def test_bad_single_track_parameters_are_one_line_errors(vehicle, expect):
    with pytest.raises(EnvConfigError, match=expect.replace(".", r"\.")) as e:
        parse_env_config({"env": {"vehicle": vehicle}})
    assert "\n" not in str(e.value)


def test_the_config_defaults_are_the_models():
    cfg = VehicleConfig()
    assert cfg.model == "kinematic" and cfg.single_track() == SingleTrackParams()
    assert cfg.params == VehicleParams()
    assert VehicleParams.of(cfg.model_dump()) == VehicleParams()


# ---------------------------------------------------------------------------------------------- racing speed


def test_speed_scale_is_a_fraction_of_the_raceline_profile():
    base = PathPlanningEnv({"env": {"speed": None, "random_start": False}})
    half = PathPlanningEnv({"env": {"speed": None, "speed_scale": 0.5, "random_start": False}})
    base.reset(seed=0)
    half.reset(seed=0)
    assert np.allclose(half.horizon_path[:, 2], 0.5 * base.horizon_path[:, 2], rtol=1e-12)  # what is commanded
    assert np.allclose(half.track.waypoints[:, 2], 0.5 * base.track.waypoints[:, 2], rtol=1e-15)
    assert np.array_equal(half.track.waypoints[:, [0, 1, 3, 4]], base.track.waypoints[:, [0, 1, 3, 4]])
    assert half.drive_speed == pytest.approx(0.5 * base.drive_speed, rel=1e-12)  # the time limit follows it
    assert half.obs_spec["speed_scale"] == 0.5 and "speed_scale" not in base.obs_spec
    with pytest.raises(EnvConfigError, match="env.speed: null"):
        parse_env_config({"env": {"speed": 2.0, "speed_scale": 0.5}})


@pytest.mark.parametrize("speed, expect", [(1.0, 0.6), (5.0, 1.0), (20.0, 2.5)])
def test_a_speed_dependent_lookahead_is_gain_times_speed_within_its_bounds(speed, expect):
    from controllers.pure_pursuit import PurePursuit

    pp = PurePursuit(lookahead={"min": 0.6, "max": 2.5, "gain": 0.2})
    path = np.array([[x, 0.0, speed, 0.0] for x in np.linspace(-1.0, 10.0, 12)])
    pp.set_path(path)
    pp.control(np.array([0.0, 0.1, speed, 0.0]))  # 0.1 m left of the line
    lx, ly = pp.debug["lookahead_point"]
    assert ly == pytest.approx(0.0, abs=1e-12)
    assert math.hypot(lx, ly - 0.1) == pytest.approx(expect, rel=1e-12)
    with pytest.raises(ValueError, match="lookahead.min 3 exceeds lookahead.max 2"):
        PurePursuit(lookahead={"min": 3.0, "max": 2.0, "gain": 0.2})


def test_the_slip_angle_column_is_the_single_track_models_only():
    def stats(model):
        env = PathPlanningEnv({"env": {"vehicle": {"model": model}, "time_limit_s": 1.0}})
        env.reset(seed=0)
        while True:
            _, _, terminated, truncated, info = env.step(np.zeros(env.action_space.shape))
            if terminated or truncated:
                return env, info["episode_stats"]

    assert "max_slip_angle_deg" not in stats("kinematic")[1]  # episodes.csv as before
    env, st = stats("single_track")
    assert st["max_slip_angle_deg"] == pytest.approx(math.degrees(env.model.max_slip_angle)) and st["max_slip_angle_deg"] > 0


@pytest.mark.parametrize("lookahead, expect", [
    (-1, "lookahead: Input should be greater than 0"),
    (True, "lookahead: must be a number, got True"),
    ({"min": 0.5, "max": 2.0}, "lookahead: {min, max, gain}: gain: Field required"),
    ({"min": 0.5, "max": 2.0, "gain": float("inf")}, "gain: Input should be a finite number"),
    ({"min": 2.5, "max": 2.0, "gain": 0.1}, "lookahead.min 2.5 exceeds lookahead.max 2"),
])
def test_bad_lookaheads_are_one_line_errors(lookahead, expect):
    with pytest.raises(EnvConfigError) as e:
        parse_env_config({"controller": {"name": "pure_pursuit", "lookahead": lookahead}})
    assert expect in str(e.value) and "\n" not in str(e.value)
