"""`python -m pwl.bag RUN -o RUN.mcap [--episode K]`: an evaluated run's episode as a ROS 2 bag.

Reads `RUN/steps/<episode>.npz` (eval.save_steps: true) and RUN/config.yaml, nothing re-simulated
beyond the controller (below), and writes with rosbags (pwl/ros/bags.py, pwl/ros/messages.py), stamped
with simulated time from 0:

    /odom           nav_msgs/Odometry at the start pose and after every substep (the controller's rate,
                    1/dt); twist: the speed and the yaw rate (the kinematic model's v tan(steer) /
                    wheelbase, the single-track model's own)
    /tf             map -> base_link with every /odom; /tf_static base_link -> laser (lidar_offset)
    /scan           sensor_msgs/LaserScan at every planning step (the scan the policy saw), angle_min
                    -fov/2, angle_increment fov/(n - 1), range_max lidar_range, frame laser
    /drive          ackermann_msgs/AckermannDriveStamped of every controller command, stamped with the
                    time of the pose it was computed from (before the substep it drives)
    /horizon_path, /modified_path  nav_msgs/Path at every planning step
    /obstacles      visualization_msgs/MarkerArray: the episode's boxes; /walls (the map's walls) and
                    /raceline (nav_msgs/Path) once, latched

Order at one time stamp: /odom, then /scan and the paths, then /drive: the simulator plans at the pose
where a planning step ended and steers from it (pwl.replay reads the bag in that order).

/drive: the step records keep the modified path each planning step handed the controller and the car's
state after every substep, not the commands themselves. The commands are recomputed with the run's
controller (config.yaml), run from its reset through the episode in the simulator's order (set_path
once per planning step, a command per substep, so a warm start evolves as it did), and checked:
integrated with the run's motion model (env.vehicle.model) from the first recorded state, they must give
every recorded substep pose and every step's recorded state bit for bit (the pose where a collision
was located in a sweep excepted). Records that
fail the check (another version of the simulator, a solver stopped by a time limit) are refused.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from pwl.core.cli import Parser
from pwl.core.errors import UserError
from pwl.core.results import PARTIAL_HELP, check_complete

SUBSTEP_KEYS = ("x", "y", "theta", "v")


class RecordsError(UserError):
    """Step records that cannot be turned into a bag (missing, damaged, or whose commands do not replay)."""


def episode_file(run_dir: Path, episode: int | None) -> Path:
    files = sorted(p for p in (run_dir / "steps").glob("*.npz") if p.stem.isdigit())
    if not files:
        raise RecordsError(f"{run_dir}/steps has no episode .npz files: run the eval with eval.save_steps: true")
    if episode is None:
        return files[0]
    match = [p for p in files if int(p.stem) == episode]
    if not match:
        raise RecordsError(f"--episode {episode}: {run_dir}/steps has episodes "
                           f"{', '.join(str(int(p.stem)) for p in files[:10])}{', ...' if len(files) > 10 else ''}")
    return match[0]


def make_controller(cfg: dict, vehicle, dt: float):
    """The run's controller as the env built it (envs/config.py `controller_params`)."""
    import controllers  # noqa: F401  (registers them)
    from envs.config import VehicleConfig, controller_params
    from pwl.core import registry

    section = dict(cfg.get("controller") or {})
    name = section.pop("name", "pure_pursuit")
    params = dict(section.pop("params", {}) or {}, **section)
    env = cfg.get("env") or {}
    params = controller_params(name, params, env.get("speed"), env.get("action", "offsets"),
                               VehicleConfig(**(env.get("vehicle") or {})))
    return registry.make("controller", name, vehicle=vehicle, dt=dt, **params)


def vehicle_model(cfg: dict, dt: float):
    """(VehicleParams, the motion model) of the run's env.vehicle, as the env builds them."""
    from envs.config import VehicleConfig
    from envs.vehicle import BicycleModel

    vc = VehicleConfig(**((cfg.get("env") or {}).get("vehicle") or {}))
    vehicle = vc.params
    if getattr(vc, "model", "kinematic") == "kinematic":
        return vehicle, BicycleModel(vehicle, dt)
    from envs.single_track import SingleTrackModel

    return vehicle, SingleTrackModel(vehicle, dt, single_track=vc.single_track())


def drive_commands(cfg: dict, frames: list[dict[str, Any]], waypoints: np.ndarray, dt: float
                   ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per planning step, the controller's commands (n, 2) [steering angle, speed] and the yaw rate after
    each substep (n,), recomputed and checked as the module docstring says: the run's motion model is reset
    at the first recorded state and integrated through the episode with the recomputed commands."""
    from pwl.core.geometry import path_heading
    from pwl.core.planning import ReferencePath

    vehicle, model = vehicle_model(cfg, dt)
    controller = make_controller(cfg, vehicle, dt)
    controller.reset()
    env = cfg.get("env") or {}
    speed, scale = env.get("speed"), float(env.get("speed_scale", 1.0))
    if speed is None and scale != 1.0:  # env.speed_scale: the raceline's speeds scaled, as the env scales them
        waypoints = waypoints * [1.0, 1.0, scale, 1.0, 1.0]
    ref, idx = (ReferencePath(waypoints), None) if speed is None else (None, None)
    name = (cfg.get("controller") or {}).get("name")
    commands, yaw_rates = [], []
    for k, f in enumerate(frames):
        if "substeps" not in f or "modified_path" not in f:
            raise RecordsError(f"planning step {k} records no substeps or modified_path")
        if k == 0:
            model.reset(f["x"], f["y"], f["theta"], f["v"], f["steer"])
        elif (model.x, model.y, model.theta, model.v, model.steer) != (f["x"], f["y"], f["theta"], f["v"], f["steer"]):
            raise RecordsError(f"planning step {k}: the recorded state does not follow from the previous step's "
                               "(records of another version of the simulator)")
        if ref is not None:  # the raceline's speed at the step's projection, as the env cut the horizon
            s, idx, _ = ref.project((f["x"], f["y"]), hint=idx)
            v_path = float(ref.sample(np.array([s]))[0, 2])
        else:
            v_path = float(speed)
        xy = np.asarray(f["modified_path"], dtype=float)
        controller.set_path(np.column_stack([xy, np.full(len(xy), v_path), path_heading(xy)]))
        subs = np.asarray(f["substeps"], dtype=float).reshape(-1, 4)
        cmds, rates = np.empty((len(subs), 2)), np.empty(len(subs))
        for j, sub in enumerate(subs):
            steer, cmd_speed = controller.control(model.state)
            cmds[j] = steer, cmd_speed
            model.step(steer, cmd_speed)
            rates[j] = getattr(model, "yaw_rate", model.v * math.tan(model.steer) / vehicle.wheelbase)
            if bool(f.get("collided")) and j == len(subs) - 1:
                continue  # the env moved the car to the contact it located in the sweep; the episode ends
            if (model.x, model.y, model.theta, model.v) != tuple(sub):
                raise RecordsError(
                    f"planning step {k}, substep {j}: the commands recomputed with controller {name!r} do not "
                    "reproduce the recorded pose (a controller whose result depends on more than its inputs, "
                    "or records of another version of the simulator)")
        commands.append(cmds)
        yaw_rates.append(rates)
    return commands, yaw_rates


def episode_messages(run, records, distro: str = "humble") -> list[tuple[str, int, str, Any]]:
    """The bag's messages of one episode's records, in the order of the module docstring."""
    from pwl.ros import messages as m

    store = m.typestore(distro)
    cfg, env = run.cfg, run.cfg["env"]
    dt = float(records.meta.get("dt", env["dt"]))
    dt_ns = m.seconds_to_ns(dt)
    fov = math.radians(float(env["lidar_fov_deg"]))
    track = run.track_for(records.meta.get("track"))
    frames = records.frames
    if not frames:
        raise RecordsError("the episode has no planning steps")
    commands, yaw_rates = drive_commands(cfg, frames, track.waypoints, dt)
    out: list[tuple[str, int, str, Any]] = []

    def odom(t_ns: int, x: float, y: float, theta: float, v: float, yaw_rate: float) -> None:
        out.append((m.ODOM, t_ns, m.ODOMETRY, m.odometry(store, t_ns, x, y, theta, v, yaw_rate)))
        out.append((m.TF, t_ns, m.TF_MESSAGE, m.tf_message(store, [
            m.transform(store, t_ns, m.MAP_FRAME, m.BASE_FRAME, x, y, theta)])))

    t0 = m.seconds_to_ns(frames[0]["t"])
    out.append((m.TF_STATIC, t0, m.TF_MESSAGE, m.tf_message(store, [
        m.transform(store, t0, m.BASE_FRAME, m.LASER_FRAME, float(env["lidar_offset"]), 0.0, 0.0)])))
    if track.walls:
        out.append((m.WALLS, t0, m.MARKER_ARRAY, m.wall_markers(store, t0, track.walls)))
    out.append((m.RACELINE, t0, m.PATH, m.path(store, t0, track.waypoints[:, :2])))
    out.append((m.OBSTACLES, t0, m.MARKER_ARRAY, m.box_markers(store, t0, records.obstacles, records.obstacle_size)))
    f0 = frames[0]
    _, start = vehicle_model(cfg, dt)
    start.reset(f0["x"], f0["y"], f0["theta"], f0["v"], f0["steer"])
    odom(t0, f0["x"], f0["y"], f0["theta"], f0["v"],
         getattr(start, "yaw_rate", f0["v"] * math.tan(f0["steer"]) / run.vehicle.wheelbase))
    scan_time = 1.0 / float(env["planner_hz"])
    range_max = float(env["lidar_range"])
    for k, f in enumerate(frames):
        t_ns = m.seconds_to_ns(f["t"])
        out.append((m.SCAN, t_ns, m.LASER_SCAN, m.laser_scan(store, t_ns, f["lidar"], fov, range_max, scan_time)))
        out.append((m.HORIZON, t_ns, m.PATH, m.path(store, t_ns, f["horizon_path"])))
        out.append((m.MODIFIED, t_ns, m.PATH, m.path(store, t_ns, f["modified_path"])))
        subs = np.asarray(f["substeps"], dtype=float).reshape(-1, 4)
        for j, (steer, speed) in enumerate(commands[k]):
            tj = t_ns + j * dt_ns
            out.append((m.DRIVE, tj, m.DRIVE_STAMPED, m.drive(store, tj, steer, speed)))
            x, y, theta, v = subs[j]
            odom(tj + dt_ns, x, y, theta, v, yaw_rates[k][j])
    return out


def write_run_bag(run_dir: str | Path, out: str | Path, episode: int | None = None, distro: str = "humble",
                  storage: str = "mcap") -> tuple[Path, Path, int]:
    """(bag folder, steps file, message count); every input checked before anything is written."""
    from pwl.app.results.steps import load_steps, open_run
    from pwl.ros.bags import check_new_bag, write_bag
    from pwl.ros.messages import typestore

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RecordsError(f"{run_dir}: {'not a folder' if run_dir.exists() else 'no such run folder'}")
    check_new_bag(out)
    typestore(distro)  # a bad --distro before any work
    run = open_run(run_dir)
    path = episode_file(run_dir, episode)
    records = load_steps(path)
    messages = episode_messages(run, records, distro)
    write_bag(out, messages, distro, storage)
    return Path(out), path, len(messages)


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m pwl.bag", description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a results/<name> folder with steps/*.npz (eval.save_steps: true)")
    parser.add_argument("-o", "--out", type=Path, required=True, help="the bag folder to write (e.g. RUN.mcap)")
    parser.add_argument("--episode", type=int, default=None, help="the episode number (default: the first recorded)")
    parser.add_argument("--distro", default="humble", help="ROS 2 message definitions (default humble)")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="bag storage (default mcap)")
    parser.add_argument("--partial", action="store_true", help=PARTIAL_HELP)
    parser.add_argument("--debug", action="store_true", help="show the traceback of an input error")
    args = parser.parse_args(argv)
    from pwl.app.pipeline.errors import guarded

    def work() -> int:
        if not args.partial and args.run.is_dir():
            check_complete(args.run)
        out, steps, count = write_run_bag(args.run, args.out, args.episode, args.distro, args.storage)
        print(f"{steps} -> {out} ({count} messages)")
        return 0

    return guarded(work, args.debug, (KeyError, ValueError))  # bad input: one line, exit 2


if __name__ == "__main__":
    sys.exit(main())
