"""Observation component `moving_objects` (pwl/core/perception.py ObjectFeatures): the scan's obstacle clusters,
tracked. Checked on synthetic scans of round objects moving at known velocities (ray-cast in closed form) past a
car driving a straight path; in the env: one value per planning step, afresh after a reset, equal on the car
side (pwl/ros/pipeline.py) and in the failure analysis' rebuilt observations."""
from __future__ import annotations

import math

import numpy as np
import pytest

from envs.config import EnvConfig
from envs.path_env import PathPlanningEnv
from pwl.core.perception import FEATURES, ObjectFeatures

BEAMS, FOV, RANGE, HZ = 1080, math.radians(270.0), 30.0, 10.0  # fine beams: centroids that move smoothly


def scan_of_discs(centres, radius: float) -> np.ndarray:
    """Ranges of a lidar at the origin (beam i at -fov/2 + i fov/(n-1)) that sees discs (k, 2) and nothing else."""
    ang = np.linspace(-FOV / 2, FOV / 2, BEAMS)
    u = np.column_stack([np.cos(ang), np.sin(ang)])
    r = np.full(BEAMS, RANGE)
    for c in np.asarray(centres, float):
        b = u @ c  # |t u - c|^2 = r^2 -> t = b - sqrt(b^2 - |c|^2 + r^2)
        disc = b * b - c @ c + radius * radius
        t = b - np.sqrt(np.maximum(disc, 0.0))
        r = np.where((disc > 0) & (t > 0) & (t < r), t, r)
    return r


def straight_path(n: int = 10, length: float = 4.0) -> np.ndarray:
    return np.column_stack([np.linspace(0.0, length, n), np.zeros(n)])


def test_a_moving_object_gets_its_velocity_and_a_box_stays_static():
    v_ego, dt = 2.0, 1.0 / HZ
    feats = ObjectFeatures(BEAMS, FOV, RANGE, 0.0, HZ, slots=3)
    mover0, mover_v = np.array([6.0, 0.6]), np.array([1.0, -0.3])  # ground velocity: 1 m/s along, 0.3 right
    box0 = np.array([4.0, -1.0])
    for k in range(12):
        # the car drove v_ego k dt along x: in its frame everything moved back by that
        ego = np.array([v_ego * k * dt, 0.0])
        f = feats(scan_of_discs([mover0 + mover_v * k * dt - ego, box0 - ego], 0.2), straight_path(), v_ego)
    rows = f.reshape(3, len(FEATURES))
    assert rows[2].tolist() == [0.0] * len(FEATURES)  # two objects seen: the third slot empty
    d = np.hypot(rows[:2, 1], rows[:2, 2])
    assert d[0] <= d[1]  # nearest first
    box, mover = (rows[0], rows[1]) if abs(rows[0, 3]) < abs(rows[1, 3]) else (rows[1], rows[0])
    k = 11
    true_mover = mover0 + mover_v * k * dt - [v_ego * k * dt, 0.0]
    # the centroid is on the faces the lidar sees: within the radius of the centre
    assert math.hypot(mover[1] - true_mover[0], mover[2] - true_mover[1]) < 0.2
    assert mover[3] == pytest.approx(1.0, abs=0.05) and mover[4] == pytest.approx(-0.3, abs=0.05)
    assert mover[0] == 1.0 and mover[5] == 1.0
    # its visible faces turn as the car passes: the centroid drifts, below the tracker's thresholds
    assert abs(box[3]) < 0.4 and abs(box[4]) < 0.15 and box[5] == 0.0
    feats.reset()
    f = feats(scan_of_discs([box0], 0.2), straight_path(), v_ego)
    assert f[3] == 0.0 and f[5] == 0.0  # a new track: no velocity yet


def test_walls_are_not_objects():
    feats = ObjectFeatures(BEAMS, FOV, RANGE, 0.0, HZ, slots=2)
    ang = np.linspace(-FOV / 2, FOV / 2, BEAMS)
    # a corridor: walls at y = +-1 (each beam hits the nearer wall it points at), nothing else
    with np.errstate(divide="ignore"):
        r = np.where(np.abs(np.sin(ang)) > 1e-6, 1.0 / np.abs(np.sin(ang)), RANGE)
    assert not feats(np.minimum(r, RANGE), straight_path(), 2.0).any()


BOXES = {"track": {"map": "assets/tracks/skir/skir_map.yaml", "raceline": "assets/tracks/skir/skir_raceline.csv"},
         "obstacles": {"layout": "random", "count": 2, "motion": {"kind": "across", "speed": [0.4, 0.4]}}}


def env_with(**env):
    return PathPlanningEnv({**BOXES, "env": {"predict_time": 2.0, "observation": ["lidar", "horizon_path",
                                                                                   "moving_objects"], **env}})


def test_one_value_per_step_and_afresh_after_a_reset():
    env = env_with(moving_objects=2)
    assert env.observation_space.shape == (env.cfg.env.lidar_beams + 20 + 12,)
    comp = env.observe.components[-1]
    obs, _ = env.reset(seed=3)
    seen, first = [], obs[-12:].copy()
    for _ in range(25):
        obs, *_ = env.step(np.zeros(10))
        seen.append(obs[-12:].copy())
    assert any(s[0] == 1.0 for s in seen)  # a box is seen
    np.testing.assert_array_equal(comp.value().astype(np.float32), seen[-1])  # a second call in the same step: the same
    obs, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs[-12:], first)  # the same episode's first value: the tracks started afresh


def test_slots_without_the_component_are_refused():
    with pytest.raises(ValueError, match="moving_objects 2 is only read by the observation component"):
        EnvConfig(moving_objects=2)


def test_the_car_side_pipeline_and_the_failure_analysis_compute_the_same(tmp_path):
    pytest.importorskip("onnx")
    from pwl.app.results.failures import obs_spec_of, record_observation
    from pwl.ros.policy import observation_layout
    from tests.helpers import car_side_planner

    env = env_with()
    layout = observation_layout(env.obs_spec)
    assert [(c["name"], c["size"]) for c in layout][-1] == ("moving_objects", 18)
    planner = car_side_planner(tmp_path, env)
    spec = obs_spec_of({"env": env.cfg.env.model_dump(mode="json", exclude_unset=True)})
    obs, _ = env.reset(seed=5)
    frames, observations = [], []
    for t in range(100):
        m = env.model
        car = planner.observe(env.scan().astype(np.float32), (m.x, m.y, m.v, m.theta))
        np.testing.assert_array_equal(car[-18:], obs[-18:])  # from the same float32 inputs: the same bits
        frames.append({"lidar": env.scan().copy(), "horizon_path": env.horizon_path.copy(),
                       "x": m.x, "y": m.y, "theta": m.theta, "v": m.v, "offsets": np.zeros(10)})
        observations.append(obs)
        obs, *_ = env.step(np.zeros(10))
    assert any(o[-18] == 1.0 for o in observations)
    for k in (0, 10, 60, 99):
        np.testing.assert_allclose(record_observation(frames, k, spec)[-18:], observations[k][-18:], atol=1e-5)


@pytest.mark.parametrize("recipe, base", [("moving_boxes_objects", "moving_boxes"),
                                          ("overtake_objects", "overtake_classify")])
def test_the_objects_recipes_are_their_base_with_the_component(recipe, base):
    """overtake_objects = overtake_classify + moving_objects; moving_boxes_objects = moving_boxes + moving_objects
    + the candidates heads, without its ppo stage (the bc agent)."""
    from pathlib import Path

    from pwl.app.pipeline.config import load_experiment

    root = Path(__file__).resolve().parent.parent / "assets" / "experiments"
    new, old = (load_experiment(root / f"{n}.yaml").model_dump() for n in (recipe, base))
    assert new["env"]["observation"] == old["env"]["observation"] + ["moving_objects"]
    if base == "moving_boxes":
        assert new["stages"] == ["collect", "bc", "dagger", "eval"] and old["stages"][3] == "ppo"
        assert new["agent"]["name"] == "bc" and new["train"]["dagger"]["head"]["kind"] == "candidates"
        for d in (new, old):
            for key in ("stages", "agent"):
                d.pop(key)
            for stage in ("bc", "dagger"):
                d["train"][stage].pop("head", None)
            d["train"].pop("ppo", None)
    for d in (new, old):
        for key in ("name", "output"):
            d.pop(key)
        d["env"].pop("observation")
    assert new == old


def test_the_compiled_centroids_are_the_numpy_rule():
    """pwl/core/perception_kernel.py against `obstacle_beams` (the lattice planner's code) on random scans with
    discs, drop-outs and runs of equal ranges, and on the env's scans among boxes."""
    from pwl.core.perception_kernel import obstacle_centroids

    feats = ObjectFeatures(108, FOV, RANGE, 0.1, HZ, slots=3)
    rng = np.random.default_rng(0)
    scans = []
    for _ in range(300):
        r = np.repeat(rng.uniform(0.5, 8.0, 12), 9)[:108] + rng.normal(0, 0.02, 108)
        r[rng.random(108) < 0.1] = RANGE  # no return
        scans.append(np.clip(r, 0.05, RANGE))
    env = env_with()
    env.reset(seed=1)
    for _ in range(60):
        scans.append(env.policy_scan().astype(np.float32).astype(float))
        if any(env.step(np.zeros(10))[2:4]):
            env.reset()
    found = 0
    for r in scans:
        a = obstacle_centroids(r, feats._cos, feats._sin, 0.1, RANGE, feats._dtheta, feats.gap_m, feats.jump_m,
                               feats.extent_m)
        b = feats.centroids_numpy(r)
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
        found += len(a)
    assert found > 100


def test_the_car_plans_a_policy_that_sees_time_once_per_planning_period(tmp_path):
    """A 40 Hz lidar and a 10 Hz policy with moving_objects: every 4th scan is planned (the tracker's scans are
    a planning period apart, as in the env); a policy without time-dependent components plans every scan."""
    pytest.importorskip("onnx")
    from pwl.ros.pipeline import Pipeline, Scan
    from tests.helpers import car_side_planner

    class Sink:  # the tracker: takes the paths
        def set_path(self, path):
            pass

    for observation, planned in ((["lidar", "horizon_path", "moving_objects"], 10), (["lidar", "horizon_path"], 40)):
        env = PathPlanningEnv({**BOXES, "env": {"predict_time": 2.0, "observation": observation}})
        env.reset(seed=1)
        planner = car_side_planner(tmp_path / str(planned), env)
        planner.plan = lambda *args: np.zeros((10, 4))  # the plan itself is not under test
        pipe = Pipeline(planner, Sink())
        m = env.model
        pipe.on_odom((m.x, m.y, m.v, m.theta))
        scan = Scan(env.scan().astype(np.float32), -FOV / 2, FOV / 107)
        done = [k for k in range(40) if pipe.on_scan(int(k * 25e6), scan)]  # 1 s of a 40 Hz lidar
        assert len(done) == planned
        if planned == 10:
            assert done == list(range(0, 40, 4))


def test_the_compiled_frenet_is_the_numpy_one():
    from pwl.core.perception import frenet
    from pwl.core.perception_kernel import frenet_points

    rng = np.random.default_rng(3)
    for _ in range(50):
        th = np.cumsum(rng.normal(0, 0.2, 10))
        path = np.column_stack([np.cumsum(0.4 * np.cos(th)), np.cumsum(0.4 * np.sin(th))]) - [0.3, 0.0]
        pts = rng.uniform(-3, 6, (7, 2))
        s, l = frenet_points(pts, path)
        s_ref, l_ref, _ = frenet(pts, path)
        np.testing.assert_allclose(s, s_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(l, l_ref, rtol=0, atol=1e-12)
