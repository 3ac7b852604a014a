"""The fast paths of envs/world.py equal their plain definitions: the lidar against one public pymunk
query per beam, the substep clearance gate against the running minimum computed at every pose."""
import math

import numpy as np
import pymunk
import pytest

from envs.path_env import PathPlanningEnv
from envs.world import CAR_FILTER, LIDAR_FILTER, World


def _room_with_pillars():
    """A 10 m square room and a zig-zag wall inside: beams hit walls at every angle and range."""
    room = np.array([[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0], [-5.0, 5.0]])
    inner = np.array([[-2.0, 1.0], [0.0, 2.5], [2.0, 1.0], [0.5, 1.5]])
    return [room, inner]


def _public_scan(world: World, x: float, y: float, theta: float) -> np.ndarray:
    """One Space.segment_query_first per beam (pymunk's public API, the definition of a range)."""
    lid = world.lidar
    ox, oy = x + lid.offset * math.cos(theta), y + lid.offset * math.sin(theta)
    r, out = lid.max_range, []
    for a in lid.angles:
        end = (ox + r * math.cos(theta + a), oy + r * math.sin(theta + a))
        hit = world.space.segment_query_first((ox, oy), end, 0.0, LIDAR_FILTER)
        out.append(r if hit is None else hit.alpha * r)
    return np.array(out)


@pytest.mark.parametrize("beams,offset,max_range", [(108, 0.0, 30.0), (37, 0.27, 6.0), (1, 0.1, 30.0)])
def test_lidar_equals_one_public_query_per_beam(beams, offset, max_range):
    rng = np.random.default_rng(beams)
    w = World(_room_with_pillars(), lidar_beams=beams, lidar_offset=offset, lidar_range=max_range)
    w.set_obstacles(rng.uniform(-4, 4, size=(4, 2)))
    hits = 0
    for _ in range(200):
        x, y, th = *rng.uniform(-4.5, 4.5, size=2), rng.uniform(-math.pi, math.pi)
        w.set_car_pose(x, y, th)
        got, ref = w.lidar.scan(x, y, th), _public_scan(w, x, y, th)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
        hits += int(np.sum(ref < max_range))
    assert hits > 0
    first = w.lidar.scan(0.0, 0.0, 0.0)
    kept = first.copy()
    w.lidar.scan(1.0, 1.0, 1.0)
    np.testing.assert_array_equal(first, kept)  # each scan is a new array, not a view of the buffers


def _running_min(world: World, poses, lowest: float) -> float:
    """The definition: obstacle_clearance after every pose, passing the running minimum as `below`."""
    for x, y, th in poses:
        world.set_car_pose(x, y, th)
        lowest = min(lowest, world.obstacle_clearance(below=lowest))
    return lowest


def _clearance(world: World, x: float, y: float, th: float) -> float:
    """obstacle_clearance at (x, y, th) with no gate at all."""
    world.set_car_pose(x, y, th)
    return world.obstacle_clearance(math.inf, math.inf)


def test_gated_clearance_equals_the_running_minimum_bit_for_bit_and_never_misses_a_contact():
    rng = np.random.default_rng(0)
    world = World([])
    boxes = rng.uniform(-3, 3, size=(4, 2))
    world.set_obstacles(boxes, (0.35, 0.5))
    contacts = visited = 0
    for trial in range(600):
        start = boxes[trial % 4] + rng.uniform(-3.5, 3.5, size=2)
        heading = rng.uniform(-math.pi, math.pi)
        steps = rng.normal(0.0, 0.12, size=(10, 3)).cumsum(0)  # a wandering substep sequence
        poses = [(start[0] + dx, start[1] + dy, heading + 3 * dth) for dx, dy, dth in steps]
        lowest = [math.inf, 0.4, 2.0][trial % 3]
        got = world.min_clearance_along(poses, lowest)
        assert got == _running_min(world, poses, lowest)  # exact, not approximately
        exact = min(_clearance(world, x, y, th) for x, y, th in poses)  # no gate
        if exact <= 1.5:
            assert got == min(lowest, exact)
            visited += 1
        touching = False
        for x, y, th in poses:
            world.set_car_pose(x, y, th)
            touching |= world.car_touches()
        if touching:  # a box overlapping the footprint (pymunk's shape query) gives clearance 0
            assert got == 0.0
            contacts += 1
    assert contacts > 20 and visited > 200


def test_env_min_clearance_is_the_minimum_over_its_substep_poses():
    env = PathPlanningEnv({"obstacles": {"layout": "4obs"}, "env": {"predict_time": 2.0}})
    env.record_frames = True  # substep poses (x, y, theta, v) of every step
    env.reset(seed=3)
    env.action_space.seed(3)
    world = World([], env.vehicle)
    world.set_obstacles(env.world.obstacles, env.world.obstacle_size)
    exact = _clearance(world, env.model.x, env.model.y, env.model.theta)
    for _ in range(400):
        _, _, term, trunc, _ = env.step(env.action_space.sample() * 0.3)
        for x, y, th, _ in env.frame_data()["substeps"]:
            exact = min(exact, _clearance(world, x, y, th))
        if term or trunc:
            break
    stat = env.episode_stats(False, False)["min_clearance_m"]
    assert exact <= 1.5 and stat == pytest.approx(exact, abs=1e-12)


def test_a_pool_builds_each_tracks_world_once_and_a_cached_world_gives_the_same_episode():
    from pwl.core.paths import SKIR

    heldout = SKIR.parent / "heldout"
    cfg = {"track": {"pool": [str(SKIR), str(heldout)], "order": "cycle"}, "env": {"time_limit_s": 1.0}}
    env = PathPlanningEnv(cfg)
    seen, first = {}, {}
    for episode in range(6):
        obs, info = env.reset(seed=10 + episode)
        seen.setdefault(info["track"], set()).add(id(env.world))
        rollout = [obs]
        for _ in range(5):
            rollout.append(env.step(np.full(env.action_space.shape, 0.1))[0])
        if episode in (2, 3):  # on the World kept from episodes 0 and 1
            first[info["track"]] = np.array(rollout)
    assert {k: len(v) for k, v in seen.items()} == {"skir": 1, "heldout": 1}  # one World per track, kept
    for episode, name in ((2, "skir"), (3, "heldout")):  # a fresh env (fresh Worlds): the same rollouts
        fresh = PathPlanningEnv(cfg)
        obs, info = fresh.reset(seed=10 + episode, options={"track": episode % 2})
        assert info["track"] == name
        rollout = [obs] + [fresh.step(np.full(fresh.action_space.shape, 0.1))[0] for _ in range(5)]
        np.testing.assert_array_equal(np.array(rollout), first[name])


def test_start_is_clear_with_cached_box_arc_lengths_equals_projecting_every_time():
    from envs.obstacles import start_is_clear

    env = PathPlanningEnv({"obstacles": {"layout": "4obs"}})
    ref, boxes = env.ref, env._layouts["4obs"]
    rng = np.random.default_rng(1)
    answers = []
    for start in rng.uniform(0.0, ref.length, 300):
        direct = not any(-1.0 <= ref.advance(start, ref.project(c)[0]) <= 2.0 for c in boxes)
        assert start_is_clear(ref, start, boxes, 2.0) == direct
        answers.append(direct)
    assert 0 < sum(answers) < len(answers)  # both outcomes were checked
    moved = boxes + 0.5  # another layout on the same path is projected anew
    assert [start_is_clear(ref, s, moved, 2.0) for s in (0.0, 5.0, 10.0)] == [
        not any(-1.0 <= ref.advance(s, ref.project(c)[0]) <= 2.0 for c in moved) for s in (0.0, 5.0, 10.0)]


def test_move_car_is_set_car_pose_then_car_touches():
    rng = np.random.default_rng(2)
    a, b = World(_room_with_pillars()), World(_room_with_pillars())
    boxes = rng.uniform(-4, 4, size=(6, 2))
    a.set_obstacles(boxes)
    b.set_obstacles(boxes)
    touches = 0
    for _ in range(500):
        x, y, th = *rng.uniform(-5.2, 5.2, size=2), rng.uniform(-math.pi, math.pi)
        b.set_car_pose(x, y, th)
        expected = bool(b.space.shape_query(b.car_shape))  # pymunk's public query
        assert a.move_car(x, y, th) == expected == b.car_touches()
        assert a._pose == b._pose and a.car_body.position == b.car_body.position
        touches += expected
    assert 50 < touches < 450


def test_spatial_hash_gives_the_bounding_box_trees_hits():
    w = World(_room_with_pillars(), lidar_beams=108)
    w.set_obstacles(np.array([[1.0, -1.0], [-3.0, 2.0]]))
    tree = pymunk.Space()  # chipmunk's default index, the same shapes
    for shape in w.space.shapes:
        if shape.body is w.space.static_body:
            tree.add(pymunk.Segment(tree.static_body, shape.a, shape.b, 0.0) if isinstance(shape, pymunk.Segment)
                     else pymunk.Poly(tree.static_body, shape.get_vertices()))
    car = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
    car_shape = pymunk.Poly(car, w.car_shape.get_vertices())
    car_shape.filter = CAR_FILTER  # the beams do not see it (LIDAR_FILTER)
    tree.add(car, car_shape)
    rng = np.random.default_rng(5)
    touches = 0
    for k in range(100):  # every other pose near a box or a room corner (the car touches something)
        centre = np.array([[1.0, -1.0], [-3.0, 2.0], [4.8, 4.8], [0.0, 2.5]])[k % 4] if k % 2 else np.zeros(2)
        spread = 0.5 if k % 2 else 4.5
        x, y, th = *(centre + rng.uniform(-spread, spread, size=2)), rng.uniform(-math.pi, math.pi)
        car.position, car.angle = (x, y), th
        expected = bool(tree.shape_query(car_shape))  # the car's outline against the same walls and boxes
        assert w.move_car(x, y, th) == expected
        touches += expected
        r = w.lidar.max_range
        ref = []
        for a in w.lidar.angles:
            hit = tree.segment_query_first((x, y), (x + r * math.cos(th + a), y + r * math.sin(th + a)), 0.0,
                                           LIDAR_FILTER)
            ref.append(r if hit is None else hit.alpha * r)
        np.testing.assert_array_equal(w.lidar.scan(x, y, th), np.array(ref))
    assert 20 < touches < 80
