"""The skipped queries of envs/free_space.py: the wall field is a lower bound of the exact distance to the wall
segments (and within 3 cells + 1 cm of it), every substep `clear_substeps` passes is one where `World.drive_car` finds no
contact (at any step length and turn), and episodes with the skip equal those without it bit for bit."""
import math

import numpy as np
import pytest

from envs.free_space import WallField
from envs.path_env import PathPlanningEnv
from envs.world import World


def _walls():
    room = np.array([[-6.0, -6.0], [6.0, -6.0], [6.0, 6.0], [-6.0, 6.0]])
    zig = np.array([[-3.0, 1.0], [-1.5, 2.5], [0.0, 1.0], [1.5, 2.5], [3.0, 1.0], [1.0, 0.5]])
    bar = np.array([[-4.0, -2.0], [4.0, -2.0], [4.0, -1.7]])
    return [room, zig, bar]


def _segment_distance(p: np.ndarray, walls) -> np.ndarray:
    """Exact distance (n,) from points p (n, 2) to the closed polylines' segments."""
    best = np.full(len(p), np.inf)
    for w in walls:
        for a, b in zip(w, np.roll(w, -1, axis=0)):
            d = b - a
            t = np.clip(((p - a) @ d) / max(d @ d, 1e-300), 0.0, 1.0)
            best = np.minimum(best, np.hypot(*(p - a - t[:, None] * d).T))
    return best


@pytest.mark.parametrize("pool", [None, "assets/tracks/heldout"])
def test_the_field_is_a_lower_bound_of_the_wall_distance_within_3_cells(pool):
    walls = _walls() if pool is None else PathPlanningEnv({"track": {"pool": [pool]}}).world.walls
    field = WallField(walls)
    pts = np.concatenate(walls)
    rng = np.random.default_rng(0)
    p = rng.uniform(pts.min(axis=0) - 1.0, pts.max(axis=0) + 1.0, size=(20000, 2))
    col = np.floor((p[:, 0] - field.ox) / field.h).astype(int)
    row = np.floor((p[:, 1] - field.oy) / field.h).astype(int)
    bound = field.cm[row, col] * 0.01
    exact = _segment_distance(p, walls)
    assert (bound <= exact).all()
    near = exact < 2.5
    # it gives up the point's and the wall's offsets from their cells' centres and the bound's own 1.54 cells
    assert (bound[near] >= exact[near] - (2.0 * math.sqrt(2.0) + 0.125) * field.h - 0.01).all()
    assert near.sum() > 1000


def test_every_substep_found_clear_is_one_drive_car_finds_clear():
    w = World(_walls())
    rng = np.random.default_rng(1)
    w.set_obstacles(rng.uniform(-5.0, 5.0, size=(8, 2)))
    out = np.zeros(1, dtype=bool)
    clear = contacts = 0
    for k in range(20000):
        px, py, pth = *rng.uniform(-5.8, 5.8, size=2), rng.uniform(-math.pi, math.pi)
        step = rng.choice([0.02, 0.1, 0.3, 0.8])  # up to beyond half the car's length (the sweep's bisection)
        turn = rng.uniform(-0.6, 0.6) * step
        heading = pth + rng.normal(0.0, 0.3)
        row = np.array([[px + step * math.cos(heading), py + step * math.sin(heading), pth + turn]])
        w.set_car_pose(px, py, pth)
        n = w.clear_substeps(row, 1, out)
        touching = w.drive_car(*row[0])
        if n:
            clear += 1
            assert not touching, (px, py, pth, row)
        contacts += touching
    assert clear > 5000 and contacts > 500


@pytest.mark.parametrize("config,scale", [
    ({"obstacles": {"layout": "random", "count": 6}}, 0.7),
    ({"obstacles": {"layout": "random", "count": 3}, "env": {"dt": 0.05, "speed": 5.0, "lidar_offset": 0.27}}, 0.3),
    ({"opponents": {"count": 1, "speed": {"ratio": [0.3, 0.5]}, "gap_m": [2.0, 4.0]},
      "env": {"dt": 0.05, "speed": 5.0}}, 0.3),
    ({"track": {"pool": ["assets/tracks/heldout"]}, "obstacles": {"layout": "random", "count": 8},
      "env": {"speed": None, "vehicle": {"model": "single_track"}, "predict_time": 1.0}}, 0.3),
    ({"opponents": {"count": [1, 2], "speed": {"ratio": [0.5, 0.7]}, "gap_m": [2.0, 6.0], "behaviour": "block"},
      "obstacles": {"layout": "random", "count": 2},
      "env": {"observation": ["lidar", "horizon_path", "ego_speed"], "action": "offsets_speed"}}, 0.5),
])
def test_episodes_with_the_skip_equal_those_without_bit_for_bit(config, scale):
    def run(skip: bool) -> list:
        env = PathPlanningEnv(config)
        if not skip:
            for _, world in env._built.values():
                world.clear_substeps = lambda rows, n, out, margin=None: (out.fill(False), 0)[1]
        space, rng = env.action_space, np.random.default_rng(3)
        obs, _ = env.reset(seed=3)
        log = [obs]
        for _ in range(600):
            action = rng.uniform(space.low, space.high) * scale
            if env.cfg.env.action == "offsets_speed":
                action[-1] = rng.uniform(0.5, 1.0)
            obs, reward, term, trunc, info = env.step(action)
            log.append(np.concatenate([obs, [reward, term, trunc, *env.world.pose, env.model.v]]))
            if term or trunc:
                log.append(np.array([v for v in info["episode_stats"].values() if isinstance(v, float)]))
                obs, _ = env.reset()
        return log

    a, b = run(True), run(False)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
