"""The runner: config validation (one-line errors, exit 2, nothing written), eval outputs, determinism."""
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import yaml

from pwl.app.pipeline.config import ConfigError, apply_override, load_experiment, validate
from pwl.app.pipeline.run import main
from pwl.app.results.steps import load_steps

ROOT = Path(__file__).resolve().parent.parent
QUICK = ROOT / "assets" / "experiments" / "quickstart.yaml"


def write(tmp_path, data, name="exp.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return p


def base(tmp_path, **extra):
    skir = ROOT / "assets" / "tracks" / "skir"
    d = {"name": "t", "track": {"map": str(skir / "skir_map.yaml"), "raceline": str(skir / "skir_raceline.csv")},
         "eval": {"episodes": 2, "video": False, "progress_bar": False}, "output": str(tmp_path / "out")}
    for k, v in extra.items():
        d.setdefault(k, {}).update(v) if isinstance(v, dict) else d.__setitem__(k, v)
    return d


@pytest.mark.parametrize("change, message", [
    ({"env": {"bogus": 1}}, "env.bogus: unknown key; allowed: planner_hz"),
    ({"env": {"planner_hz": "fast"}}, "env.planner_hz"),
    ({"controller": {"name": "nope"}}, "unknown controller 'nope'; allowed: "),
    ({"controller": {"lookahead": -1}}, "controller.lookahead: Input should be greater than 0"),
    ({"controller": {"name": "mpc", "horizon": -1}}, "horizon"),
    ({"controller": {"name": "mpc", "Q": [1, -1, 1, 1]}}, "Q"),
    ({"controller": {"name": "lqr", "R": [0]}}, "R"),
    ({"controller": {"name": "stanley", "bogus": 1}}, "controller.bogus: unknown key; allowed: speed, gain"),
    ({"agent": {"name": "nope"}}, "unknown agent 'nope'"),
    ({"stages": ["nope"]}, "unknown stage 'nope'"),
    ({"track": {"map": "/does/not/exist.yaml"}}, "track.map: file not found"),
    ({"obstacles": {"layout": "9obs"}}, "allowed: none, random, 2obs"),
    ({"obstacles": {"layout": "random"}}, "count"),
    ({"zzz": 1}, "zzz: unknown key"),
    ({"agent": {"name": "bc"}}, "agent.checkpoint: agent 'bc' needs a policy.pt"),
    ({"stages": ["collect", "bc"], "train": {"bc": {"samples": -1}}}, "train.bc.samples: Input should be"),
    ({"train": {"bc": {"bogus": 1}}}, "train.bc.bogus: unknown key"),
])
def test_bad_configs_are_one_line_errors_and_write_nothing(tmp_path, capsys, change, message):
    path = write(tmp_path, base(tmp_path, **change))
    assert main([str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_cli_exit_code_and_no_traceback(tmp_path):
    path = write(tmp_path, base(tmp_path, env={"lidar_beams": 0}))
    proc = subprocess.run([sys.executable, "-m", "pwl.app.pipeline.run", str(path)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "env.lidar_beams" in proc.stderr and "Traceback" not in proc.stderr


def test_overrides_are_yaml_scalars(tmp_path):
    d = {}
    apply_override(d, "eval.video=false")
    apply_override(d, "eval.episodes=3")
    apply_override(d, "env.speed=1.5")
    apply_override(d, "name=abc")
    assert d == {"eval": {"video": False, "episodes": 3}, "env": {"speed": 1.5}, "name": "abc"}
    with pytest.raises(ConfigError):
        apply_override(d, "novalue")


def test_paths_relative_to_yaml(tmp_path):
    exp = load_experiment(QUICK)
    assert exp.track.map == (ROOT / "assets" / "tracks" / "skir" / "skir_map.yaml").resolve()


def test_eval_writes_results_and_is_deterministic(tmp_path):
    for run in ("a", "b"):
        path = write(tmp_path, {**base(tmp_path), "output": str(tmp_path / run),
                                "obstacles": {"layout": "random", "count": 2},
                                "eval": {"episodes": 3, "video": True, "save_steps": True, "progress_bar": False}})
        assert main([str(path)]) == 0
    a, b = tmp_path / "a", tmp_path / "b"
    assert (a / "episodes.csv").read_bytes() == (b / "episodes.csv").read_bytes()
    df = pd.read_csv(a / "episodes.csv")
    for col in ["episode", "seed", "track", "controller", "agent", "obstacles", "lap_completed", "collided",
                "lap_time_s", "progress", "mean_cte_m", "max_cte_m", "mean_abs_offset_m", "min_clearance_m", "steps"]:
        assert col in df.columns
    assert len(df) == 3 and (df.obstacles == "random2").all()
    cfg = yaml.safe_load((a / "config.yaml").read_text())
    assert cfg["env"]["planner_hz"] == 10 and cfg["controller"]["lookahead"] == 0.8
    assert (a / "episode_000.mp4").stat().st_size > 1000
    assert len(list((a / "frames").glob("*.png"))) == 3
    steps = load_steps(a / "steps" / "000.npz")
    assert len(steps) == df.steps[0] and steps.frames[0]["modified_path"].shape == (10, 2)


def test_eval_obstacles_replace_the_training_layouts_in_every_eval_set(tmp_path):
    """Train-time obstacles `none`, eval.obstacles 3 random boxes: the eval episodes (main set and an
    eval.tracks set) have 3 boxes each, and equal the episodes of a run whose obstacles are 3 boxes."""
    skir = ROOT / "assets" / "tracks" / "skir"
    track = {"map": str(skir / "skir_map.yaml"), "raceline": str(skir / "skir_raceline.csv")}
    three = {"layout": "random", "count": 3}
    ev = {"episodes": 2, "video": False, "progress_bar": False, "tracks": {"again": track}}
    a = write(tmp_path, {**base(tmp_path), "output": str(tmp_path / "a"), "eval": {**ev, "obstacles": three}}, "a.yaml")
    b = write(tmp_path, {**base(tmp_path), "output": str(tmp_path / "b"), "obstacles": three, "eval": ev}, "b.yaml")
    assert main([str(a)]) == 0 and main([str(b)]) == 0
    for sub in ("", "eval_again"):
        rows = pd.read_csv(tmp_path / "a" / sub / "episodes.csv")
        assert (rows.obstacles == "random3").all()
        assert (tmp_path / "a" / sub / "episodes.csv").read_bytes() == (tmp_path / "b" / sub / "episodes.csv").read_bytes()


def test_offline_render_matches_live(tmp_path):
    import cv2

    from pwl.app.media.render import main as render_main

    path = write(tmp_path, {**base(tmp_path), "obstacles": {"layout": "2obs"},
                            "eval": {"episodes": 1, "video": True, "save_steps": True, "frames": 2,
                                     "progress_bar": False}})
    assert main([str(path)]) == 0
    out = tmp_path / "out"
    assert render_main([str(out)]) == 0
    live = sorted((out / "frames").glob("*.png"))
    offline = sorted((out / "render" / "frames").glob("*.png"))
    assert [p.name for p in live] == [p.name for p in offline] and live
    for a, b in zip(live, offline):
        assert (cv2.imread(str(a)) == cv2.imread(str(b))).all()


def test_sweep_runs_every_variant_and_validates_all_first(tmp_path, capsys):
    d = {**base(tmp_path), "sweep": {"controller.name": ["pure_pursuit", "stanley"], "env.speed": [1.5, 2.0]},
         "eval": {"episodes": 1, "video": False, "progress_bar": False}}
    assert main([str(write(tmp_path, d))]) == 0
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == ["pure_pursuit_1.5", "pure_pursuit_2.0", "stanley_1.5",
                                                     "stanley_2.0"]
    cfg = yaml.safe_load((out / "stanley_1.5" / "config.yaml").read_text())
    assert cfg["controller"]["name"] == "stanley" and cfg["env"]["speed"] == 1.5
    bad = {**d, "output": str(tmp_path / "bad"), "sweep": {"controller.name": ["pure_pursuit", "nope"]}}
    assert main([str(write(tmp_path, bad, "bad.yaml"))]) == 2
    assert "sweep nope" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_set_paths_are_relative_to_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    exp = load_experiment(QUICK, ["output=here/out", "eval.episodes=2"])
    assert exp.output == (tmp_path / "here" / "out").resolve()
    assert exp.eval.episodes == 2 and exp.eval.video is True  # the rest of the section is kept


# ------------------------------------------------------------------------------- no leaks, one speed

def test_resets_do_not_leak_obstacle_shapes():
    import gc
    import weakref

    from envs.path_env import PathPlanningEnv

    env = PathPlanningEnv({"obstacles": {"layout": "random", "count": 4}})
    env.reset(seed=0)
    space = env.world.space
    n_space, n_static = len(space.shapes), len(space.static_body.shapes)
    first = [weakref.ref(s) for s in env.world.obstacle_shapes]
    assert len(first) == 4
    for seed in range(1, 1001):
        env.reset(seed=seed)
        assert len(space.shapes) == n_space and len(space.static_body.shapes) == n_static
    gc.collect()
    assert all(r() is None for r in first)  # the first layout's shapes are gone, not just detached
    fixed = PathPlanningEnv({"obstacles": {"layout": "4obs"}})
    fixed.reset(seed=0)
    shapes = list(fixed.world.obstacle_shapes)
    for seed in range(1, 50):
        fixed.reset(seed=seed)
    assert fixed.world.obstacle_shapes == shapes  # a fixed layout keeps its shapes


@pytest.mark.parametrize("controller, env_speed, drives", [
    ({"name": "pure_pursuit"}, 3.0, 3.0),
    ({"name": "stanley"}, 1.5, 1.5),
    ({"name": "lqr"}, 2.5, 2.5),
    ({"name": "mpc"}, 3.0, 3.0),
    ({"name": "pure_pursuit", "speed": 1.5}, 3.0, 1.5),  # its own speed, set explicitly, wins
])
def test_the_car_drives_env_speed_and_the_time_limit_follows(controller, env_speed, drives):
    import numpy as np

    from envs.path_env import PathPlanningEnv

    env = PathPlanningEnv({"env": {"speed": env_speed, "random_start": False, "start_speed": drives},
                           "controller": controller})
    assert env.time_limit == pytest.approx(2.0 * env.ref.length / drives + 10.0)
    env.reset(seed=0)
    speeds = []
    for _ in range(30):
        env.step(np.zeros(env.action_space.shape))
        speeds.append(env.model.v)
    assert np.mean(speeds[10:]) == pytest.approx(drives, abs=0.05)


def test_a_results_config_yaml_runs_again(tmp_path):
    """config.yaml (fully resolved, with pwl_version) is itself a valid experiment file."""
    first = tmp_path / "first"
    assert main([str(ROOT / "assets" / "experiments" / "quickstart.yaml"), "--set", f"output={first}",
                 "--set", "eval.episodes=1", "--set", "eval.video=false"]) == 0
    again = tmp_path / "again"
    assert main([str(first / "config.yaml"), "--set", f"output={again}"]) == 0
    assert (again / "episodes.csv").read_text() == (first / "episodes.csv").read_text()


def test_set_track_to_a_pool_replaces_the_files_single_track():
    """`--set track=[folder]` on a file with map/raceline drives the pool (they exclude each other)."""
    heldout = ROOT / "assets" / "tracks" / "heldout"
    exp = load_experiment(ROOT / "assets" / "experiments" / "quickstart.yaml", [f"track=[{heldout}]"])
    assert exp.track.map is None and [str(p) for p in exp.track.pool] == [str(heldout)]


def test_set_one_pool_key_merges_into_the_files_pool():
    """`--set track.generate.min_radius=2.5` on a pool file keeps its pool, generate seed and weights;
    `--set track.map=...` on it drives that map alone."""
    exp = load_experiment(ROOT / "assets" / "experiments" / "nudge_tracks.yaml",
                          ["track.generate.min_radius=2.5", "track.weights.skir=16"])
    assert [p.name for p in map(Path, exp.track.pool)] == ["skir"]
    assert (exp.track.generate.seed, exp.track.generate.count, exp.track.generate.min_radius) == (100, 16, 2.5)
    assert exp.track.weights == {"skir": 16}
    heldout = ROOT / "assets" / "tracks" / "heldout"
    exp = load_experiment(ROOT / "assets" / "experiments" / "nudge_tracks.yaml",
                          [f"track.map={heldout / 'heldout_map.yaml'}", f"track.raceline={heldout / 'heldout_raceline.csv'}"])
    assert exp.track.pool in (None, []) and exp.track.generate is None and Path(exp.track.map).name == "heldout_map.yaml"


def test_set_an_empty_section_clears_the_files():
    """`--set eval.tracks={}` evaluates on the training track only (was: merged into the file's, a no-op)."""
    f = ROOT / "assets" / "experiments" / "nudge_tracks.yaml"
    assert load_experiment(f).eval.tracks
    assert not load_experiment(f, ["eval.tracks={}"]).eval.tracks


def test_resolved_config_with_path_params_is_plain_yaml(tmp_path):
    """Stage params that are paths (train.bc.dataset, train.ppo.bc_dataset) are written as strings."""
    from pwl.app.pipeline.execute import resolved_config
    from pwl.app.pipeline.stages import RunContext as Ctx

    data = base(tmp_path, stages=["bc", "ppo", "eval"],
                train={"bc": {"dataset": "d.npz"}, "ppo": {"bc_coef": 1.0, "bc_dataset": "e.npz"}})
    exp = validate(data)
    text = yaml.safe_dump(resolved_config(exp, Ctx(out_dir=tmp_path)))
    again = yaml.safe_load(text)["train"]
    assert again["bc"]["dataset"] == "d.npz" and again["ppo"]["bc_dataset"] == "e.npz"


def test_every_shipped_experiment_validates():
    """Every file in assets/experiments parses and validates (sweeps expanded): a recipe added or edited by hand
    cannot ship with a key or value the runner would refuse."""
    from pwl.app.pipeline.config import load_experiments

    after = {"bc_pp_1m_heldout.yaml"}  # evaluates the policy bc_pp_1m.yaml writes: validated once that exists
    files = sorted(p for p in (ROOT / "assets" / "experiments").glob("*.yaml") if p.name not in after)
    assert len(files) >= 25
    for path in files:
        assert load_experiments(path), path
