"""The compiled lidar (envs/lidar_kernel.py) against pymunk's own queries, bit for bit: random scans in rooms
with walls on the grid's cell lines, beams through vertices, a zero-length segment, origins on walls and in
boxes (against Chipmunk's bounding-box tree), on skir and the held-out map with boxes (against the world's own
spatial-hash queries too), moving boxes and opponents' cars where their bodies are; and pymunk's queries
wherever the space holds a shape the scene does not know, or PWL_JIT=0."""
import math

import numpy as np
import pymunk
import pytest

from envs.path_env import PathPlanningEnv
from envs.world import World


def _pymunk_scan(world: World, x: float, y: float, theta: float) -> np.ndarray:
    """The world's scan with the compiled scene switched off (cpSpaceSegmentQueryFirst through the world's
    spatial hash)."""
    scene = world.lidar.scene
    world.lidar.scene = None
    try:
        return world.lidar.scan(x, y, theta)
    finally:
        world.lidar.scene = scene


def _tree_scan(world: World, x: float, y: float, theta: float) -> np.ndarray:
    """The definition: the same walls and boxes in a space of Chipmunk's default bounding-box tree, one
    public `segment_query_first` per beam. (The spatial hash the world queries misses shapes where a beam starts
    exactly on one of its 1 m cell lines and runs towards -x or -y: its walk starts one cell late.)"""
    space = pymunk.Space()
    for shape in world.space.shapes:
        if isinstance(shape, pymunk.Segment):
            space.add(pymunk.Segment(space.static_body, shape.a, shape.b, 0.0))
        elif shape is not world.car_shape:
            space.add(pymunk.Poly(space.static_body, shape.get_vertices()))
    lid = world.lidar
    ox, oy = x + lid.offset * math.cos(theta), y + lid.offset * math.sin(theta)
    ends = np.column_stack([np.cos(lid.angles + theta), np.sin(lid.angles + theta)]) * lid.max_range
    ends[:, 0] += ox
    ends[:, 1] += oy
    out = []
    for ex, ey in ends:
        hit = space.segment_query_first((ox, oy), (float(ex), float(ey)), 0.0, pymunk.ShapeFilter())
        out.append(1.0 if hit is None else hit.alpha)
    return np.array(out) * lid.max_range


def test_chipmunks_spatial_hash_misses_a_box_that_the_tree_and_the_kernel_see():
    """The case behind `_tree_scan`'s note: a beam from (0, -5) towards -x meets the box before the wall."""
    w = World([np.array([[-4.0, -2.0], [4.0, -2.0], [4.0, -1.5]])])
    w.set_obstacles(np.array([[-1.5, -2.0]]))
    th = 3.9269908169872414  # beam 10 of 108 points at th + angles[10]
    got, tree, hashed = w.lidar.scan(0.0, -5.0, th), _tree_scan(w, 0.0, -5.0, th), _pymunk_scan(w, 0.0, -5.0, th)
    np.testing.assert_array_equal(got, tree)
    assert got[10] == pytest.approx(3.1230071) and hashed[10] == pytest.approx(3.3164677)


def _tricky_walls():
    """A room, a zig-zag with vertices on whole and half metres (the grid's cell lines), an axis-aligned
    wall, a wall with a repeated vertex (a zero-length segment) and a long diagonal."""
    room = np.array([[-6.0, -6.0], [6.0, -6.0], [6.0, 6.0], [-6.0, 6.0]])
    zig = np.array([[-3.0, 1.0], [-1.5, 2.5], [0.0, 1.0], [1.5, 2.5], [3.0, 1.0], [3.0, 1.0], [1.0, 0.5]])
    bar = np.array([[-4.0, -2.0], [4.0, -2.0], [4.0, -1.5]])
    diag = np.array([[-5.5, -5.5], [5.3, 4.7], [5.2, 4.9]])
    return [room, zig, bar, diag]


def test_the_compiled_scene_is_used_on_the_static_scene():
    w = World(_tricky_walls())
    assert w.lidar.scene is not None
    assert w.lidar._scene_shapes == len(w.space.shapes)


@pytest.mark.parametrize("beams,offset,max_range", [(108, 0.0, 30.0), (1081, 0.27, 10.0), (1, 0.1, 30.0)])
def test_random_scans_equal_pymunks_bit_for_bit(beams, offset, max_range):
    rng = np.random.default_rng(beams)
    w = World(_tricky_walls(), lidar_beams=beams, lidar_offset=offset, lidar_range=max_range)
    hits = 0
    for k in range(300):
        if k % 50 == 0:  # boxes, some on whole metres
            w.set_obstacles(np.round(rng.uniform(-5, 5, size=(6, 2)) * (2 if k % 100 else 1)) / 2)
        x, y, th = *rng.uniform(-5.8, 5.8, size=2), rng.uniform(-math.pi, math.pi)
        if k % 7 == 0:  # aimed so that beams pass through vertices exactly
            x, y, th = float(rng.integers(-5, 6)), float(rng.integers(-5, 6)), math.pi / 4 * int(rng.integers(8))
        got, ref = w.lidar.scan(x, y, th), _tree_scan(w, x, y, th)
        np.testing.assert_array_equal(got, ref)
        if k % 7:  # off the cell lines the world's own (hashed) queries agree too
            np.testing.assert_array_equal(got, _pymunk_scan(w, x, y, th))
        hits += int(np.sum(ref < max_range))
    assert hits > 0


def test_an_origin_on_a_wall_or_in_a_box_reads_zero_everywhere_as_pymunk():
    w = World(_tricky_walls())
    w.set_obstacles(np.array([[2.0, -4.0]]))
    for x, y in [(0.0, -2.0), (-1.5, 2.5), (-0.75, 1.75), (2.0, -4.0), (2.1, -3.9), (2.175, -4.0), (6.0, 0.0)]:
        for th in (0.0, 1.0, -2.5):
            got, ref = w.lidar.scan(x, y, th), _tree_scan(w, x, y, th)
            np.testing.assert_array_equal(got, ref)
    assert not w.lidar.scan(2.0, -4.0, 0.0).any()  # in the box: every beam's first hit is at 0


@pytest.mark.parametrize("pool", ["assets/tracks/skir", "assets/tracks/heldout"])
def test_scans_on_tracks_with_boxes_equal_pymunks(pool):
    env = PathPlanningEnv({"track": {"pool": [pool]}, "obstacles": {"layout": "random", "count": 6}})
    rng = np.random.default_rng(7)
    for k in range(400):
        if k % 40 == 0:
            env.reset(seed=int(rng.integers(1 << 30)))
        w = env.world
        if k % 2:  # near a box
            x, y = w.obstacles[rng.integers(len(w.obstacles))] + rng.normal(0.0, 0.4, 2)
        else:  # near the raceline
            p = env.track.waypoints[rng.integers(len(env.track.waypoints))]
            x, y = p[0] + rng.normal(0.0, 0.4), p[1] + rng.normal(0.0, 0.4)
        th = rng.uniform(-math.pi, math.pi)
        np.testing.assert_array_equal(w.lidar.scan(x, y, th), _pymunk_scan(w, x, y, th))


def test_any_other_shape_in_the_space_is_scanned_by_pymunk():
    """An opponent's car (envs/opponents.py) is one more shape: the beams must meet it."""
    w = World(_tricky_walls())
    free = w.lidar.scan(-5.0, 0.0, 0.0)
    body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
    body.position = (-3.0, 0.0)
    other = pymunk.Poly(body, [(-0.2, -0.2), (0.2, -0.2), (0.2, 0.2), (-0.2, 0.2)])
    w.space.add(body, other)
    seen = w.lidar.scan(-5.0, 0.0, 0.0)
    mid = len(seen) // 2  # the beam straight ahead
    assert seen[mid] == pytest.approx(1.8, abs=2e-3) and free[mid] > 1.8
    w.space.remove(body, other)
    np.testing.assert_array_equal(w.lidar.scan(-5.0, 0.0, 0.0), free)


def test_moving_boxes_are_seen_where_their_bodies_are():
    w = World(_tricky_walls())
    w.set_obstacles(np.array([[-3.0, 0.0], [2.0, -4.0]]), moving=True)
    w.move_obstacles(np.array([[-2.0, 0.0], [2.5, -4.2]]))
    assert len(w.space.shapes) == w.lidar._scene_shapes  # the compiled scene
    seen = w.lidar.scan(-5.0, 0.0, 0.0)
    assert seen[len(seen) // 2] == pytest.approx(3.0 - 0.175, abs=2e-3)
    rng = np.random.default_rng(5)
    for _ in range(100):
        w.move_obstacles(rng.uniform(-5.0, 5.0, size=(2, 2)))
        x, y, th = *rng.uniform(-5.8, 5.8, size=2), rng.uniform(-math.pi, math.pi)
        np.testing.assert_array_equal(w.lidar.scan(x, y, th), _pymunk_scan(w, x, y, th))


def test_opponents_cars_are_seen_where_their_bodies_are():
    """envs/opponents.py registers each car (World.add_lidar_mover): scans in traffic equal pymunk's."""
    env = PathPlanningEnv({"opponents": {"count": 2, "speed": {"ratio": [0.5, 0.7]}, "gap_m": [2.0, 5.0]},
                           "obstacles": {"layout": "random", "count": 2},
                           "env": {"observation": ["lidar", "horizon_path", "ego_speed"], "action": "offsets_speed"}})
    rng = np.random.default_rng(2)
    env.reset(seed=2)
    w, m = env.world, env.model
    assert len(w.space.shapes) == w.lidar._scene_shapes
    sees_a_car = 0
    for k in range(300):
        action = np.concatenate([rng.uniform(-0.3, 0.3, env.cfg.env.horizon), [1.0]])
        _, _, term, trunc, _ = env.step(action)
        np.testing.assert_array_equal(w.lidar.scan(m.x, m.y, m.theta), _pymunk_scan(w, m.x, m.y, m.theta))
        car = env.opponents.cars[0]
        sees_a_car += math.hypot(car.x - m.x, car.y - m.y) < 8.0
        if term or trunc:
            env.reset(seed=int(rng.integers(1 << 30)))
    assert sees_a_car > 50


def test_pwl_jit_0_scans_with_pymunk(monkeypatch):
    monkeypatch.setenv("PWL_JIT", "0")
    assert World(_tricky_walls()).lidar.scene is None
