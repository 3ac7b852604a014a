"""pymunk world: lidar against known distances, collisions by shape overlap, clearance."""
import math

import numpy as np
import pymunk
import pytest

from envs.world import World


def square_room(half=5.0):
    return [np.array([[-half, -half], [half, -half], [half, half], [-half, half]])]


def test_beam_reads_known_wall_distance():
    w = World(square_room(5.0), lidar_beams=5, lidar_fov=math.radians(270.0), lidar_offset=0.0)
    # beams at -135, -67.5, 0, 67.5, 135 deg; car at (1, 0) facing +x
    r = w.lidar.scan(1.0, 0.0, 0.0)
    assert r[2] == pytest.approx(4.0, abs=0.01)
    assert r[3] == pytest.approx(5.0 / math.sin(math.radians(67.5)), abs=0.01)
    np.testing.assert_allclose(w.lidar.angles, np.radians([-135, -67.5, 0, 67.5, 135]))
    # mounting offset: cast from 0.3 m ahead of the rear axle
    w2 = World(square_room(5.0), lidar_beams=5, lidar_offset=0.3)
    assert w2.lidar.scan(1.0, 0.0, 0.0)[2] == pytest.approx(3.7, abs=0.01)
    # Cartesian points (eq. 1) land on the wall x = 5 in the world
    pts = w2.lidar.points(w2.lidar.scan(1.0, 0.0, 0.0))
    assert pts[2, 0] + 1.0 == pytest.approx(5.0, abs=0.01)


def test_lidar_ignores_car_and_sees_obstacles_and_matches_public_api():
    w = World(square_room(5.0), lidar_beams=108)
    w.set_car_pose(0.0, 0.0, 0.0)
    w.set_obstacles(np.array([[2.0, 0.0]]))
    r = w.lidar.scan(0.0, 0.0, 0.0)
    mid = np.argmin(np.abs(w.lidar.angles))
    assert r[mid] == pytest.approx(2.0 - 0.175, abs=0.03)  # the box face, not the car's own shape
    # the fast path equals pymunk's public Space.segment_query_first
    f = pymunk.ShapeFilter(mask=0b01)
    for a, ri in zip(w.lidar.angles, r):
        hit = w.space.segment_query_first((0.0, 0.0), (30 * math.cos(a), 30 * math.sin(a)), 0.0, f)
        assert ri == pytest.approx(30.0 if hit is None else hit.alpha * 30.0, abs=1e-9)
    # nothing to hit: max range
    open_world = World([], lidar_beams=3)
    np.testing.assert_allclose(open_world.lidar.scan(0, 0, 0), 30.0)


def test_collision_is_shape_overlap():
    w = World(square_room(5.0))
    p = w.vehicle
    front = p.length - p.rear_overhang
    w.set_car_pose(0.0, 0.0, 0.0)
    assert not w.car_collides()
    w.set_car_pose(5.0 - front - 0.01, 0.0, 0.0)  # front bumper 1 cm from the wall
    assert not w.car_collides()
    w.set_car_pose(5.0 - front + 0.01, 0.0, 0.0)
    assert w.car_collides()
    # rotated 90 deg: now the width matters, not the length
    w.set_car_pose(5.0 - p.width / 2 - 0.01, 0.0, math.pi / 2)
    assert not w.car_collides()
    w.set_obstacles(np.array([[0.0, 0.0]]))
    w.set_car_pose(-0.175 - front - 0.01, 0.0, 0.0)
    assert not w.car_collides()
    w.set_car_pose(-0.175 - front + 0.01, 0.0, 0.0)
    assert w.car_collides()  # front bumper 1 cm into the box at the origin
    w.set_obstacles(np.zeros((0, 2)))
    assert not w.car_collides()


def test_obstacle_clearance_closed_form():
    w = World(square_room(10.0))
    w.set_obstacles(np.array([[2.0, 0.0]]))
    p = w.vehicle
    w.set_car_pose(0.0, 0.0, 0.0)
    front = p.length - p.rear_overhang
    assert w.obstacle_clearance() == pytest.approx(2.0 - 0.175 - front, abs=1e-9)
    w.set_car_pose(2.0, 1.0, 0.0)  # beside the box: gap between y = 0.175 and the car's side
    assert w.obstacle_clearance() == pytest.approx(1.0 - p.width / 2 - 0.175, abs=1e-9)


def test_occupied_cells_are_solid():
    from types import SimpleNamespace

    # a 10 x 10 m map, 0.1 m cells, origin (-5, -5); the block x in [1, 4], y in [-2, 2] is occupied
    occupied = np.zeros((100, 100), bool)
    occupied[30:70, 60:90] = True
    occ = SimpleNamespace(occupied=occupied, resolution=0.1, origin=(-5.0, -5.0, 0.0))
    block = [np.array([[1.0, -2.0], [4.0, -2.0], [4.0, 2.0], [1.0, 2.0]])]
    w = World(square_room(5.0) + block, occupancy=occ)
    w.set_car_pose(2.0, 0.0, 0.0)  # wholly inside the block: crosses no wall segment
    assert not w.car_touches()
    assert w.car_in_solid() and w.car_collides()
    w.set_car_pose(-2.0, 0.0, 0.0)
    assert not w.car_collides()
    w.set_car_pose(20.0, 0.0, 0.0)  # off the map
    assert w.car_collides()
    w.set_car_pose(0.999 - 0.4551, 0.0, 0.0)  # rear axle in free space, the bumper just short of the block
    assert not w.car_collides()
    # without a grid the old behaviour: a car inside a wall touches nothing
    w0 = World(square_room(5.0) + block)
    w0.set_car_pose(2.0, 0.0, 0.0)
    assert not w0.car_collides()
