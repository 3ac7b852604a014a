"""Moving boxes (obstacles.motion, envs/moving_boxes.py) against closed forms on a ring track."""
from __future__ import annotations

import math

import numpy as np
import pytest

from envs.config import EnvConfigError
from envs.path_env import PathPlanningEnv
from envs.world import box_polygons
from tests.helpers import write_circle_track


@pytest.fixture(scope="module")
def ring(tmp_path_factory):
    return write_circle_track(tmp_path_factory.mktemp("ring"))  # walls at r = 3 m and 5 m about (6, 6)


def ring_env(ring, motion, layout="random", count=1, **env):
    m, r = ring
    return PathPlanningEnv({"track": {"map": str(m), "raceline": str(r)},
                            "obstacles": {"layout": layout, "count": count, "motion": motion},
                            "env": {"observation": ["lidar", "horizon_path"], **env}})


def test_across_boxes_bounce_between_the_walls_at_their_speed(ring):
    env = ring_env(ring, {"kind": "across", "speed": [0.5, 0.5]}, time_limit_s=60.0)
    env.reset(seed=3)
    radii, corners_r = [], []
    for _ in range(120):  # 12 s: the box crosses the 2 m track (about 1.5 m of travel) several times
        env.world.set_car_pose(6.0, 6.0, 0.0)  # the ego parked in the ring's hole, out of the way
        env.box_motion.advance(0.1)
        centres = env.box_motion.at(1.0)
        env.world.move_obstacles(centres)
        radii.append(math.hypot(*(centres[0] - 6.0)))
        corners_r.append(np.hypot(*(box_polygons(centres, env._obstacle_size)[0] - 6.0).T))
    radii = np.array(radii)
    steps = np.abs(np.diff(radii))
    turning = np.r_[False, np.diff(np.sign(np.diff(radii))) != 0, False][1:]
    assert np.allclose(steps[~turning], 0.05, atol=2e-3)  # 0.5 m/s x 0.1 s along the normal (radial)
    corners_r = np.array(corners_r)
    assert corners_r.min() >= 3.0 + 0.05 - 0.03 and corners_r.max() <= 5.0 - 0.05 + 0.03  # off the walls
    assert radii.min() < 3.5 and radii.max() > 4.5  # it goes from wall to wall


def test_along_boxes_move_along_the_raceline(ring):
    env = ring_env(ring, {"kind": "along", "speed": [0.4, 0.4]})
    env.reset(seed=1)
    start = env.world.obstacles[0].copy()
    a0 = math.atan2(*(start - 6.0)[::-1])
    for _ in range(10):  # 1 s of planning steps
        env.step(np.zeros(env.cfg.env.horizon))
    end = env.world.obstacles[0]
    a1 = math.atan2(*(end - 6.0)[::-1])
    arc = ((a1 - a0) % (2 * math.pi)) * 4.0  # the ring's raceline: radius 4 m, counter-clockwise
    assert arc == pytest.approx(0.4, abs=0.01)
    assert math.hypot(*(end - 6.0)) == pytest.approx(math.hypot(*(start - 6.0)), abs=1e-3)  # same offset (the 200-gon)


def test_the_ego_meets_a_moving_box_where_it_is(ring):
    env = ring_env(ring, {"kind": "along", "speed": [0.5, 0.5]})
    env.reset(seed=0)
    for _ in range(400):
        _, _, term, trunc, info = env.step(np.zeros(env.cfg.env.horizon))
        if term or trunc:
            break
    stats = info["episode_stats"]
    assert stats["collided"] and stats["min_clearance_m"] == 0.0  # caught up with it on the raceline
    assert env.world.car_touches()  # the contact is with the box where it is now


def test_motion_needs_boxes_and_no_opponents(ring):
    with pytest.raises(EnvConfigError, match="set obstacles.layout too"):
        ring_env(ring, {"kind": "across"}, layout="none", count=0)
    m, r = ring
    with pytest.raises(EnvConfigError, match="use one of the two"):
        PathPlanningEnv({"track": {"map": str(m), "raceline": str(r)}, "opponents": {"count": 1},
                         "obstacles": {"layout": "random", "count": 1, "motion": {"kind": "across"}}})
    with pytest.raises(EnvConfigError, match="obstacles.motion.kind"):
        ring_env(ring, {"kind": "sideways"})
