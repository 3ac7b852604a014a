"""`python -m pwl.bag` and `python -m pwl.replay`: a simulated run as a ROS 2 bag, read back with rosbags'
own reader, and the deployment pipeline replayed on it. The reference for /drive is the simulator's own
controller calls, logged while the run is evaluated (Pure Pursuit's `control` wrapped)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

pytest.importorskip("rosbags")
pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

from rosbags.highlevel import AnyReader  # noqa: E402

from agents.networks import Actor  # noqa: E402
from agents.policy import save_policy  # noqa: E402
from controllers.base import PolylineController  # noqa: E402
from envs.path_env import PathPlanningEnv  # noqa: E402
from pwl.app.deploy import bag as bag_cli  # noqa: E402
from pwl.app.deploy import export as export_cli  # noqa: E402
from pwl.app.deploy import replay as replay_cli  # noqa: E402
from pwl.app.pipeline.run import main as run_main  # noqa: E402
from pwl.app.results.steps import load_steps  # noqa: E402
from pwl.ros import messages as m  # noqa: E402
from pwl.ros.pipeline import BeamSelector, Planner  # noqa: E402
from pwl.ros.policy import OnnxPolicy  # noqa: E402

pytestmark = pytest.mark.usefixtures("fresh_log_handler")

ROOT = Path(__file__).resolve().parent.parent
SKIR = ROOT / "assets" / "tracks" / "skir"
RACELINE = SKIR / "skir_raceline.csv"


def simulate(tmp: Path, env_section: dict, seconds: float, seed: int = 0, controller: str = "pure_pursuit") -> dict:
    """Evaluate one episode of a random-init policy with pwl.run (steps recorded), logging every command
    the simulator's controller gave; export the policy and write the bag."""
    env = PathPlanningEnv({"env": env_section, "obstacles": {"layout": "random", "count": 3}})
    torch.manual_seed(seed)
    actor = Actor(env.obs_spec["obs_dim"], env.obs_spec["horizon"], out_std=0.3)
    save_policy(tmp / "policy.pt", actor, env.obs_spec, "bc")
    exp = {"name": "bagrun", "seed": seed, "stages": ["eval"], "output": str(tmp / "run"),
           "track": {"map": str(SKIR / "skir_map.yaml"), "raceline": str(RACELINE)},
           "obstacles": {"layout": "random", "count": 3}, "env": {**env_section, "time_limit_s": seconds},
           "controller": {"name": controller}, "agent": {"name": "bc", "checkpoint": str(tmp / "policy.pt")},
           "eval": {"episodes": 1, "video": False, "save_steps": True, "progress_bar": False}}
    (tmp / "exp.yaml").write_text(yaml.safe_dump(exp))
    calls: list[tuple[float, float]] = []
    from pwl.core import registry

    cls = PolylineController if controller == "pure_pursuit" else type(registry.make("controller", controller))
    original, original_reset = cls.control, cls.reset

    def logged(self, state):
        out = original(self, state)
        calls.append(out)
        return out

    def reset(self):  # a new episode (pwl.run's input check steps the env once before the eval)
        calls.clear()
        original_reset(self)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cls, "control", logged)
        mp.setattr(cls, "reset", reset)
        assert run_main([str(tmp / "exp.yaml")]) == 0
    assert export_cli.main([str(tmp / "policy.pt"), "-o", str(tmp / "policy.onnx")]) == 0
    assert bag_cli.main([str(tmp / "run"), "-o", str(tmp / "run.mcap")]) == 0
    records = load_steps(tmp / "run" / "steps" / "000.npz")
    dt = float(exp["env"].get("dt", 0.01))
    stamps = [m.seconds_to_ns(f["t"]) + j * m.seconds_to_ns(dt) for f in records.frames
              for j in range(len(f["substeps"]))]
    assert len(calls) == len(stamps) > 0  # one controller call per simulated substep
    return {"tmp": tmp, "records": records, "calls": np.array(calls, dtype=np.float32), "stamps": stamps,
            "env": env}


def read_with_rosbags(path: Path) -> dict[str, list]:
    """Every message of a bag through rosbags' own reader (ackermann_msgs from the bag's definitions)."""
    out: dict[str, list] = {}
    with AnyReader([path]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
    out["__types__"] = types
    return out


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    env = {"observation": ["lidar", "horizon_path", "pose", "prev_offsets"], "max_offset": 0.4}
    return simulate(tmp_path_factory.mktemp("bag"), env, seconds=6.0)


def test_bag_reads_back_with_rosbags_with_the_message_types(sim):
    bag = read_with_rosbags(sim["tmp"] / "run.mcap")
    assert bag["__types__"] == {
        "/scan": "sensor_msgs/msg/LaserScan", "/odom": "nav_msgs/msg/Odometry",
        "/drive": "ackermann_msgs/msg/AckermannDriveStamped", "/tf": "tf2_msgs/msg/TFMessage",
        "/tf_static": "tf2_msgs/msg/TFMessage", "/horizon_path": "nav_msgs/msg/Path",
        "/modified_path": "nav_msgs/msg/Path", "/obstacles": "visualization_msgs/msg/MarkerArray",
        "/walls": "visualization_msgs/msg/MarkerArray", "/raceline": "nav_msgs/msg/Path"}
    rec, env = sim["records"], sim["env"]
    frames = rec.frames
    subs = np.concatenate([f["substeps"] for f in frames])
    # every message stamped with simulated time, its log time the same
    for topic, items in bag.items():
        if topic != "__types__":
            assert all(t == m.stamp_ns(msg.header if hasattr(msg, "header") else msg.transforms[0].header)
                       for t, msg in items if not topic.endswith(("obstacles", "walls"))), topic
    # /scan: one per planning step, the policy's ranges, the scanner's real geometry
    scans = bag["/scan"]
    assert len(scans) == len(frames)
    fov = math.radians(270.0)
    for (t, msg), f in zip(scans, frames):
        assert t == m.seconds_to_ns(f["t"])
        np.testing.assert_array_equal(msg.ranges, np.float32(f["lidar"]))
        assert msg.header.frame_id == "laser" and msg.range_max == 30.0
    msg = scans[0][1]
    assert msg.angle_min == np.float32(-fov / 2) and msg.angle_max == np.float32(fov / 2)
    angles = msg.angle_min + np.arange(len(msg.ranges)) * np.float64(msg.angle_increment)
    np.testing.assert_allclose(angles, env.world.lidar.angles, atol=1e-6)  # beam i as envs/world.py casts it
    # /odom: the start pose, then after every substep (dt apart), the rear axle's pose and speed
    odom = bag["/odom"]
    assert len(odom) == len(subs) + 1
    assert [t for t, _ in odom] == [0] + [(k + 1) * 10_000_000 for k in range(len(subs))]
    x, y, v, th = zip(*[m.odom_state(o) for _, o in odom[1:]])
    np.testing.assert_array_equal(x, subs[:, 0])
    np.testing.assert_array_equal(y, subs[:, 1])
    np.testing.assert_array_equal(v, subs[:, 3])
    assert np.abs(np.array(th) - subs[:, 2]).max() <= 4.5e-16  # through the quaternion: 2 ulp at most
    assert odom[0][1].child_frame_id == "base_link" and odom[0][1].header.frame_id == "map"
    # /tf with every pose, the scanner mounted at lidar_offset
    assert len(bag["/tf"]) == len(odom)
    tf = bag["/tf"][5][1].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("map", "base_link")
    assert tf.transform.translation.x == odom[5][1].pose.pose.position.x
    assert bag["/tf_static"][0][1].transforms[0].child_frame_id == "laser"
    # paths and boxes
    for topic, key in (("/horizon_path", "horizon_path"), ("/modified_path", "modified_path")):
        assert len(bag[topic]) == len(frames)
        p = bag[topic][3][1]
        np.testing.assert_array_equal([[q.pose.position.x, q.pose.position.y] for q in p.poses], frames[3][key])
    markers = bag["/obstacles"][0][1].markers
    boxes = [mk for mk in markers if mk.action == 0]
    assert len(boxes) == len(rec.obstacles) == 3 and all(mk.type == 1 for mk in boxes)
    np.testing.assert_array_equal([[mk.pose.position.x, mk.pose.position.y] for mk in boxes], rec.obstacles)
    assert boxes[0].scale.x == rec.obstacle_size[0]


def test_bag_drive_is_the_simulators_commands(sim):
    bag = read_with_rosbags(sim["tmp"] / "run.mcap")
    drive = bag["/drive"]
    assert [t for t, _ in drive] == sim["stamps"]
    got = np.array([[d.drive.steering_angle, d.drive.speed] for _, d in drive], dtype=np.float32)
    np.testing.assert_array_equal(got, sim["calls"])
    assert drive[0][1].header.frame_id == "base_link"
    assert np.ptp(got[:, 0]) > 0.05  # the car steered: a test of something


@pytest.mark.parametrize("runtime", ["numpy", "onnxruntime"])
def test_replay_reproduces_the_simulators_drive_commands(sim, runtime):
    tmp = sim["tmp"]
    out = tmp / f"replay_{runtime}"
    assert replay_cli.main([str(tmp / "run.mcap"), "--policy", str(tmp / "policy.onnx"), "--raceline", str(RACELINE),
                            "-o", str(out), "--runtime", runtime]) == 0
    import pandas as pd

    table = pd.read_csv(out / "commands.csv", dtype=str)
    assert list(table.columns) == ["t", "steering_angle", "speed"]
    t_ns = [int(a) * 1_000_000_000 + int(b) for a, b in (t.split(".") for t in table["t"])]
    cmds = np.array([[np.float32(float(a)), np.float32(float(b))] for a, b in
                     zip(table["steering_angle"], table["speed"])], dtype=np.float32)
    # one command per /odom: the simulator's, plus one for the final pose (after the episode ended)
    n = len(sim["stamps"])
    assert t_ns[:n] == sim["stamps"] and len(t_ns) == n + 1
    if runtime == "numpy":
        np.testing.assert_array_equal(cmds[:n], sim["calls"])
    else:  # onnxruntime's float32 rounding moves the path by ~1e-7 m
        assert np.abs(cmds[:n] - sim["calls"]).max() <= 1e-5
    # commands.mcap holds the same commands as /drive messages, and the replay's plans
    bag = read_with_rosbags(out / "commands.mcap")
    assert bag["__types__"]["/drive"] == m.DRIVE_STAMPED
    got = np.array([[d.drive.steering_angle, d.drive.speed] for _, d in bag["/drive"]], dtype=np.float32)
    np.testing.assert_array_equal(got, cmds)
    assert len(bag["/modified_path"]) == len(sim["records"].frames)
    if runtime == "numpy":
        np.testing.assert_array_equal([[q.pose.position.x, q.pose.position.y] for q in bag["/modified_path"][4][1].poses],
                                      sim["records"].frames[4]["modified_path"])


def replayed(tmp: Path) -> np.ndarray:
    """The (steering angle, speed) commands of `pwl.replay` (numpy runtime) on tmp's bag and policy."""
    import pandas as pd

    out = tmp / "replay"
    assert replay_cli.main([str(tmp / "run.mcap"), "--policy", str(tmp / "policy.onnx"), "--raceline",
                            str(RACELINE), "-o", str(out), "--runtime", "numpy"]) == 0
    table = pd.read_csv(out / "commands.csv", dtype=str)
    return np.array([[np.float32(float(a)), np.float32(float(b))] for a, b in
                     zip(table["steering_angle"], table["speed"])], dtype=np.float32)


def test_raceline_speeds_reproduce_too(tmp_path):
    """env.speed null: the controller drives the raceline's speed (scaled by env.speed_scale) at each step's
    projection (bag and replay)."""
    sim = simulate(tmp_path, {"observation": ["lidar", "horizon_path"], "speed": None, "speed_scale": 0.7,
                              "max_offset": 0.3}, 2.0)
    bag = read_with_rosbags(tmp_path / "run.mcap")
    got = np.array([[d.drive.steering_angle, d.drive.speed] for _, d in bag["/drive"]], dtype=np.float32)
    np.testing.assert_array_equal(got, sim["calls"])
    assert np.ptp(got[:, 1]) > 0  # the speed command follows the raceline
    np.testing.assert_array_equal(replayed(tmp_path)[:len(got)], sim["calls"])


def test_dropouts_and_the_fill_filter_reproduce_too(tmp_path):
    """env.lidar_filter fill_dropouts: the bag's /scan is the sensed scan (holes included); the pipeline applies
    the policy's filter as the env did, so the replay still gives the simulator's commands."""
    sim = simulate(tmp_path, {"observation": ["lidar", "horizon_path"], "max_offset": 0.3,
                              "lidar_noise": {"dropout": 0.1}, "lidar_filter": "fill_dropouts"}, 1.5)
    bag = read_with_rosbags(tmp_path / "run.mcap")
    scans = np.array([s.ranges for _, s in bag["/scan"]])
    assert (scans >= 30.0).mean() > 0.05  # the holes are in the bag
    np.testing.assert_array_equal(replayed(tmp_path)[:len(sim["calls"])], sim["calls"])


def test_the_single_track_model_is_integrated_exactly(tmp_path):
    """env.vehicle.model single_track: yaw rate and slip carry over between steps, so the check integrates the
    whole episode; the bag's /drive is the simulator's commands and /odom's yaw rate the model's."""
    sim = simulate(tmp_path, {"observation": ["lidar", "horizon_path"], "max_offset": 0.3,
                              "vehicle": {"model": "single_track"}}, 1.5)
    bag = read_with_rosbags(tmp_path / "run.mcap")
    got = np.array([[d.drive.steering_angle, d.drive.speed] for _, d in bag["/drive"]], dtype=np.float32)
    np.testing.assert_array_equal(got, sim["calls"])
    rates = np.array([o.twist.twist.angular.z for _, o in bag["/odom"]])
    th = np.unwrap([m.odom_state(o)[3] for _, o in bag["/odom"]])
    # the heading's change over a substep is the mean yaw rate over it (RK4 of a smooth rate: close to the ends')
    np.testing.assert_allclose(np.diff(th) / 0.01, 0.5 * (rates[1:] + rates[:-1]), atol=0.02)


def test_a_warm_started_controller_is_recomputed_exactly(tmp_path):
    """The MPC warm-starts from its previous plan: run from its reset in the simulator's order, the bag's
    /drive is still the simulator's commands (and the records' check passes)."""
    sim = simulate(tmp_path, {"observation": ["lidar", "horizon_path"], "max_offset": 0.3}, 1.0, controller="mpc")
    bag = read_with_rosbags(tmp_path / "run.mcap")
    got = np.array([[d.drive.steering_angle, d.drive.speed] for _, d in bag["/drive"]], dtype=np.float32)
    np.testing.assert_array_equal(got, sim["calls"])
    assert len(got) == 100


# ------------------------------------------------------------------------------------------ pipeline parts

def test_beam_selection_by_angle():
    sel = BeamSelector(108, math.radians(270.0))
    ranges = np.arange(108, dtype=np.float32)
    a0, _, inc = m.scan_angles(108, math.radians(270.0))
    assert sel.select(ranges, np.float32(a0), np.float32(inc)) is ranges  # the simulator's own beams
    fine = np.arange(1081, dtype=np.float32)  # a Hokuyo-like 1081 beams over 270 deg, 0.25 deg apart
    a0f, _, incf = m.scan_angles(1081, math.radians(270.0))
    picked = sel.select(fine, a0f, incf)
    angles = a0f + picked.astype(int) * incf
    assert np.abs(angles - sel.angles).max() <= 0.5 * incf
    with pytest.raises(m.MessageError, match="does not cover"):
        sel.select(np.zeros(100, np.float32), -1.0, 0.02)  # 114 deg: too narrow


def test_out_of_range_beams_read_as_range_max(tmp_path):
    env = PathPlanningEnv({"env": {"observation": ["lidar", "pose"]}})
    torch.manual_seed(0)
    save_policy(tmp_path / "p.pt", Actor(env.obs_spec["obs_dim"], 10), env.obs_spec, "bc")
    assert export_cli.main([str(tmp_path / "p.pt"), "-o", str(tmp_path / "p.onnx")]) == 0
    from pwl.core.track import load_waypoints

    planner = Planner(OnnxPolicy(tmp_path / "p.onnx", runtime="numpy"), load_waypoints(RACELINE)[0])
    a0, _, inc = m.scan_angles(108, math.radians(270.0))
    r = np.full(108, 5.0, np.float32)
    r[:3] = [np.inf, np.nan, 99.0]
    out = planner.scan_ranges(r, a0, inc)
    assert out[:3].tolist() == [30.0, 30.0, 30.0] and (out[3:] == 5.0).all()
    obs = planner.observe(out, (1.0, 2.0, 0.0, 0.3))
    assert obs.dtype == np.float32 and obs.shape == (110,) and obs[-2:].tolist() == [1.0, 2.0]


def test_quaternion_round_trip():
    rng = np.random.default_rng(0)
    for theta in [0.0, math.pi, -math.pi + 1e-12, *rng.uniform(-math.pi, math.pi, 2000)]:
        q = m.make(m.typestore(), "geometry_msgs/msg/Quaternion", **m.quaternion(theta))
        assert abs(math.remainder(m.yaw(q) - theta, 2 * math.pi)) <= 4.5e-16


def test_node_needs_ros(capsys):
    """Without ROS 2 the node is one line and exit 2 (no test can run it); --help works anyway."""
    from pwl.ros import node

    assert node.main(["--ros-args", "-p", "policy:=x.onnx"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "ROS 2" in err
    with pytest.raises(SystemExit) as e:
        node.main(["--help"])
    assert e.value.code == 0 and "usage: python -m pwl.ros" in capsys.readouterr().out


# ------------------------------------------------------------------------------------------ bad inputs

def _refused(capsys, fn, args, folder: Path, expect: str) -> None:
    before = sorted(p.relative_to(folder) for p in folder.rglob("*"))
    assert fn(args) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert expect in err, err
    assert sorted(p.relative_to(folder) for p in folder.rglob("*")) == before


def test_bad_inputs_write_nothing(sim, capsys):
    tmp = sim["tmp"]
    run, bag = str(tmp / "run"), str(tmp / "run.mcap")
    b, r = bag_cli.main, replay_cli.main
    _refused(capsys, b, [run, "-o", bag], tmp, "exists")
    _refused(capsys, b, [str(tmp / "none"), "-o", str(tmp / "x.mcap")], tmp, "no such run folder")
    _refused(capsys, b, [run, "-o", str(tmp / "x.mcap"), "--episode", "7"], tmp, "--episode 7")
    _refused(capsys, b, [run, "-o", str(tmp / "x.mcap"), "--distro", "rolling9"], tmp, "rolling9")
    _refused(capsys, b, [str(tmp), "-o", str(tmp / "x.mcap")], tmp, "config.yaml")
    _refused(capsys, b, [run, "-o", str(tmp / "no" / "x.mcap")], tmp, "not an existing folder")
    (tmp / "run" / "INCOMPLETE").write_text("")
    try:
        _refused(capsys, b, [run, "-o", str(tmp / "x.mcap")], tmp, "incomplete")
    finally:
        (tmp / "run" / "INCOMPLETE").unlink()
    common = ["--policy", str(tmp / "policy.onnx"), "--raceline", str(RACELINE)]
    _refused(capsys, r, [run, *common, "-o", str(tmp / "o")], tmp, "not a ROS 2 bag folder")
    _refused(capsys, r, [str(tmp / "nobag"), *common, "-o", str(tmp / "o")], tmp, "no such bag")
    _refused(capsys, r, [bag, *common, "-o", bag], tmp, "is an input file")
    _refused(capsys, r, [bag, *common, "-o", str(tmp / "o"), "--odom-topic", "/scan"], tmp,
             "/scan is sensor_msgs/msg/LaserScan")
    _refused(capsys, r, [bag, "--policy", str(tmp / "policy.pt"), "--raceline", str(RACELINE), "-o", str(tmp / "o")],
             tmp, "not a readable ONNX model")
    _refused(capsys, r, [bag, "--policy", str(tmp / "policy.onnx"), "--raceline", str(tmp / "policy.onnx"),
                         "-o", str(tmp / "o")], tmp, "policy.onnx")
    _refused(capsys, r, [bag, *common, "-o", str(tmp / "o"), "--lookahead", "-1"], tmp, "positive")
