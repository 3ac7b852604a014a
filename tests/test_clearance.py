"""The plain-float obstacle clearance against pymunk's own point queries (an independent computation)."""
import math

import numpy as np
import pytest

from envs.world import World


def _pymunk_clearance(world: World) -> float:
    """Footprint-to-box distance from pymunk: vertex-to-shape queries both ways (exact for convex)."""
    world.car_shape.cache_bb()
    car = [world.car_body.local_to_world(v) for v in world.car_shape.get_vertices()]
    best = math.inf
    for shape in world.obstacle_shapes:
        best = min(best, *(shape.point_query(v).distance for v in car))
        best = min(best, *(world.car_shape.point_query(v).distance for v in shape.get_vertices()))
    return best


def test_clearance_equals_pymunk_vertex_queries_on_random_poses():
    rng = np.random.default_rng(0)
    world = World([])
    world.set_obstacles(rng.uniform(-2, 2, size=(4, 2)), (0.35, 0.5))
    checked = 0
    for _ in range(2000):
        x, y, th = *rng.uniform(-3, 3, size=2), rng.uniform(-math.pi, math.pi)
        world.set_car_pose(x, y, th)
        ref = _pymunk_clearance(world)
        got = world.obstacle_clearance(near=math.inf)
        if ref > 1e-9:  # apart: exact distance
            assert abs(got - ref) < 1e-9
            checked += 1
        else:  # touching or overlapping: 0
            assert got <= 1e-9
    assert checked > 1000


def test_below_skips_only_boxes_that_cannot_lower_the_minimum():
    world = World([])
    world.set_obstacles(np.array([[1.0, 0.0], [5.0, 0.0]]))
    world.set_car_pose(0.0, 0.0, 0.0)  # the nose is length - rear overhang = 0.4551 m ahead of the rear axle
    assert world.obstacle_clearance(near=math.inf) == pytest.approx(1.0 - 0.175 - (0.58 - 0.5 * (0.58 - 0.3302)))
    assert world.obstacle_clearance(near=math.inf, below=0.1) == math.inf  # nothing can beat 0.1 m
    assert world.obstacle_clearance(near=math.inf, below=0.5) == world.obstacle_clearance(near=math.inf)
