"""Random obstacle layouts: passable (checked independently with pymunk shape queries), counts drawn per episode."""
from __future__ import annotations

import numpy as np
import pymunk
import pytest

from envs.config import ObstaclesConfig
from envs.obstacles import passable, wall_segments
from envs.path_env import PathPlanningEnv
from envs.world import WORLD_FILTER
from pwl.core.track import TrackError

SIZE = 0.35


def lane_is_free(env: PathPlanningEnv, centre: np.ndarray, side: float, width: float, length: float) -> bool:
    """pymunk: a lane `width` wide beside the box (along the raceline normal at its projection) and
    (box extent + length) long overlaps no wall and no other box, and no wall lies between it and the
    raceline at the box. Shrunk by 2 mm against ties."""
    s, _, _ = env.ref.project(centre)
    th = env.ref.sample(np.array([s]))[0, 3]
    t, n = np.array([np.cos(th), np.sin(th)]), np.array([-np.sin(th), np.cos(th)])
    h = SIZE / 2
    ext_n, ext_t = h * (abs(n[0]) + abs(n[1])), h * (abs(t[0]) + abs(t[1]))
    u = ext_t + length / 2 - 0.002
    v0, v1 = side * (ext_n + 0.002), side * (ext_n + width - 0.002)
    corners = [tuple(centre + a * t + b * n) for a, b in ((-u, v0), (u, v0), (u, v1), (-u, v1))]
    probe = pymunk.Poly(env.world.space.static_body, corners)
    probe.filter = pymunk.ShapeFilter(mask=WORLD_FILTER.categories)
    if env.world.space.shape_query(probe):
        return False
    # and reachable: no wall segment between the raceline at the box and the lane's centre
    on_line = tuple(env.ref.sample(np.array([s]))[0, :2])
    mid = tuple(centre + 0.5 * (v0 + v1) * n)
    hits = env.world.space.segment_query(on_line, mid, 0.0, pymunk.ShapeFilter(mask=WORLD_FILTER.categories))
    return not any(isinstance(h.shape, pymunk.Segment) for h in hits)


def test_random_layouts_leave_a_lane_beside_every_box():
    env = PathPlanningEnv({"obstacles": {"layout": "random", "count": 4, "lateral_jitter_m": 0.8}})
    width = env.vehicle.width + 2 * env.cfg.obstacles.passage_margin_m
    checked = 0
    for seed in range(60):
        _, info = env.reset(seed=10_000 + seed)
        for c in info["obstacles"]:
            assert lane_is_free(env, c, 1.0, width, env.vehicle.length) or \
                lane_is_free(env, c, -1.0, width, env.vehicle.length), (seed, c)
            checked += 1
    assert checked == 240


def test_the_check_has_teeth():
    """Without the check, boxes up to 0.8 m off the raceline sometimes leave no 1.2 m lane (skir is wide):
    the analytic check finds those, and whatever it accepts is free by pymunk's geometry."""
    from envs.obstacles import _draw_layout

    env = PathPlanningEnv()
    segs = wall_segments(env.track.walls)
    rng = np.random.default_rng(0)
    blocked = agree = 0
    for _ in range(60):
        c = _draw_layout(env.ref, 4, rng, float(rng.uniform(0, env.ref.length)), 3.0, 2.0, 0.8)
        ok = passable(env.ref, segs, c, (SIZE, SIZE), 1.2, 0.58)
        env.world.set_obstacles(c, (SIZE, SIZE))
        for i in range(len(c)):  # the analytic check agrees with pymunk's
            free = lane_is_free(env, c[i], 1.0, 1.2, 0.58) or lane_is_free(env, c[i], -1.0, 1.2, 0.58)
            assert free or not ok[i]  # what the generator accepts is free by pymunk's geometry
            agree += int(free == ok[i])
        blocked += int((~ok).sum())
    assert blocked > 0
    assert agree >= 0.98 * 240


def test_two_boxes_side_by_side_with_a_narrow_gap_are_passed_as_one():
    env = PathPlanningEnv()
    segs = wall_segments(env.track.walls)
    p = env.ref.sample(np.array([5.0]))[0]
    n = np.array([-np.sin(p[3]), np.cos(p[3])])
    narrow = np.array([p[:2] + 0.3 * n, p[:2] - 0.3 * n])  # 0.25 m between them: no lane in between
    ok = passable(env.ref, segs, narrow, (SIZE, SIZE), 0.51, 0.58)
    env.world.set_obstacles(narrow, (SIZE, SIZE))
    assert not lane_is_free(env, narrow[0], -1.0, 0.51, 0.58) and not lane_is_free(env, narrow[1], 1.0, 0.51, 0.58)
    expect = [lane_is_free(env, narrow[0], 1.0, 0.51, 0.58), lane_is_free(env, narrow[1], -1.0, 0.51, 0.58)]
    assert list(ok) == expect


def test_a_lane_behind_a_wall_is_not_a_way_past():
    """A straight corridor 2 m wide between two walls, a second corridor beyond the upper one: a box
    wider than the corridor has its lanes outside it, clear of walls, but behind them."""
    from envs.obstacles import _beyond_a_wall

    segs = np.array([[[-50.0, -1.0], [50.0, -1.0]], [[-50.0, 1.0], [50.0, 1.0]], [[-50.0, 3.1], [50.0, 3.1]]])
    on_line = np.array([0.0, 0.0])
    assert not _beyond_a_wall(segs, on_line, np.array([0.0, 0.6]))  # beside a small box, in the corridor
    assert _beyond_a_wall(segs, on_line, np.array([0.0, 2.0]))  # in the next corridor, behind a wall
    assert _beyond_a_wall(segs, on_line, np.array([0.0, -5.5]))  # outside, beside a 10 m box
    assert not _beyond_a_wall(segs, on_line, on_line)


def test_a_random_box_wider_than_the_track_is_refused():
    env = PathPlanningEnv({"obstacles": {"layout": "random", "count": 1, "size": 10.0}})
    with pytest.raises(TrackError, match="no passable layout"):  # its lanes were outside the walls
        env.reset(seed=0)


def test_impossible_layouts_are_a_clear_error():
    env = PathPlanningEnv({"obstacles": {"layout": "random", "count": 3, "passage_margin_m": 3.0}})
    with pytest.raises(TrackError, match="no passable layout"):
        env.reset(seed=0)


@pytest.mark.parametrize("count, expect", [([2, 4], {2, 3, 4}), ({"min": 1, "max": 2}, {1, 2}),
                                           ({"choices": [2, 4]}, {2, 4}), ([1, 3, 5], {1, 3, 5})])
def test_count_is_drawn_per_episode(count, expect):
    env = PathPlanningEnv({"obstacles": {"layout": "random", "count": count}})
    seen = {len(env.reset(seed=k)[1]["obstacles"]) for k in range(40)}
    assert seen == expect


def test_a_fixed_count_draws_the_same_layouts_as_before():
    """An int count draws no extra random number: layouts depend on the seed as they did."""
    a = PathPlanningEnv({"obstacles": {"layout": "random", "count": 3}})
    b = PathPlanningEnv({"obstacles": {"layout": "random", "count": {"choices": [3]}}})
    for k in range(3):
        np.testing.assert_array_equal(a.reset(seed=k)[1]["obstacles"], b.reset(seed=k)[1]["obstacles"])


def test_count_length_scales_the_count_with_the_track_length():
    """count_length_m: count 2 per 10 m on skir (raceline length L) -> round(2 L / 10) boxes; per 1,000 m
    -> the floor of one box."""
    env = PathPlanningEnv({"obstacles": {"layout": "random", "count": 2, "count_length_m": 10.0}})
    want = round(2 * env.ref.length / 10.0)
    assert {len(env.reset(seed=k)[1]["obstacles"]) for k in range(5)} == {want}
    sparse = PathPlanningEnv({"obstacles": {"layout": "random", "count": 2, "count_length_m": 1000.0}})
    assert len(sparse.reset(seed=0)[1]["obstacles"]) == 1


@pytest.mark.parametrize("count", [[4, 2], 0, [-1, 2]])
def test_bad_counts_are_rejected(count):
    with pytest.raises(ValueError):
        ObstaclesConfig(layout="random", count=count)


# --------------------------------------------------------------------------- boxes behind wall tips (occluded_share)


def hidden_by_pymunk(env: PathPlanningEnv, centre: np.ndarray, view_m: float) -> bool:
    """Independent line of sight: pymunk's segment query from the raceline point `view_m` (arc length)
    before the box to the box's centre meets a wall segment of the world."""
    s, _, _ = env.ref.project(centre)
    eye = tuple(env.ref.sample(np.array([s - view_m]))[0, :2])
    hits = env.world.space.segment_query(eye, tuple(centre), 0.0, pymunk.ShapeFilter(mask=WORLD_FILTER.categories))
    return any(isinstance(h.shape, pymunk.Segment) for h in hits)


def layouts(env: PathPlanningEnv, seeds) -> list[np.ndarray]:
    return [env.reset(seed=s)[1]["obstacles"] for s in seeds]


def test_occluded_layouts_have_a_box_the_wall_hides():
    cfg = {"obstacles": {"layout": "random", "count": [2, 4], "occluded_share": 1.0}}
    env = PathPlanningEnv(cfg)
    width = env.vehicle.width + 2 * env.cfg.obstacles.passage_margin_m
    for seed in range(500, 540):
        centres = env.reset(seed=seed)[1]["obstacles"]  # the world holds this layout's boxes
        assert hidden_by_pymunk(env, centres[0], 3.0), centres[0]  # the first box: behind the wall
        assert 2 <= len(centres) <= 4
        for c in centres:  # and still passable (pymunk lanes, as above)
            assert lane_is_free(env, c, 1.0, width, env.vehicle.length) or \
                lane_is_free(env, c, -1.0, width, env.vehicle.length)
        s = np.sort([env.ref.project(c)[0] for c in centres])
        gaps = np.diff(np.r_[s, s[0] + env.ref.length])
        assert gaps.min() >= env.cfg.obstacles.min_spacing_m - 0.05
    # plain layouts rarely have one: the share is what puts it there
    plain = PathPlanningEnv({"obstacles": {"layout": "random", "count": [2, 4]}})
    hidden = [any(hidden_by_pymunk(plain, c, 3.0) for c in cs) for cs in layouts(plain, range(500, 600))]
    assert np.mean(hidden) < 0.3
    half = PathPlanningEnv({"obstacles": {"layout": "random", "count": [2, 4], "occluded_share": 0.5}})
    hidden = [any(hidden_by_pymunk(half, c, 3.0) for c in cs) for cs in layouts(half, range(500, 700))]
    assert 0.45 < np.mean(hidden) < 0.8


def test_share_zero_draws_the_layouts_of_before():
    a = PathPlanningEnv({"obstacles": {"layout": "random", "count": 3}})
    b = PathPlanningEnv({"obstacles": {"layout": "random", "count": 3, "occluded_share": 0.0}})
    for s in range(5):
        np.testing.assert_array_equal(a.reset(seed=s)[1]["obstacles"], b.reset(seed=s)[1]["obstacles"])


def test_hidden_arc_lengths_on_a_ring_closed_form(tmp_path):
    """Ring of raceline radius 4 m, inner wall at 3 m: the chord over an arc of angle phi passes the centre at
    4 cos(phi / 2), inside the inner wall for phi > 2 acos(3 / 4) = 1.445 rad, i.e. a view of 5.78 m of arc:
    every raceline point is hidden from 6.3 m before it, none from 5.3 m (the map's pixels: +- 0.05 m)."""
    from envs.obstacles import hidden_arc_lengths
    from helpers import write_circle_track

    yaml_path, csv = write_circle_track(tmp_path)
    env = PathPlanningEnv({"track": {"map": str(yaml_path), "raceline": str(csv)}})
    grid = np.arange(0.0, env.ref.length, 0.05)
    assert len(hidden_arc_lengths(env.ref, env.track.walls, 5.3)) == 0
    assert len(hidden_arc_lengths(env.ref, env.track.walls, 6.3)) == len(grid)


def test_occluded_share_needs_random_layouts():
    with pytest.raises(ValueError, match="occluded_share 0.3 is only read by layout 'random'"):
        ObstaclesConfig(layout="2obs", occluded_share=0.3)


def test_a_training_stage_share_draws_hidden_boxes_and_leaves_eval_alone(tmp_path):
    """train.collect.occluded_share: the collect stage's env draws boxes behind the wall; the eval stage of the
    same run evaluates the plain layouts (the same episodes.csv as without the option)."""
    import csv

    from pwl.app.pipeline.config import load_experiment
    from pwl.app.pipeline.run import main

    base = ["stages=[collect,eval]", "train.collect.steps=20", "train.collect.progress_bar=false",
            "eval.episodes=3", "eval.video=false", "eval.progress_bar=false", "agent.name=lattice"]
    exp = load_experiment("assets/experiments/nudge_random.yaml", base + [f"output={tmp_path / 'x'}"])
    env = PathPlanningEnv(exp.with_occluded_share(1.0).env_config())
    for seed in range(3):
        assert hidden_by_pymunk(env, env.reset(seed=seed)[1]["obstacles"][0], env.cfg.obstacles.occluded_view_m)
    assert exp.with_occluded_share(0.0) is exp and exp.obstacles.occluded_share == 0.0
    rows = []
    for name, extra in (("plain", []), ("hidden", ["train.collect.occluded_share=1.0"])):
        args = ["assets/experiments/nudge_random.yaml"] + [a for o in base + extra + [f"output={tmp_path / name}"]
                                                         for a in ("--set", o)]
        assert main(args) == 0
        with open(tmp_path / name / "episodes.csv") as f:
            rows.append([{k: v for k, v in r.items() if "time" not in k} for r in csv.DictReader(f)])
    assert rows[0] == rows[1] and len(rows[0]) == 3
