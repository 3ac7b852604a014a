"""`python -m pwl.replay BAG --policy policy.onnx --raceline RACELINE.csv -o OUT`: the deployment pipeline
run offline on a bag's messages, as a node would run it on the car.

Each /scan, with the latest /odom -> observation -> policy -> modified path; each /odom -> Pure Pursuit
on the latest modified path -> an AckermannDriveStamped stamped with the pose's time (pwl/ros/pipeline.py).
Messages are taken in the order of their header stamps, and at one stamp the pose first, then the scan,
then the command (the simulator's order; pwl.bag writes it so). Writes

    OUT/commands.csv     t (s), steering_angle (rad), speed (m/s): the commands as float32, one per /odom
                         once a path exists
    OUT/commands.mcap    a ROS 2 bag folder: /drive (those commands) and /modified_path, /horizon_path
                         (the replay's plans)

The car's parameters (wheelbase, steering limit) and speed come from the policy's obs spec (the env it
was trained on); `--lookahead` and `--speed` set Pure Pursuit's. With `--runtime numpy` the policy is
evaluated with the simulator's own arithmetic, and a bag that pwl.bag wrote from a Pure Pursuit run gives
back its /drive commands exactly; onnxruntime agrees to float32 rounding (pwl/ros/policy.py).
"""
from __future__ import annotations

import csv
import io
import shutil
import sys
from pathlib import Path

import numpy as np

from pwl.core.cli import Parser
from pwl.core.outputs import check_distinct, write_outputs

PRIORITY = {"odom": 0, "scan": 1}  # at one stamp: the pose, then the scan planned from it


def _float32_text(x: float) -> str:
    return np.format_float_positional(np.float32(x), unique=True, trim="-")


def check_topics(bag: Path, scan_topic: str, odom_topic: str) -> None:
    from pwl.ros.bags import BagError, topics_of
    from pwl.ros.messages import LASER_SCAN, ODOMETRY

    topics = topics_of(bag)
    for topic, msgtype in ((scan_topic, LASER_SCAN), (odom_topic, ODOMETRY)):
        if topics.get(topic) != msgtype:
            have = ", ".join(f"{t} ({m.rsplit('/', 1)[-1]})" for t, m in sorted(topics.items())) or "none"
            what = f"is {topics[topic]}" if topic in topics else "is missing"
            raise BagError(f"{bag}: {topic} {what}; the replay needs {topic} as {msgtype} (topics: {have})")


def bag_inputs(bag: Path, scan_topic: str, odom_topic: str, distro: str):
    """(kind, header stamp ns, Scan | State) of the bag's scans and poses, in the simulator's order."""
    from pwl.ros.bags import read_bag
    from pwl.ros.messages import odom_state, stamp_ns
    from pwl.ros.pipeline import Scan

    items = []
    for n, (topic, _, _, msg) in enumerate(read_bag(bag, [scan_topic, odom_topic], distro)):
        if topic == odom_topic:
            items.append((stamp_ns(msg.header), PRIORITY["odom"], n, "odom", odom_state(msg)))
        else:
            items.append((stamp_ns(msg.header), PRIORITY["scan"], n, "scan",
                          Scan(np.asarray(msg.ranges, dtype=np.float32), float(msg.angle_min),
                               float(msg.angle_increment))))
    items.sort(key=lambda i: i[:3])
    return [(kind, t, value) for t, _, _, kind, value in items]


def replay(bag: str | Path, policy: str | Path, raceline: str | Path, out: str | Path, lookahead: float = 0.8,
           speed: float | None = None, runtime: str = "onnxruntime", scan_topic: str = "/scan",
           odom_topic: str = "/odom", distro: str = "humble") -> tuple[Path, int]:
    """Write OUT/commands.csv and OUT/commands.mcap; (OUT, number of commands). Inputs checked first."""
    from pwl.ros import messages as m
    from pwl.ros.bags import BagError, write_bag
    from pwl.ros.pipeline import build

    bag, out = Path(bag), Path(out)
    if out.exists() and not out.is_dir():
        raise BagError(f"-o {out}: exists and is not a folder")
    check_distinct({"-o": out, "-o (commands.csv)": out / "commands.csv", "-o (commands.mcap)": out / "commands.mcap"},
                   {"the bag": bag, "the policy": policy, "the raceline": raceline})
    if (out / "commands.mcap").exists() and not (out / "commands.mcap" / "metadata.yaml").is_file():
        raise BagError(f"-o {out}: {out / 'commands.mcap'} exists and is not a bag folder; remove it")
    m.typestore(distro)
    pipeline = build(policy, raceline, lookahead, speed, runtime)
    check_topics(bag, scan_topic, odom_topic)
    pipeline.keep_paths = True
    commands = list(pipeline.replay(bag_inputs(bag, scan_topic, odom_topic, distro)))
    if not commands:
        raise BagError(f"{bag}: no command: the bag has no {scan_topic} with an {odom_topic} before it")

    store = m.typestore(distro)
    messages = []
    for t_ns, horizon, modified in pipeline.paths:
        messages.append((m.HORIZON, t_ns, m.PATH, m.path(store, t_ns, horizon)))
        messages.append((m.MODIFIED, t_ns, m.PATH, m.path(store, t_ns, modified)))
    messages += [(m.DRIVE, c.t_ns, m.DRIVE_STAMPED, m.drive(store, c.t_ns, c.steering_angle, c.speed)) for c in commands]
    messages.sort(key=lambda msg: msg[1])  # stable: at one stamp the paths before the command
    text = io.StringIO()
    w = csv.writer(text, lineterminator="\n")
    w.writerow(["t", "steering_angle", "speed"])
    for c in commands:  # float32, as in the message, in the shortest text that reads back as that float32
        w.writerow([f"{c.t_ns // 1_000_000_000}.{c.t_ns % 1_000_000_000:09d}", _float32_text(c.steering_angle),
                    _float32_text(c.speed)])
    made = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        write_bag(out / "commands.mcap", messages, distro, "mcap", replace=True)
        write_outputs({out / "commands.csv": text.getvalue()})
    except BaseException:
        if made:
            shutil.rmtree(out, ignore_errors=True)
        raise
    return out, len(commands)


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m pwl.replay", description=__doc__.splitlines()[0])
    parser.add_argument("bag", type=Path, help="a ROS 2 bag folder with /scan and /odom (e.g. one pwl.bag wrote)")
    parser.add_argument("--policy", type=Path, required=True, help="an ONNX policy (python -m pwl.export)")
    parser.add_argument("--raceline", type=Path, required=True, help="the raceline (or centerline) CSV the car follows")
    parser.add_argument("-o", "--out", type=Path, required=True, help="output folder (commands.csv, commands.mcap)")
    parser.add_argument("--lookahead", type=float, default=0.8, help="Pure Pursuit lookahead [m] (default 0.8)")
    parser.add_argument("--speed", type=float, default=None,
                        help="speed command [m/s] (default: the policy's env.speed; none: the raceline's)")
    parser.add_argument("--runtime", choices=("onnxruntime", "numpy"), default="onnxruntime",
                        help="how the policy is evaluated (numpy: the simulator's arithmetic, bit for bit)")
    parser.add_argument("--scan-topic", default="/scan")
    parser.add_argument("--odom-topic", default="/odom")
    parser.add_argument("--distro", default="humble", help="ROS 2 message definitions (default humble)")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an input error")
    args = parser.parse_args(argv)
    from pwl.app.pipeline.errors import guarded

    def work() -> int:
        out, n = replay(args.bag, args.policy, args.raceline, args.out, args.lookahead, args.speed, args.runtime,
                        args.scan_topic, args.odom_topic, args.distro)
        print(f"{args.bag} -> {out}/commands.csv, {out}/commands.mcap ({n} commands)")
        return 0

    return guarded(work, args.debug, (KeyError, ValueError))  # bad input: one line, exit 2


if __name__ == "__main__":
    sys.exit(main())
