"""`python -m pwl.bench [--json] [--quick]`: simulator, controller and optimiser speed on this machine.

Prints env planning steps/s (default config, one process; `env_steps_per_s_opponent`: with one opponent car
(envs/opponents.py) at the ego's speed; `env_steps_per_s_single_track`: the same env on
the single-track model, the two measured in interleaved windows, medians), lidar µs per scan at 108 and 1080
beams, the cost split of one planning step, MPC solve and controller step times, and the
raceline optimiser's runtime, and video frames/s (drawing + H.264 encoding, follow view, 1280x720,
`render_fps_1280x720`), and PPO training planning steps/s on the nudging workload with every free
core (`ppo_sps`, its split `ppo_update_split_s`, and `ppo_sps_ratio` = ppo_sps / env_steps_per_s_nudging,
the env measured just before and just after the PPO run and averaged, `env_steps_per_s_nudging_before_after`;
`ppo_vector_env`: the vector env `auto` picked, `ppo_load_avg_1m`: the machine's load after it),
and the one-row latency of an exported policy through onnxruntime (`onnx_policy_1row_us`, one thread, with
its CPU time and best 50-call window; None without onnxruntime; pwl/app/deploy/export.py `bench_onnx`).
Single-threaded, like an env worker, except `ppo_sps`.

`pwl/raceline/bench.py` is the same concept for the raceline optimiser alone, and `pwl/bench.py` the
`python -m` alias.
"""
from __future__ import annotations

import json
import logging
import os
import platform
import sys
import time

import numpy as np

import pwl  # noqa: F401  (thread env vars before numpy does heavy work)
from envs.path_env import PathPlanningEnv
from envs.world import World
from pwl.app.bench.bench_controllers import bench_controllers
from pwl.app.bench.bench_planners import bench_planners
from pwl.app.deploy.export import bench_onnx
from pwl.app.bench.timing import time_us
from pwl.app.media.video import bench_render
from pwl.core.cli import Parser
from pwl.raceline import bench_raceline
from pwl.core.paths import ASSETS


def _env_sps(env: PathPlanningEnv, seconds: float) -> float:
    """Planning steps/s of `env` with zero offsets (resets included, as in training), from a reset at seed 0."""
    env.reset(seed=0)
    action = np.zeros(env.action_space.shape)
    env.step(action)  # the first step loads the compiled substeps (envs/fast_substeps.py): not timed
    env.reset(seed=0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = env.step(action)
        n += 1
        if term or trunc:
            env.reset()
    return n / (time.perf_counter() - t0)


def bench_env(seconds: float = 3.0, windows: int = 3) -> dict:
    """Planning steps/s of the default env with zero offsets (resets included, as in training), and of the
    same env on the single-track model (`env.vehicle.model: single_track`, `env_steps_per_s_single_track`):
    the two measured in turn, `windows` windows each (seconds / windows long), the medians reported."""
    import statistics

    env = PathPlanningEnv()
    single = PathPlanningEnv({"env": {"vehicle": {"model": "single_track"}}})
    # one opponent car 5 m ahead at the ego's own speed (never caught: whole laps, as the plain env drives)
    opponent = PathPlanningEnv({"opponents": {"count": 1, "gap_m": [5.0, 5.0], "speed": {"ratio": [1.0, 1.0]}}})
    kin, st, opp = [], [], []
    for _ in range(windows):  # interleaved: the machine's load weighs on all alike
        kin.append(_env_sps(env, seconds / windows))
        st.append(_env_sps(single, seconds / windows))
        opp.append(_env_sps(opponent, seconds / windows))
    sps, sps_st, sps_opp = statistics.median(kin), statistics.median(st), statistics.median(opp)
    m = env.model
    split = {
        "lidar_us": _lidar_us(env.world, env),
        "substeps_us": env.substeps * (
            time_us(lambda: env.controller.control(m.state), 2000)
            + time_us(lambda: (m.step(0.0, m.v), env.world.set_car_pose(m.x, m.y, m.theta),
                                env.world.car_collides()), 2000)),
        "set_path_us": time_us(lambda: env.controller.set_path(env.horizon_path), 2000),
        "planning_us": time_us(lambda: (env.ref.project((m.x, m.y), hint=env._idx),
                                         env.ref.horizon(env._s, 2.0, env.horizon_points, 2.0)), 2000),
    }
    return {"env_steps_per_s": sps, "env_steps_per_s_single_track": sps_st, "env_steps_per_s_opponent": sps_opp,
            "sim_seconds_per_wall_second": sps / env.cfg.env.planner_hz, "step_split_us": split, "step_us": 1e6 / sps}


def bench_env_nudging(seconds: float = 3.0) -> dict:
    """Planning steps/s of the nudging workload: 4 boxes, random actions, through `gym.make`. The actions are
    drawn uniformly over the action space 4,096 at a time (one `action_space.sample()` per step would add
    gymnasium's ~60 us a call, a sixth of a step, to the env's time)."""
    import gymnasium as gym

    import envs  # noqa: F401  (registers the id)

    env = gym.make("pwl/PathPlanning-v0", config={"obstacles": {"layout": "4obs"}, "env": {"predict_time": 2.0}})
    space, rng = env.action_space, np.random.default_rng(0)
    env.reset(seed=0)
    env.step(np.zeros(space.shape, space.dtype))  # the first step loads the compiled substeps: not timed
    env.reset(seed=0)
    actions: list = []
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        if not actions:
            actions = list(rng.uniform(space.low, space.high, (4096, *space.shape)).astype(space.dtype))
        _, _, term, trunc, _ = env.step(actions.pop())
        n += 1
        if term or trunc:
            env.reset()
    sps = n / (time.perf_counter() - t0)
    env.close()
    return {"env_steps_per_s_nudging": sps}


def bench_ppo(updates: int = 4, vector: str = "auto") -> dict:
    """PPO training planning steps/s on the nudging workload (`nudge_4obs.yaml`'s PPO settings, fresh
    actor, every update a full one: no critic warm-up, whose value-only updates are cheaper): the
    median over `updates` updates of train.csv's `sps`, and where an update's time goes."""
    import tempfile
    from functools import partial
    from pathlib import Path

    import pandas as pd

    from agents.ppo import train
    from pwl.app.pipeline.config import load_experiment
    from pwl.app.pipeline.stages import RunContext
    from pwl.app.pipeline.workers import build_worker_env

    yaml_file = ASSETS / "experiments" / "nudge_4obs.yaml"
    with tempfile.TemporaryDirectory() as tmp:
        exp = load_experiment(yaml_file, ["stages=[ppo]", f"output={tmp}", "train.ppo.progress_bar=false",
                                          "train.ppo.obs_norm_steps=0", f"train.ppo.vector={vector}",
                                          "train.ppo.checkpoint_every=1000", "train.ppo.critic_warmup=0",
                                          f"train.ppo.total_steps={updates * 2048 - 100}"])
        fns = [partial(build_worker_env, exp.env_config()) for _ in range(exp.stage_params("ppo")["num_envs"])]
        seen, logger = _Messages("ppo: "), logging.getLogger("pwl")  # the vector env `auto` picked
        level = logger.level
        logger.addHandler(seen)
        logger.setLevel(min(logger.getEffectiveLevel(), logging.INFO))
        try:
            train(exp, RunContext(out_dir=Path(tmp)), env_fns=fns)
        finally:
            logger.removeHandler(seen)
            logger.setLevel(level)
        rows = pd.read_csv(Path(tmp) / "train.csv")
    med = rows.median(numeric_only=True)
    return {"ppo_sps": float(med["sps"]),
            "ppo_update_split_s": {"env_step": float(med["env_s"]), "inference_and_storage": float(
                med["rollout_s"] - med["env_s"]), "gae_and_update": float(med["update_s"])},
            "ppo_vector_env": next((m.split(", ", 1)[1] for m in seen.messages if " envs, " in m), "?"),
            "ppo_load_avg_1m": os.getloadavg()[0]}


def bench_ppo_vs_env(seconds: float = 3.0, updates: int = 8) -> dict:
    """`bench_ppo` and the one-core nudging env it is compared with, measured in the same minute: the
    env's steps/s is the mean of two windows of `seconds`, just before and just after the PPO run
    (on a shared VM the machine's speed drifts by tens of percent from one minute to the next)."""
    from pwl.core.memory import keep_freed_memory

    keep_freed_memory()  # as PPO's trainer does: both env windows under the same malloc settings
    before = bench_env_nudging(seconds)["env_steps_per_s_nudging"]
    results = bench_ppo(updates)  # the same workload through PPO, every free core
    after = bench_env_nudging(seconds)["env_steps_per_s_nudging"]
    env = 0.5 * (before + after)
    return {"env_steps_per_s_nudging": env, **results, "ppo_sps_ratio": results["ppo_sps"] / env,
            "env_steps_per_s_nudging_before_after": [before, after]}


class _Messages(logging.Handler):
    """Collects the messages of the records that start with `prefix`."""

    def __init__(self, prefix: str):
        super().__init__(logging.INFO)
        self.prefix, self.messages = prefix, []

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if msg.startswith(self.prefix):
            self.messages.append(msg)


def _lidar_us(world: World, env: PathPlanningEnv, poses: int = 50) -> float:
    """µs per scan, averaged over poses spread along the raceline (ray lengths vary a lot)."""
    pts = env.ref.sample(np.linspace(0.0, env.ref.length, poses, endpoint=False))
    scan = world.lidar.scan
    return time_us(lambda: [scan(x, y, th) for x, y, _, th in pts], 3) / poses


def bench_lidar() -> dict:
    env = PathPlanningEnv()
    return {f"lidar_{beams}_us": _lidar_us(World(env.track.walls, lidar_beams=beams), env) for beams in (108, 1080)}


def run(quick: bool = False) -> dict:
    results = {"machine": f"{platform.processor() or platform.machine()}, {platform.system()}, "
                          f"Python {platform.python_version()}"}
    results.update(bench_env(1.0 if quick else 3.0))
    results.update(bench_ppo_vs_env(1.0 if quick else 3.0, 3 if quick else 8))
    results.update(bench_lidar())
    results.update(bench_controllers())
    results.update(bench_planners(3 if quick else 5))  # lattice planner vs the learned policy, per planning step
    results.update(bench_onnx(1000 if quick else 2000))  # the exported policy through onnxruntime, one row
    results.update(bench_raceline())
    results.update(bench_render(150 if quick else 300))  # draw + H.264, follow view, one core
    return results


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m pwl.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--quick", action="store_true", help="shorter timing windows")
    parser.add_argument("--student", metavar="POLICY.pt", help="only the planners' cost per step, with this trained "
                        "student alone and guarded (agents/guarded.py)")
    args = parser.parse_args(argv)
    if args.student is not None:
        from pwl.app.bench.bench_planners import bench_student
        from pwl.app.pipeline.errors import guarded

        return guarded(lambda: _print(bench_student(args.student, 3 if args.quick else 5), args.json), False,
                       (ValueError,))
    return _print(run(args.quick), args.json)


def _print(res: dict, as_json: bool) -> int:
    if as_json:
        print(json.dumps(res, indent=2))
        return 0
    for key, value in res.items():
        if isinstance(value, dict):
            print(f"{key}:")
            for k, v in value.items():
                print(f"  {k:<28} {v:10.4g}")
        elif isinstance(value, float):
            print(f"{key:<30} {value:10.4g}")
        else:
            print(f"{key:<30} {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
