"""Opponent cars (envs/opponents.py), the speed action, ego_speed, and the lattice's motion tracking
(agents/tracking.py), each against a closed form or an independent computation."""
from __future__ import annotations

import math

import numpy as np
import pymunk
import pytest

from agents.lattice import LatticeAgent
from agents.tracking import MotionTracker, space_time_points
from envs.config import EnvConfigError
from envs.clearance import footprint_distance
from envs.opponents import OpponentError
from envs.path_env import PathPlanningEnv
from envs.world import WORLD_FILTER
from tests.helpers import write_circle_track


@pytest.fixture(scope="module")
def ring(tmp_path_factory):
    """A ring track 2 m wide (radius 4 m, 25 m lap)."""
    folder = tmp_path_factory.mktemp("ring")
    return write_circle_track(folder)


def ring_env(ring, opponents=None, env=None, **sections):
    m, r = ring
    cfg = {"track": {"map": str(m), "raceline": str(r)}, "env": {"observation": ["lidar", "horizon_path"],
                                                                  "predict_time": 2.0, **(env or {})}, **sections}
    if opponents is not None:
        cfg["opponents"] = opponents
    return PathPlanningEnv(cfg)


def run_zero(env, steps, offsets=0.0):
    a = np.full(env.action_space.shape, offsets)
    if env.cfg.env.action == "offsets_speed":
        a[-1] = 1.0
    info = {}
    for _ in range(steps):
        _, _, term, trunc, info = env.step(a)
        if term or trunc:
            break
    return info


def test_without_opponents_nothing_changes(ring):
    env = ring_env(ring)
    assert env.opponents is None
    env.reset(seed=1)
    stats = run_zero(env, 400)["episode_stats"]
    assert "overtakes" not in stats and "opponent_collisions" not in stats
    assert ring_env(ring, opponents={"count": 0}).opponents is None


def test_opponent_drives_its_line_at_its_speed(ring):
    env = ring_env(ring, opponents={"count": 1, "speed": {"ratio": [0.5, 0.5]}, "gap_m": [8.0, 8.0]})
    env.reset(seed=3)
    car = env.opponents.cars[0]
    lateral, speeds = [], []
    for _ in range(30):
        run_zero(env, 1)
        lateral.append(abs(math.hypot(car.x - 6.0, car.y - 6.0) - 4.0))  # off the ring's raceline (r = 4 m)
        speeds.append(car.model.v)
    assert max(lateral) < 0.03
    assert np.allclose(speeds[5:], 0.5 * 2.0, atol=0.02)  # ratio x env.speed


def ray_box(origin, angle, corners):
    """Distance along a ray to a convex polygon (independent of pymunk), inf if missed."""
    o, d = np.asarray(origin, float), np.array([math.cos(angle), math.sin(angle)])
    best = math.inf
    for a, b in zip(corners, np.roll(corners, -1, axis=0)):
        e = b - a
        den = d[0] * -e[1] - d[1] * -e[0]
        if abs(den) < 1e-12:
            continue
        w = a - o
        t = (w[0] * -e[1] - w[1] * -e[0]) / den
        u = (d[0] * w[1] - d[1] * w[0]) / den
        if t > 0 and 0 <= u <= 1:
            best = min(best, t)
    return best


def test_lidar_sees_the_opponent(ring):
    from envs.world import box_corners

    env = ring_env(ring, opponents={"count": 1, "gap_m": [2.0, 2.0]})
    env.reset(seed=5)
    scan = env.scan()
    car, m, lidar = env.opponents.cars[0], env.model, env.world.lidar
    corners = box_corners(car.x, car.y, car.theta, car.front, car.rear, car.half_width)
    walls = env.world.lidar.scan  # the same scan without the opponent: park it far away
    car.set_pose(1e6, 1e6, 0.0)
    plain = walls(m.x, m.y, m.theta)
    origin = (m.x + lidar.offset * math.cos(m.theta), m.y + lidar.offset * math.sin(m.theta))
    expect = np.array([min(p, ray_box(origin, m.theta + a, corners)) for p, a in zip(plain, lidar.angles)])
    hit = expect < plain - 1e-6
    assert hit.sum() >= 3  # the opponent covers some beams
    assert np.allclose(scan, expect, atol=1e-6)


def test_rear_ending_an_opponent_is_an_opponent_collision_at_the_closed_form_time(ring):
    gap = 3.0
    env = ring_env(ring, opponents={"count": 1, "speed": {"ratio": [0.5, 0.5]}, "gap_m": [gap, gap]})
    env.reset(seed=7)
    stats = run_zero(env, 400)["episode_stats"]
    assert stats["collided"] and stats["opponent_collisions"] == 1 and stats["min_opponent_clearance_m"] == 0.0
    assert stats["opponents_caught"] == 1 and stats["overtakes"] == 0
    expect = rear_end_time(env.vehicle, gap)
    assert abs(stats["sim_time_s"] - expect) < 0.25, (stats["sim_time_s"], expect)


def rear_end_time(veh, gap: float) -> float:
    """When the ego (2 m/s, from rest) rear-ends a car at 1 m/s whose rear axle starts `gap` m ahead: its nose
    meets the car's tail once (gap - front - rear) is closed at 2 - 1 m/s, plus the ego's spin-up (on the 4 m
    circle the rear axles are `gap` apart along the arc; chord ~ arc where they meet)."""
    d = gap - (veh.length - veh.rear_overhang) - veh.rear_overhang
    t_accel = 2.0 / veh.max_accel
    return (d + 0.5 * 2.0 * t_accel) / (2.0 - 1.0)


def test_the_lattice_overtakes_on_the_ring_and_the_pass_is_counted(ring):
    env = ring_env(ring, opponents={"count": 1, "speed": {"ratio": [0.5, 0.5]}, "gap_m": [4.0, 4.0]},
                   env={"observation": ["lidar", "horizon_path", "ego_speed"], "action": "offsets_speed"})
    agent = LatticeAgent(env.obs_spec, env.action_space.shape[0], motion=True)
    obs, _ = env.reset(seed=11)
    agent.reset()
    rel = []
    while True:
        obs, _, term, trunc, info = env.step(agent.act(obs))
        rel.append(env.opponents.cars[0].progress - env._progress)
        if term or trunc:
            break
    stats = info["episode_stats"]
    assert stats["lap_completed"] and not stats["collided"], stats
    assert stats["overtakes"] == 1 and stats["opponents_caught"] == 1
    # independent of the metric: the opponent ended well behind the ego's rear axle (a car length past its front)
    car = env.opponents.cars[0]
    assert -rel[-1] - car.front >= env.vehicle.length
    assert stats["time_behind_s"] > 0 and stats["min_opponent_clearance_m"] > 0.05


def test_block_moves_towards_the_ego_at_a_bounded_lateral_speed(ring):
    env = ring_env(ring, opponents={"count": 1, "speed": {"ratio": [0.5, 0.5]}, "gap_m": [2.0, 2.0],
                                    "behaviour": "block", "block_range_m": 3.0, "block_lateral_speed_mps": 0.3,
                                    "block_max_offset_m": 0.25})
    env.reset(seed=2)
    car = env.opponents.cars[0]
    blocks = []
    for _ in range(12):
        info = run_zero(env, 1, offsets=0.5)  # the ego keeps 0.5 m to the left
        blocks.append(car.block)
        if "episode_stats" in info:
            break
    steps = np.diff([0.0] + blocks)
    assert np.all(np.abs(steps) <= 0.3 * 0.1 + 1e-9)  # lateral speed x planning period
    assert max(blocks) == pytest.approx(0.25)  # towards the ego's side (left), up to block_max_offset_m
    assert min(blocks) >= 0.0


def test_brake_events_slow_the_opponent(ring):
    env = ring_env(ring, opponents={"count": 1, "speed": {"ratio": [0.6, 0.6]}, "gap_m": [10.0, 10.0],
                                    "brake": {"rate_per_s": 100.0, "to_ratio": 0.25, "duration_s": 50.0}})
    env.reset(seed=4)
    run_zero(env, 15)
    assert env.opponents.cars[0].model.v == pytest.approx(0.25 * 0.6 * 2.0, abs=0.02)


def test_opponents_never_touch_walls_or_boxes(skir):
    env = PathPlanningEnv({"obstacles": {"layout": "random", "count": 3},
                           "opponents": {"count": 2, "speed": {"ratio": [0.5, 0.7]}, "gap_m": [2.0, 6.0]},
                           "env": {"observation": ["lidar", "horizon_path", "ego_speed"], "predict_time": 2.0,
                                   "action": "offsets_speed"}})
    agent = LatticeAgent(env.obs_spec, env.action_space.shape[0], motion=True)
    world_only = pymunk.ShapeFilter(mask=WORLD_FILTER.categories)
    steps = 0
    for seed in range(3):
        obs, _ = env.reset(seed=100 + seed)
        agent.reset()
        for _ in range(120):
            for car in env.opponents.cars:
                probe = pymunk.Poly(None, [tuple(p) for p in car.shape.get_vertices()],
                                    transform=pymunk.Transform.translation(car.x, car.y).rotated(car.theta))
                probe.filter = world_only
                assert not env.world.space.shape_query(probe), (seed, car.index, car.x, car.y)
            obs, _, term, trunc, _ = env.step(agent.act(obs))
            steps += 1
            if term or trunc:
                break
    assert steps > 100


def test_bad_opponents_are_refused(ring):
    with pytest.raises(EnvConfigError, match="exactly one of ratio, mps"):
        ring_env(ring, opponents={"count": 1, "speed": {"ratio": [0.5, 0.6], "mps": [1.0, 1.0]}})
    with pytest.raises(EnvConfigError, match="opponents: count"):
        ring_env(ring, opponents={"count": 50})
    with pytest.raises(EnvConfigError, match="lane_offset_m is only read by line: lane"):
        ring_env(ring, opponents={"count": 1, "lane_offset_m": 0.3})
    env = ring_env(ring, opponents={"count": 1, "line": "lane", "lane_offset_m": 0.9})
    with pytest.raises(OpponentError, match="runs into a wall"):
        env.reset(seed=0)


def test_footprint_distance_against_sampled_points():
    rng = np.random.default_rng(0)
    from envs.world import box_corners

    for _ in range(50):
        a = (0.0, 0.0, rng.uniform(-math.pi, math.pi))
        b = (rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-math.pi, math.pi))
        ca, cb = box_corners(*a, 0.48, 0.1, 0.15), box_corners(*b, 0.48, 0.1, 0.15)
        # dense samples of both outlines: their closest pair
        def outline(c):
            return np.concatenate([p + np.linspace(0, 1, 200)[:, None] * (q - p) for p, q in zip(c, np.roll(c, -1, 0))])
        pa, pb = outline(ca), outline(cb)
        dense = np.sqrt(((pa[:, None] - pb[None]) ** 2).sum(-1)).min()
        got = footprint_distance(a, 0.48, 0.1, 0.15, b, 0.48, 0.1, 0.15)
        if dense > 0.01:  # apart: exact (to the sampling)
            assert got == pytest.approx(dense, abs=4e-3)


# ----------------------------------------------------------------------------------- speed action, ego_speed


def test_speed_action_scales_the_driven_speed(ring):
    env = ring_env(ring, env={"action": "offsets_speed", "observation": ["lidar", "horizon_path", "ego_speed"]})
    assert env.action_space.shape == (env.cfg.env.horizon + 1,)
    obs, _ = env.reset(seed=0)
    a = np.zeros(env.action_space.shape)
    a[-1] = 0.5
    for _ in range(10):
        obs, *_ = env.step(a)
    assert env.model.v == pytest.approx(1.0, abs=0.01)
    assert obs[-1] == pytest.approx(env.model.v)  # ego_speed is the last component
    a[-1] = 0.01  # below min_speed_ratio: clipped to it
    for _ in range(10):
        env.step(a)
    assert env.model.v == pytest.approx(env.cfg.env.min_speed_ratio * 2.0, abs=0.01)
    with pytest.raises(ValueError, match="and a speed ratio"):
        env.step(np.zeros(env.cfg.env.horizon))


# ----------------------------------------------------------------------------------- tracking


def test_tracker_recovers_a_constant_velocity_and_keeps_boxes_static():
    dt, v_ego = 0.1, 2.0
    tr = MotionTracker(dt)
    s_obj, s_box = 5.0, 3.0
    for k in range(6):
        # path-frame centroids: the ego moved v_ego dt along the path, the object 1.2 m/s and 0.3 m/s across
        cents = np.array([[s_obj + (1.2 - v_ego) * k * dt, 0.1 + 0.3 * k * dt], [s_box - v_ego * k * dt, -0.4]])
        tracks = tr.update(cents, v_ego * dt if k else 0.0)
    obj, box = tracks
    assert obj.vs == pytest.approx(1.2, abs=1e-9) and obj.vl == pytest.approx(0.3, abs=1e-9) and obj.moving
    assert abs(box.vs) < 1e-9 and not box.moving
    assert obj.ident != box.ident


@pytest.mark.parametrize("vs", [0.0, 1.0, 1.4, 3.0])
def test_space_time_rows_cover_exactly_the_stations_where_the_car_meets_the_object(vs):
    front, rear, v, ds = 0.48, 0.1, 2.0, 0.05
    s_obj = np.array([1.5, 1.8])  # the visible face; length 0.6 extends it to 2.1
    rows, _ = space_time_points(s_obj, np.zeros(2), vs, 0.0, v, 0.6, ds, front, rear)
    for sigma in np.linspace(-1.0, 12.0, 400):
        # independently: the car's footprint at station sigma and the object where it is at sigma / v
        lo, hi = 1.5 + vs / v * sigma, 2.1 + vs / v * sigma
        meets = sigma - rear <= hi and lo <= sigma + front
        if meets:
            assert np.any((rows >= sigma - rear - ds) & (rows <= sigma + front + ds)), (vs, sigma)
        else:  # no row within the footprint's window (to the fill spacing)
            assert not np.any((rows > sigma - rear + 2 * ds) & (rows < sigma + front - 2 * ds)), (vs, sigma)


def test_a_blocking_opponent_holds_its_offset_while_the_ego_is_beside(ring):
    env = ring_env(ring, opponents={"count": 1, "speed": {"ratio": [0.5, 0.5]}, "gap_m": [2.0, 2.0],
                                    "behaviour": "block", "block_range_m": 3.0, "block_lateral_speed_mps": 0.3,
                                    "block_max_offset_m": 0.3})
    env.reset(seed=2)
    car, veh = env.opponents.cars[0], env.vehicle
    beside = []
    for _ in range(60):
        info = run_zero(env, 1, offsets=-0.6)  # the ego passes 0.6 m to the right
        gap = car.progress - env._progress - (car.rear + veh.length - veh.rear_overhang)
        if -(car.front + car.rear + veh.length) < gap < 0.0:
            beside.append(car.block)
        if "episode_stats" in info:
            break
    assert len(beside) >= 5 and max(beside) - min(beside) < 1e-12  # held
    assert beside[0] < -0.05  # it had moved towards the ego's side (right) before


def test_space_time_rows_widen_by_the_lateral_spread_over_the_time_to_each_row():
    v, spread, vl = 2.0, 0.3, 0.1
    rows, lat = space_time_points(np.array([1.5, 1.8]), np.array([-0.1, 0.1]), 1.0, vl, v, 0.6, 0.05, 0.48, 0.1,
                                  spread=spread)
    for sigma in np.unique(rows)[::7]:
        at = lat[rows == sigma]
        t = max(sigma, 0.0) / v
        assert at.min() == pytest.approx(-0.1 + vl * t - spread * t, abs=1e-9)
        assert at.max() == pytest.approx(0.1 + vl * t + spread * t, abs=1e-9)
        assert np.all(np.diff(np.sort(at)) <= 0.02 + 1e-9)  # filled, 2 cm apart at most


def test_the_car_side_observation_has_the_envs_ego_speed(tmp_path):
    pytest.importorskip("onnx")
    from tests.helpers import car_side_planner

    env = PathPlanningEnv({"env": {"observation": ["lidar", "horizon_path", "ego_speed"], "lidar_beams": 30}})
    planner = car_side_planner(tmp_path, env)
    obs, _ = env.reset(seed=2)
    for _ in range(5):
        m = env.model
        car = planner.observe(env.scan().astype(np.float32), (m.x, m.y, m.v, m.theta))
        assert car[-1] == np.float32(obs[-1]) == np.float32(m.v)  # the speed the car's odometry gives
        obs, *_ = env.step(np.zeros(10))


def test_a_far_opponent_is_indexed_lazily_and_met_where_it_is(ring):
    """From 10 m back the ego closes on a car at half its speed: while far (Opponents.advance_far) the car's
    pymunk body lags its pose (`stale`), yet the rear-ending comes at the closed-form time (the body synced
    before the ego's first query near it), and between steps a synced body is exactly at the car's pose."""
    gap = 10.0
    env = ring_env(ring, opponents={"count": 1, "speed": {"ratio": [0.5, 0.5]}, "gap_m": [gap, gap]})
    env.reset(seed=7)
    car = env.opponents.cars[0]
    a = np.zeros(env.action_space.shape)
    stale_steps, stats = 0, None
    for _ in range(400):
        _, _, term, trunc, info = env.step(a)
        stale_steps += car.stale
        if not car.stale:
            assert tuple(car.body.position) == (car.x, car.y) and car.body.angle == car.theta
        if term or trunc:
            stats = info["episode_stats"]
            break
    assert stale_steps > 10
    assert stats["collided"] and stats["opponent_collisions"] == 1
    expect = rear_end_time(env.vehicle, gap)
    assert abs(stats["sim_time_s"] - expect) < 0.25, (stats["sim_time_s"], expect)


def test_a_moved_body_is_found_where_it_is_and_leaves_nothing_behind():
    """`reindex_moved` (envs/world.py): a shape query finds the body at its new pose only; and 200,000 moves
    with no query in between leave no entries behind in the spatial hash (chipmunk's own reindex alone keeps
    each old cell's entry until a query walks it: 13 MB here), measured in a process of its own."""
    import subprocess
    import sys

    from envs.world import reindex_moved

    space = pymunk.Space()
    space.use_spatial_hash(1.0, 10_000)
    body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
    shape = pymunk.Poly.create_box(body, (0.5, 0.3))
    space.add(body, shape)
    for x in (0.0, 7.3, -3.1):
        body.position = (x, 2.0)
        reindex_moved(space, body, [shape])
    at = lambda x: bool(space.point_query((x, 2.0), 0.0, pymunk.ShapeFilter()))  # noqa: E731
    assert at(-3.1) and not at(0.0) and not at(7.3)
    script = (
        "import sys, pymunk\n"
        "from pymunk._chipmunk import lib\n"
        "from envs.world import reindex_moved\n"
        "rss = lambda: int(open('/proc/self/statm').read().split()[1]) * 4096 / 1e6\n"
        "s = pymunk.Space(); s.use_spatial_hash(1.0, 200000)\n"
        "b = pymunk.Body(body_type=pymunk.Body.KINEMATIC); sh = pymunk.Poly.create_box(b, (0.5, 0.3)); s.add(b, sh)\n"
        "r0 = rss()\n"
        "for i in range(200000):\n"
        "    lib.cpBodySetPosition(b._body, ((i * 0.05) % 100, 0.0))\n"
        "    reindex_moved(s, b, [sh]) if sys.argv[1] == 'new' else lib.cpSpaceReindexShapesForBody(s._space, b._body)\n"
        "print(rss() - r0)\n")
    grown = {k: float(subprocess.run([sys.executable, "-c", script, k], capture_output=True, text=True,
                                     check=True).stdout) for k in ("new", "old")}
    assert grown["old"] > 6.0 and grown["new"] < 2.0, grown


def test_path_turn_of_an_arc_is_its_length_over_its_radius():
    from agents.lattice import path_turn
    for radius, length in ((4.0, 4.0), (1.5, 3.0), (10.0, 2.0)):
        phi = np.linspace(0.0, length / radius, 10)
        path = np.column_stack([radius * np.sin(phi), radius * (1.0 - np.cos(phi))])
        # the first and last segments' headings are those of their chords: phi[1] / 2 and (phi[-2] + phi[-1]) / 2
        assert path_turn(path) == pytest.approx((phi[-2] + phi[-1]) / 2 - phi[1] / 2, rel=1e-12)
        assert path_turn(path * [1.0, -1.0]) == pytest.approx(path_turn(path), rel=1e-12)  # a right turn


@pytest.mark.parametrize("max_turn, passes", [(0.8, False), (1.2, True)])
def test_no_pass_is_started_where_the_horizon_path_bends_more_than_pass_max_turn_rad(ring, max_turn, passes):
    """On the ring (radius 4 m) the 4 m horizon path turns by ~0.9 rad everywhere: below 0.9 the lattice follows
    the slower car for the whole episode without touching it, above it passes as without the rule."""
    env = ring_env(ring, opponents={"count": 1, "speed": {"ratio": [0.5, 0.5]}, "gap_m": [4.0, 4.0]},
                   env={"observation": ["lidar", "horizon_path", "ego_speed"], "action": "offsets_speed"})
    agent = LatticeAgent(env.obs_spec, env.action_space.shape[0], motion=True, pass_max_turn_rad=max_turn)
    obs, _ = env.reset(seed=11)
    agent.reset()
    car, rel = env.opponents.cars[0], []
    while True:
        obs, _, term, trunc, info = env.step(agent.act(obs))
        rel.append(car.progress - env._progress)
        if term or trunc:
            break
    stats = info["episode_stats"]
    assert not stats["collided"] and stats["opponents_caught"] == 1, stats
    assert stats["overtakes"] == int(passes)
    if not passes:  # the opponent's rear axle stayed ahead of the ego's front all along
        assert min(rel) > env.vehicle.length - env.vehicle.rear_overhang
