"""`python -m pwl.failures`: the collision is found, what was hit (box or wall) and on which side of the car,
and the teacher's offsets are the lattice's on the observations the env gave the student.

Synthetic runs on a ring track (tests/helpers.py): the zero agent drives into a box placed on the raceline;
a constant-offset agent steers into the inner wall, once beside a box and once far from every box. The
hit object and side are checked with pymunk (independent of the command's own geometry); the teacher's
offsets against a lattice planner fed the env's own observations while the recorded actions are replayed.
"""
from __future__ import annotations

import csv
import logging
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from helpers import write_circle_track
from pwl.app.results.crashes import Stations, box_pass, classify, contact, divergence
from pwl.app.results.failures import main, obs_spec_of, record_observation
from pwl.core.interfaces import Agent, StrictModel, VehicleParams
from pwl.core.planning import ReferencePath
from pwl.core.registry import register
from pwl.core.track import Track

ROOT = Path(__file__).resolve().parent.parent
CAR = VehicleParams()
FRONT, REAR, HALF = CAR.length - CAR.rear_overhang, CAR.rear_overhang, CAR.width / 2


class ConstParams(StrictModel):
    offset: float = 0.9


@register("agent", "test_failures_const")
class ConstAgent(Agent):
    """The same offset at every horizon point (steers the car towards one wall)."""

    Params = ConstParams

    def act(self, obs, deterministic=True):
        return np.full(self.action_dim, self.params.offset)


def _experiment(folder: Path, name: str, box_s: float, agent: dict, save_steps: bool = True, env: dict | None = None
                ) -> Path:
    m, rl = folder / "ring.yaml", folder / "ring_raceline.csv"
    ref = ReferencePath(Track.load(map=str(m), raceline=str(rl)).waypoints)
    box = ref.sample(np.array([box_s]))[0, :2]
    layout = {"size": [0.35, 0.35], "layouts": {"one": [box.tolist()]}}
    (folder / f"{name}_boxes.yaml").write_text(yaml.safe_dump(layout))
    exp = {"name": name, "output": str(folder / name), "track": {"map": str(m), "raceline": str(rl)},
           "obstacles": {"layout": "one", "file": str(folder / f"{name}_boxes.yaml"), "start_clearance_m": 0.5},
           "env": {"predict_time": 2.0, "random_start": False,
                   "observation": ["lidar", "horizon_path", "prev_offsets"], **(env or {})},
           "agent": agent, "eval": {"episodes": 1, "video": False, "save_steps": save_steps, "progress_bar": False}}
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(exp))
    return path


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """{name: (experiment yaml, run folder)}: box (zero agent into a box on the raceline), far_side (steering
    into the inner wall beside a box), wall (the same, the box 20 m on), nosteps (no eval.save_steps)."""
    from pwl.app.pipeline.run import main as run_main

    folder = tmp_path_factory.mktemp("failures")
    write_circle_track(folder)
    specs = {"box": (3.0, {"name": "zero"}, True), "far_side": (2.0, {"name": "test_failures_const"}, True),
             "wall": (20.0, {"name": "test_failures_const"}, True), "nosteps": (3.0, {"name": "zero"}, False),
             "lattice": (3.0, {"name": "lattice", "motion": True, "wall_margin_m": 0.12}, True)}
    logger = logging.getLogger("pwl")
    saved = logger.handlers[:]
    out = {}
    try:
        for name, (box_s, agent, steps) in specs.items():
            env = LATTICE_ENV if name == "lattice" else None
            path = _experiment(folder, name, box_s, agent, steps, env)
            logger.handlers.clear()
            assert run_main([str(path)]) == 0
            out[name] = (path, folder / name)
    finally:
        logger.handlers[:] = saved
    return out


# the overtaking recipes' inputs: the car's speed, a speed entry in the action, and lidar holes filled
LATTICE_ENV = {"observation": ["lidar", "horizon_path", "ego_speed"], "action": "offsets_speed",
               "lidar_filter": "fill_dropouts", "lidar_noise": {"dropout": 0.05}}


def test_the_teacher_of_a_lattice_run_is_the_run_itself(runs):
    """A run that evaluated the lattice with its own params, the car's speed in the observation, a speed entry
    in the action and filled lidar holes: every observation rebuilt from the record is the env's, and the
    analysis' teacher (the run's planner, its params) plans what the run drove at every step."""
    from envs.path_env import PathPlanningEnv
    from pwl.app.pipeline.config import load_experiment
    from pwl.app.results.failures import make_teacher, student_offsets, teacher_plans
    from pwl.app.results.steps import load_steps, read_run_config

    path, run = runs["lattice"]
    rec = load_steps(run / "steps" / "000.npz")
    env = PathPlanningEnv(load_experiment(path).for_eval().env_config())
    cfg = read_run_config(run)
    spec = obs_spec_of(cfg)
    assert spec == env.obs_spec and spec["action"] == "offsets_speed" and spec["lidar_filter"] == "fill_dropouts"
    driver = make_teacher("lattice", cfg, spec)  # the run's planner again (the records keep no speed entry)
    obs, _ = env.reset(seed=rec.meta["seed"])
    for k, frame in enumerate(rec.frames):
        assert np.array_equal(record_observation(rec.frames, k, spec), obs), k
        action = driver.act(obs)
        assert np.array_equal(np.clip(action[:-1], -spec["max_offset"], spec["max_offset"]), frame["offsets"]), k
        obs, _, terminated, truncated, _ = env.step(action)
    assert terminated or truncated
    plans, _ = teacher_plans(rec.frames, make_teacher("lattice", cfg, spec), spec)
    assert len(plans) > 50 and np.array_equal(plans, student_offsets(rec))


def _analyse(run: Path, *args: str) -> list[dict[str, str]]:
    assert main([str(run), *args]) == 0
    with open(run / "failures" / "failures.csv", newline="") as f:
        return list(csv.DictReader(f))


def _world(track, boxes=None, walls=True):
    from envs.world import World

    world = World(track.walls if walls else [], CAR)
    if boxes is not None:
        world.set_obstacles(boxes, (0.35, 0.35))
    return world


def _touches(world, pose) -> bool:
    world.set_car_pose(*pose)
    return world.car_touches()


def _moved(pose, forward: float, left: float):
    x, y, th = pose
    return (x + forward * math.cos(th) - left * math.sin(th), y + forward * math.sin(th) + left * math.cos(th), th)


AWAY = {"front": (-0.03, 0.0), "rear": (0.03, 0.0), "left": (0.0, -0.03), "right": (0.0, 0.03)}


def _crash_pose(run: Path):
    from pwl.app.results.steps import load_steps

    rec = load_steps(run / "steps" / "000.npz")
    sub = rec.frames[-1]["substeps"][-1]
    return rec, (float(sub[0]), float(sub[1]), float(sub[2]))


def _check_side(world, pose, side: str) -> None:
    """Touching at the crash pose; 3 cm away from the named side of the car, clear (pymunk)."""
    assert _touches(world, pose)
    assert not _touches(world, _moved(pose, *AWAY[side])), side


def test_zero_agent_into_a_box_is_a_box_hit_in_front_and_a_late_reaction(runs):
    _, run = runs["box"]
    (row,) = _analyse(run)
    rec, pose = _crash_pose(run)
    track = Track.load(map=str(run.parent / "ring.yaml"), raceline=str(run.parent / "ring_raceline.csv"))
    assert row["hit"] == "box" and row["box"] == "0" and row["side"] == "front"
    assert int(row["crash_step"]) == len(rec) - 1 and rec.frames[-1]["collided"]
    assert (float(row["x_m"]), float(row["y_m"])) == pytest.approx(pose[:2], abs=1e-5)
    # the car's front touches the box, not the wall (pymunk, each object alone)
    _check_side(_world(track, rec.obstacles, walls=False), pose, "front")
    assert not _touches(_world(track), pose)
    # the box sits at s = 3 m on the raceline: the rear axle stops a car front and half the (axis-aligned)
    # box's extent along the raceline before it
    th = float(ReferencePath(track.waypoints).sample(np.array([3.0]))[0, 3])
    assert float(row["s_m"]) == pytest.approx(3.0 - 0.175 * (abs(math.cos(th)) + abs(math.sin(th))) - FRONT, abs=0.02)
    assert float(row["box_s_m"]) == pytest.approx(3.0, abs=1e-6) and abs(float(row["box_lateral_m"])) < 1e-6
    # the zero agent never moves: it chose no side; the lattice passes it, so the student reacted too late
    assert row["student_side"] == "" and row["teacher_side"] in ("left", "right")
    assert row["kind"] == "late_reaction" and row["student_clears_step"] == ""
    assert float(row["teacher_margin_m"]) > 0 > float(row["student_margin_m"])
    out = run / "failures"
    assert (out / "ep000_strip.png").stat().st_size > 1000
    assert "late_reaction | 1 |" in (out / "failures.md").read_text()


@pytest.mark.parametrize("name, kind", [("far_side", "wall_far_side"), ("wall", "other")])
def test_steering_into_the_wall_is_a_wall_hit_on_the_left(runs, name, kind):
    _, run = runs[name]
    (row,) = _analyse(run)
    rec, pose = _crash_pose(run)
    track = Track.load(map=str(run.parent / "ring.yaml"), raceline=str(run.parent / "ring_raceline.csv"))
    assert row["hit"] == "wall" and row["box"] == "" and row["side"] == "left"  # the ring's inner wall
    _check_side(_world(track), pose, "left")
    assert not _touches(_world(track, rec.obstacles, walls=False), pose)
    assert row["kind"] == kind


@pytest.mark.parametrize("name", ["box", "far_side"])
def test_teacher_offsets_are_the_lattices_on_the_envs_observations(runs, name):
    """Replay the episode (reset with its seed, step the recorded actions): every observation the env gives
    is the one rebuilt from the record, and the lattice fed those in order gives the teacher's offsets."""
    from envs.path_env import PathPlanningEnv
    from pwl.app.pipeline.config import load_experiment
    from pwl.app.results.steps import load_steps, read_run_config
    from pwl.core import registry

    path, run = runs[name]
    _analyse(run)
    rec = load_steps(run / "steps" / "000.npz")
    env = PathPlanningEnv(load_experiment(path).for_eval().env_config())
    assert obs_spec_of(read_run_config(run)) == env.obs_spec
    lattice = registry.make("agent", "lattice", obs_spec=env.obs_spec, action_dim=env.action_space.shape[0])
    obs, _ = env.reset(seed=rec.meta["seed"])
    lattice.reset()
    expected = []
    for k, frame in enumerate(rec.frames):
        rebuilt = record_observation(rec.frames, k, env.obs_spec)
        assert rebuilt.dtype == obs.dtype and np.array_equal(rebuilt, obs), k
        expected.append(np.clip(lattice.act(obs), -env.cfg.env.max_offset, env.cfg.env.max_offset))
        obs, _, terminated, truncated, _ = env.step(frame["offsets"])
    assert terminated and not truncated
    with open(run / "failures" / "ep000_offsets.csv", newline="") as f:
        table = list(csv.DictReader(f))
    h = env.cfg.env.horizon
    teacher = np.array([[float(r[f"teacher_{j}"]) for j in range(h)] for r in table])
    student = np.array([[float(r[f"student_{j}"]) for j in range(h)] for r in table])
    assert np.array_equal(teacher, np.array(expected))
    assert np.array_equal(student, np.array([f["offsets"] for f in rec.frames]))
    diff = np.abs(teacher - student).max(axis=1)
    assert np.array_equal(np.array([float(r["max_abs_diff_m"]) for r in table]), diff)
    (row,) = list(csv.DictReader(open(run / "failures" / "failures.csv", newline="")))
    onset = int(row["diverged_step"])
    assert diff[onset] > 0.1 and (diff[max(onset - 3, 0):onset] <= 0.1).all()
    assert not any((diff[k:k + 3] <= 0.1).all() for k in range(onset, len(diff) - 2))
    # --all: the imitation table over every step of the episode
    assert main([str(run), "--all", "-o", str(run / "all")]) == 0
    text = (run / "all" / "failures.md").read_text()
    assert f"| collided (1) | any | {len(diff)} | {diff.mean():.3f} | {np.percentile(diff, 95):.3f} |" in text


def test_a_run_without_collisions_gives_no_rows(runs, tmp_path):
    import shutil

    from pwl.app.results.steps import StepRecorder, load_steps

    run = tmp_path / "clean"
    shutil.copytree(runs["box"][1], run, ignore=shutil.ignore_patterns("failures"))
    rec = load_steps(run / "steps" / "000.npz")  # the episode cut before its collision: a timeout
    keep = StepRecorder()
    keep.frames = [f for f in rec.frames if not f["collided"]]
    keep.save(run / "steps" / "000.npz", rec.obstacles, rec.obstacle_size, **rec.meta)
    assert _analyse(run) == []
    assert "0 of 1 episodes collided" in (run / "failures" / "failures.md").read_text()


def test_contact_geometry_closed_forms():
    no_walls: list = []
    near = 0.02  # overlap of 2 cm
    hit = contact((0.0, 0.0, 0.0), CAR, np.array([[FRONT + 0.175 - near, 0.0]]), (0.35, 0.35), no_walls)
    assert (hit["hit"], hit["box"], hit["side"]) == ("box", 0, "front")
    assert hit["point"][0] == pytest.approx(FRONT - near / 2, abs=1e-9)
    for sign, side in ((1, "left"), (-1, "right")):
        hit = contact((0.0, 0.0, 0.0), CAR, np.array([[0.1, sign * (HALF + 0.175 - near)]]), (0.35, 0.35), no_walls)
        assert (hit["hit"], hit["side"]) == ("box", side)
    # heading north: a box north of the car is in front; one west of it on its left
    north = (1.0, 2.0, math.pi / 2)
    assert contact(north, CAR, np.array([[1.0, 2.0 + FRONT + 0.17]]), (0.35, 0.35), no_walls)["side"] == "front"
    assert contact(north, CAR, np.array([[1.0 - HALF - 0.17, 2.1]]), (0.35, 0.35), no_walls)["side"] == "left"
    # a wall edge crossing the car's left half, and a box barely touching its front: the deeper is the wall
    wall = [np.array([[-5.0, 0.12], [5.0, 0.12], [5.0, 5.0], [-5.0, 5.0]])]
    hit = contact((0.0, 0.0, 0.0), CAR, np.array([[FRONT + 0.175 - 0.005, -0.1]]), (0.35, 0.35), wall)
    assert (hit["hit"], hit["box"], hit["side"], hit["also"]) == ("wall", None, "left", "box")
    # nothing overlapping: the nearest object, its gap
    far_wall = [w + (0.0, 0.2) for w in wall]  # 0.165 m to the car's left
    hit = contact((0.0, 0.0, 0.0), CAR, np.array([[FRONT + 0.175 + 0.05, 0.0]]), (0.35, 0.35), far_wall)
    assert (hit["hit"], hit["side"], hit["depth"]) == ("box", "front", 0.0) and hit["gap"] == pytest.approx(0.05)


def test_contact_with_an_opponent_car_closed_forms():
    """An opponent car (x, y, theta, front, rear, half width) overlapping the car: hit "opponent", the side of
    the car it touches; a rotated opponent whose corner alone pokes into the car's flank; apart: its gap."""
    no_walls: list = []
    none = np.zeros((0, 2))
    # an opponent 2 cm into the car's nose, heading the same way (its rear at FRONT - 0.02)
    ahead = np.array([[FRONT - 0.02 + 0.1, 0.0, 0.0, 0.4, 0.1, 0.15]])
    hit = contact((0.0, 0.0, 0.0), CAR, none, (0.35, 0.35), no_walls, ahead)
    assert (hit["hit"], hit["box"], hit["side"]) == ("opponent", 0, "front")
    assert FRONT - 0.02 - 1e-9 <= hit["point"][0] <= FRONT + 1e-9 and abs(hit["point"][1]) <= 0.15 + 1e-9
    assert classify(hit, {}) == "opponent"
    # beside on the right, overlapping 3 cm, the car's own edges wholly inside it along x
    beside = np.array([[0.0, -(HALF + 0.15 - 0.03), 0.0, 0.5, 0.2, 0.15]])
    hit = contact((0.0, 0.0, 0.0), CAR, none, (0.35, 0.35), no_walls, beside)
    assert (hit["hit"], hit["side"]) == ("opponent", "right")
    # a second opponent far away does not change the pick; its index is the touching one's
    two = np.vstack([[10.0, 10.0, 1.0, 0.4, 0.1, 0.15], beside[0]])
    assert contact((0.0, 0.0, 0.0), CAR, none, (0.35, 0.35), no_walls, two)["box"] == 1
    # 5 cm apart behind the car: nothing overlaps, the gap is the distance of the two rectangles
    behind = np.array([[-REAR - 0.05 - 0.4, 0.0, 0.0, 0.4, 0.1, 0.15]])
    hit = contact((0.0, 0.0, 0.0), CAR, none, (0.35, 0.35), no_walls, behind)
    assert (hit["hit"], hit["side"], hit["depth"]) == ("opponent", "rear", 0.0)
    assert hit["gap"] == pytest.approx(0.05)


class _OneStation:
    """Stations stand-in: every step's plan is read at its first offset, the box always within the horizon."""

    def at(self, k, s, offsets):
        return float(offsets[0])


def _plans(values: dict[int, float], n: int = 10) -> np.ndarray:
    out = np.zeros((n, 1))
    for k, v in values.items():
        out[k:, 0] = v
    return out


@pytest.mark.parametrize("student, side, kind", [
    ({3: -0.5}, "front", "wrong_side"),   # teacher left from step 2, student right
    ({3: -0.5}, "left", "wrong_side"),
    ({5: 0.5}, "front", "late_reaction"),  # the same side, 3 steps later, into the box
    ({}, "front", "late_reaction"),        # never moves
    ({5: 0.5}, "right", "clip_corner"),    # 3 steps later, but out of the way: its flank touched
    ({3: 0.5}, "front", "clip_corner"),    # the same side, 1 step later
    ({2: 0.4}, "front", "clip_corner"),    # in time, less margin than the teacher
])
def test_box_kinds(student, side, kind):
    need = 0.175 + HALF
    passing = box_pass(_OneStation(), 9, 0.0, 0.0, need, _plans(student), _plans({2: 0.5}))
    assert passing["teacher_side"] == 1 and passing["teacher_clears_step"] == 2
    assert passing["teacher_margin_m"] == pytest.approx(0.5 - need)
    assert classify({"hit": "box", "side": side}, passing) == kind


def test_divergence_is_the_run_leading_into_the_crash():
    diff = np.array([0, 0.2, 0.3, 0, 0, 0, 0, 0.2, 0.2, 0, 0.3, 0.5, 0.6, 0.7])
    assert divergence(diff, 13, 0.1) == (7, 1)  # one agreeing step inside: the same divergence
    assert divergence(diff, 5, 0.1) == (None, 1)  # the plans agreed for the last 3 steps
    assert divergence(np.zeros(5), 4, 0.1) == (None, None)


def test_stations_read_plans_at_an_arc_length():
    track_wp = np.column_stack([np.cos(np.linspace(0, 2 * np.pi, 400, endpoint=False)) * 10,
                                np.sin(np.linspace(0, 2 * np.pi, 400, endpoint=False)) * 10,
                                np.full(400, 2.0), np.zeros(400), np.full(400, 0.1)])
    ref = ReferencePath(track_wp)
    hp = ref.horizon(ref.length - 1.0, 4.0, 10, 2.0)  # across the loop's seam
    st = Stations(ref, [{"horizon_path": hp[:, :2]}])
    o = np.linspace(0.0, 0.9, 10)  # 0.1 m per station, stations 4/9 m apart
    assert st.at(0, 1.0, o) == pytest.approx(0.1 * 2.0 / (4.0 / 9), rel=1e-3)  # 2 m ahead, past s = 0
    assert st.at(0, 3.5, o) is None  # beyond the horizon


BAD = [("missing", "not a folder"), ("noconfig", "no config.yaml"), ("nosteps", "eval.save_steps"),
       ("incomplete", "--partial"), ("teacher", "nope"), ("ckpt_teacher", "checkpoint"), ("outfile", "is a file"),
       ("threshold", "--threshold")]


@pytest.mark.parametrize("case, expect", BAD)
def test_bad_inputs_are_one_line_and_write_nothing(runs, tmp_path, capsys, case, expect):
    import shutil

    _, box = runs["box"]
    run, args, out = box, [], None
    if case == "missing":
        run = tmp_path / "nothing"
    elif case == "noconfig":
        run = tmp_path / "bare"
        run.mkdir()
        (run / "steps").mkdir()
    elif case == "nosteps":
        run = runs["nosteps"][1]
    elif case == "incomplete":
        run = tmp_path / "half"
        shutil.copytree(box, run, ignore=shutil.ignore_patterns("failures"))
        (run / "INCOMPLETE").write_text("killed\n")
    elif case == "teacher":
        args = ["--teacher", "nope"]
    elif case == "ckpt_teacher":
        args = ["--teacher", "bc"]
    elif case == "outfile":
        out = tmp_path / "taken"
        out.write_text("mine\n")
        args = ["-o", str(out)]
    elif case == "threshold":
        args = ["--threshold", "nan"]
    if out is None:
        out = tmp_path / "out"
        args += ["-o", str(out)]
    code = main([str(run), *args])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and expect in err, err
    if case == "outfile":
        assert out.read_text() == "mine\n"
    else:
        assert not out.exists()


def test_command_alias(runs, tmp_path):
    run = subprocess.run([sys.executable, "-m", "pwl.failures", str(runs["nosteps"][1]), "-o", str(tmp_path / "o")],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and len(run.stderr.strip().splitlines()) == 1 and "save_steps" in run.stderr
    assert not (tmp_path / "o").exists()


def test_an_eval_track_set_folder_and_an_opponent_crash(tmp_path):
    """`pwl.failures RUN/eval_<set>` (an `eval.tracks` set: no config.yaml of its own) reads its run's config
    with that set's track, and a rear-end crash into a slow opponent car is kind `opponent`."""
    from pwl.app.pipeline.run import main as run_main
    from pwl.app.results.steps import has_run_config, read_run_config

    write_circle_track(tmp_path)
    ring = {"map": str(tmp_path / "ring.yaml"), "raceline": str(tmp_path / "ring_raceline.csv")}
    exp = {"name": "opp", "output": str(tmp_path / "opp"), "track": ring,
           "opponents": {"count": 1, "speed": {"ratio": [0.3, 0.3]}, "gap_m": [2.0, 2.0]},
           "env": {"predict_time": 2.0, "random_start": False, "observation": ["lidar", "horizon_path"]},
           "agent": {"name": "zero"},
           "eval": {"episodes": 1, "video": False, "save_steps": True, "progress_bar": False,
                    "tracks": {"again": ring}}}
    path = tmp_path / "opp.yaml"
    path.write_text(yaml.safe_dump(exp))
    logger = logging.getLogger("pwl")
    saved = logger.handlers[:]
    try:
        logger.handlers.clear()
        assert run_main([str(path)]) == 0
    finally:
        logger.handlers[:] = saved
    sub = tmp_path / "opp" / "eval_again"
    assert has_run_config(sub) and not (sub / "config.yaml").exists()
    cfg = read_run_config(sub)
    assert cfg["track"]["raceline"] == read_run_config(tmp_path / "opp")["eval"]["tracks"]["again"]["raceline"]
    assert not has_run_config(tmp_path / "opp" / "steps")  # not an eval set's folder
    for run in (tmp_path / "opp", sub):
        (row,) = _analyse(run)
        assert (row["hit"], row["kind"], row["box"]) == ("opponent", "opponent", "0")
        assert row["side"] == "front"
