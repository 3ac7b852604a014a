"""A corpus of bad inputs: each one is exit 2, one short line on stderr, no traceback, nothing written.

Classes: non-finite numbers, booleans for numbers, out-of-range values, bad obstacle files, bad map
yamls, infeasible random layouts, a locked or unusable output folder (bad checkpoints:
test_bad_checkpoints.py). Plus what a run leaves behind: lock, temp files, file modes.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pwl.app.pipeline.run import main
from pwl.core.results import RunLock, atomic_write_bytes

from refusals import ROOT, SKIR, assert_refused, experiment

pytestmark = pytest.mark.usefixtures("fresh_log_handler")


# ------------------------------------------------------------------------------------------ numbers

@pytest.mark.parametrize("override, expect", [
    ("env.predict_time=.inf", "env.predict_time"),
    ("env.speed=.inf", "env.speed"),
    ("env.speed=.nan", "env.speed"),
    ("controller.speed=.nan", "controller.speed"),
    ("env.max_offset=.inf", "env.max_offset"),
    ("env.reward.survival=.nan", "env.reward.survival"),
    ("obstacles.size=-.inf", "obstacles.size"),
    ("eval.ppm=.nan", "eval.ppm"),
    ("controller.lookahead=.inf", "controller.lookahead"),
    ("track.weights.skir=-1", "track.weights.skir"),
    ("track.weights.skir=.nan", "track.weights.skir"),
    ("env.vehicle.lf=.nan", "env.vehicle.lf"),
    ("env.laps=true", "env.laps"),
    ("env.horizon=true", "env.horizon"),
    ("eval.episodes=true", "eval.episodes"),
    ("seed=false", "seed"),
    ("eval.video=1", "eval.video"),
    ("eval.deterministic=yes-please", "eval.deterministic"),
    ("controller.lookahead=true", "controller.lookahead"),
    ("eval.seed=-1", "eval.seed"),
    ("eval.seed=9007199254740992", "eval.seed"),  # 2**53
    ("seed=-5", "seed"),
    ("eval.episodes=1000000000", "eval.episodes"),
    ("env.lidar_beams=1000000000", "env.lidar_beams"),
    ("env.dt=1e-9", "env.dt"),
    ("env.speed=50", "speed 50.0 exceeds vehicle.v_max"),
    ("env.speed=0", "env.speed"),
    ("controller.speed=-1", "controller.speed"),
    ("env.time_limit_s=1e300", "env.time_limit_s"),
    ("name=" + "n" * 300, "name"),
    ("name=a\tb", "name"),
])
def test_bad_values_are_refused_in_one_line(tmp_path, capsys, override, expect):
    assert_refused(capsys, experiment(tmp_path), override, expect=expect)


def test_eval_seeds_stay_below_2_53(tmp_path, capsys):
    # 2**53 - 500 + 1000 episodes: the last seeds would not be exact as floats (tests/test_seeds.py: the
    # default stream of the largest run seed stays below)
    assert_refused(capsys, experiment(tmp_path), "eval.seed=9007199254740492", "eval.episodes=1000",
                   expect="below 2**53")


@pytest.mark.parametrize("overrides, expect", [
    (["opponents.count=50"], "opponents: count: every count must be in 0..20"),
    (["opponents.speed={ratio: [0.5, 0.6], mps: [1, 2]}"], "needs exactly one of ratio, mps"),
    (["opponents.speed.ratio=[0.7, 0.5]"], "opponents.speed: ratio: [lo, hi]"),
    (["opponents.gap_m=[5, 2]"], "gap_m: [lo, hi] needs lo <= hi"),
    (["opponents.count=1", "opponents.line=lane", "opponents.lane_offset_m=1.2"], "runs into a wall"),
    (["opponents.count=1", "opponents.behaviour=ram"], "opponents.behaviour"),
    (["env.action=offsets_speed", "controller.speed=1.5"], "fixes the speed that env.action offsets_speed decides"),
    (["env.min_speed_ratio=0.5"], "min_speed_ratio 0.5 is only read by action: offsets_speed"),
])
def test_opponent_options_are_refused_in_one_line(tmp_path, capsys, overrides, expect):
    assert_refused(capsys, experiment(tmp_path), *overrides, expect=expect)


@pytest.mark.parametrize("overrides, expect", [
    (["train.bc.weight.kind=sideways"], "train.bc.weight.kind"),
    (["train.dagger.weight.gain=-1"], "train.dagger.weight.gain"),
    (["train.bc.weight.threshold_m=0"], "train.bc.weight.threshold_m"),
    (["env.lidar_history=3"], "lidar_history 3 is only read by the observation component lidar_history"),
    (["env.observation=[lidar_history]", "env.lidar_history=0"], "env.lidar_history"),
    (["obstacles.occluded_share=2"], "obstacles.occluded_share"),
    (["obstacles.occluded_share=0.3"], "occluded_share 0.3 is only read by layout 'random'"),
    (["train.collect.occluded_share=0.5"], "train.collect.occluded_share 0.5 needs obstacles.layout: random"),
    (["train.dagger.occluded_share=-0.1"], "train.dagger.occluded_share"),
])
def test_imitation_options_are_refused_in_one_line(tmp_path, capsys, overrides, expect):
    path = experiment(tmp_path, stages=["collect", "bc", "dagger"], train={"collect": {"expert": "lattice"}},
                      env={"observation": ["lidar", "horizon_path"]})
    assert_refused(capsys, path, *overrides, expect=expect)


def test_replan_weights_need_the_episode_steps_of_the_dataset(tmp_path, capsys):
    """A data set collected before collect recorded episode_step: refused before anything is written."""
    import numpy as np

    from agents.bc import load_dataset, save_dataset

    demos = tmp_path / "demos.npz"
    path = experiment(tmp_path, stages=["collect"], train={"collect": {"steps": 20, "expert": "lattice"}},
                      env={"observation": ["lidar", "horizon_path"]}, output=str(tmp_path / "first"))
    assert main([str(path)]) == 0
    data, meta = load_dataset(tmp_path / "first" / "demos.npz")
    save_dataset(demos, {k: v for k, v in data.items() if k != "episode_step"}, meta)
    capsys.readouterr()
    path = experiment(tmp_path, stages=["bc"], env={"observation": ["lidar", "horizon_path"]},
                      train={"bc": {"dataset": str(demos), "target": "expert", "weight": {"kind": "replan"}}})
    assert_refused(capsys, path, expect="has no episode steps")
    assert np.load(demos)["obs"].shape[0] == 20


@pytest.mark.parametrize("stage", ["bc", "dagger"])
def test_slow_weights_need_a_speed_entry(tmp_path, capsys, stage):
    """train.<stage>.weight kind slow without env.action offsets_speed: refused before anything is written."""
    path = experiment(tmp_path, stages=["collect", "bc", "dagger"],
                      train={"collect": {"expert": "lattice"}, stage: {"weight": {"kind": "slow"}}},
                      env={"observation": ["lidar", "horizon_path"]})
    assert_refused(capsys, path, expect=f"train.{stage}.weight kind slow")


def test_mpc_weights_must_be_finite(tmp_path, capsys):
    path = experiment(tmp_path, controller={"name": "mpc", "Q": [1.0, float("nan"), 1.0, 1.0]})
    assert_refused(capsys, path, expect="Q")


def test_empty_experiment_file_is_an_error(tmp_path, capsys):
    path = tmp_path / "empty.yaml"
    path.write_text("# nothing here\n")
    assert_refused(capsys, path, out=Path("results") / "empty", expect="empty")


def test_unknown_set_key_is_an_error(tmp_path, capsys):
    assert_refused(capsys, experiment(tmp_path), "env.bogus=1", expect="env.bogus: unknown key")


# ------------------------------------------------------------------------------------ obstacle files

@pytest.mark.parametrize("text, expect", [
    ("size: [0.35, 0.35]\nlayouts:\n  a:\n    - [1.0, 2.0, 3.0]\n", "layouts.a"),
    ("size: -0.35\nlayouts:\n  a:\n    - [1.0, 2.0]\n", "size"),
    ("size: [0.3, .inf]\nlayouts:\n  a:\n    - [1.0, 2.0]\n", "size"),
    ("size: 0.35\nlayouts:\n  a:\n    - [1.0, 2.0\n  b: [", "line"),
    ("- just a list\n", "expected a mapping"),
    ("layouts:\n  a:\n    - [one, two]\n", "layouts.a"),
    ("layouts:\n  a:\n    - [1.0, .nan]\n", "layouts.a"),
    ("layouts:\n  a:\n    - [true, 2.0]\n", "layouts.a"),
    ("layouts:\n  a: [[1, 2]]\nsizes: 3\n", "unknown key"),
    ("layouts:\n  a: [[3.83, 6.33], [316, 340]]\n", "layouts.a: box 1 at (316.00, 340.00) is off skir's map"),  # pixels
    ("layouts:\n  a: [[-11.9, -10.6]]\n", "lies wholly inside a wall of skir"),  # the map's corner, outside the track
])
def test_bad_obstacle_files_name_the_file(tmp_path, capsys, text, expect):
    obstacles = tmp_path / "obstacles.yaml"
    obstacles.write_text(text)
    err = assert_refused(capsys, experiment(tmp_path, obstacles={"layout": "a", "file": str(obstacles)}),
                         expect=expect)
    assert "obstacles.yaml" in err


def test_obstacle_yaml_syntax_error_names_the_line(tmp_path, capsys):
    obstacles = tmp_path / "obstacles.yaml"
    obstacles.write_text("size: 0.35\nlayouts:\n  a: [[1, 2]\n  b: {\n")
    err = assert_refused(capsys, experiment(tmp_path, obstacles={"layout": "a", "file": str(obstacles)}))
    assert f"{obstacles}: line" in err


def test_infeasible_random_layout_is_found_before_running(tmp_path, capsys):
    path = experiment(tmp_path, obstacles={"layout": "random", "count": 200, "min_spacing_m": 3.0})
    assert_refused(capsys, path, expect="cannot place 200 obstacles")
    path = experiment(tmp_path, eval={"obstacles": {"layout": "random", "count": 200, "min_spacing_m": 3.0}})
    assert_refused(capsys, path, expect="cannot place 200 obstacles")


# ----------------------------------------------------------------------------------------- map yamls

@pytest.mark.parametrize("fields, expect", [
    ({"origin": 5}, "origin"),
    ({"origin": [0.0, "x", 0.0]}, "origin"),
    ({"origin": [0.0, 0.0, 0.0, 0.0, 1.0]}, "origin"),
    ({"image": None}, "image"),
    ({"image": "nothere.pgm"}, "image"),
    ({"resolution": "abc"}, "resolution"),
    ({"resolution": -0.05}, "resolution"),
    ({"resolution": float("inf")}, "resolution"),
    ({"negate": 2}, "negate"),
    ({"occupied_thresh": 3.0}, "occupied_thresh"),
    ({"resolution": None, "_drop": "resolution"}, "missing key 'resolution'"),
])
def test_bad_map_yamls_name_the_file_and_key(tmp_path, capsys, fields, expect):
    meta = yaml.safe_load((SKIR / "skir_map.yaml").read_text())
    meta["image"] = str(SKIR / meta["image"])
    meta.update(fields)
    meta.pop(fields.get("_drop", "_drop"), None)
    meta.pop("_drop", None)
    map_yaml = tmp_path / "bad_map.yaml"
    map_yaml.write_text(yaml.safe_dump(meta))
    err = assert_refused(capsys, experiment(tmp_path, track={"map": str(map_yaml)}), expect=expect)
    assert "bad_map.yaml" in err


def test_map_image_that_is_not_an_image(tmp_path, capsys):
    (tmp_path / "junk.pgm").write_bytes(b"not an image at all")
    map_yaml = tmp_path / "bad_map.yaml"
    map_yaml.write_text("image: junk.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    assert_refused(capsys, experiment(tmp_path, track={"map": str(map_yaml)}), expect="image")


def test_map_yaml_syntax_error_names_the_line(tmp_path, capsys):
    map_yaml = tmp_path / "bad_map.yaml"
    map_yaml.write_text("image: skir.pgm\nresolution: [0.05\norigin: [0, 0, 0]\n")
    assert_refused(capsys, experiment(tmp_path, track={"map": str(map_yaml)}), expect="bad_map.yaml: line")


# ------------------------------------------------------------------------------------ output folders

def test_a_locked_folder_is_refused_and_left_intact(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "episodes.csv").write_text("first run's results\n")
    with RunLock(out):
        code = main([str(experiment(tmp_path))])
        err = capsys.readouterr().err
        assert code == 2 and "in use by pid" in err and str(os.getpid()) in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in out.iterdir()) == ["episodes.csv"]  # nothing written, lock gone
    assert (out / "episodes.csv").read_text() == "first run's results\n"


def test_a_second_process_is_refused_while_a_run_holds_the_folder(tmp_path):
    out = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom pwl.core.results import RunLock\n"
                               f"lock = RunLock({str(out)!r}).acquire()\nprint('locked', flush=True)\n"
                               "time.sleep(60)"], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert holder.stdout.readline().strip() == "locked"
        proc = subprocess.run([sys.executable, "-m", "pwl.run", str(experiment(tmp_path))], capture_output=True,
                              text=True, cwd=ROOT)
        assert proc.returncode == 2 and f"pid {holder.pid}" in proc.stderr and "Traceback" not in proc.stderr
        assert sorted(p.name for p in out.iterdir()) == [".lock"]
    finally:
        holder.kill()
        holder.wait()
    # The holder was killed: its lock is stale and the next run takes it over.
    proc = subprocess.run([sys.executable, "-m", "pwl.run", str(experiment(tmp_path))], capture_output=True,
                          text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert f"stale lock of a run that is gone (pid {holder.pid}" in proc.stdout
    assert (out / "episodes.csv").is_file() and not (out / ".lock").exists()


@pytest.mark.parametrize("where", ["file", "proc", "long"])
def test_unusable_output_folders(tmp_path, capsys, where):
    if where == "file":
        (tmp_path / "afile").write_text("x")
        out = tmp_path / "afile" / "out"
    elif where == "proc":
        out = Path("/proc/pwl-cannot-write-here")
    else:
        out = tmp_path / ("x" * 250)
    assert_refused(capsys, experiment(tmp_path), f"output={out}", out=out, expect="error")


def test_two_sweep_variants_into_one_folder(tmp_path, capsys):
    path = experiment(tmp_path, sweep={"env.speed": [1.5, 1.5]})
    assert_refused(capsys, path, expect="same folder")


def test_temp_files_are_cleaned_and_modes_follow_the_umask(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    orphan = out / ".policy.pt.12345.deadbeef.tmp"  # left by a write killed mid-way
    orphan.write_bytes(b"half a checkpoint")
    old = os.umask(0o022)
    try:
        assert main([str(experiment(tmp_path))]) == 0
        atomic_write_bytes(out / "policy.pt", b"weights")
    finally:
        os.umask(old)
    assert not orphan.exists()
    assert (out / "config.yaml").stat().st_mode & 0o777 == 0o644
    assert (out / "policy.pt").stat().st_mode & 0o777 == 0o644
    assert (out / "episodes.csv").stat().st_mode & 0o777 == 0o644


def test_a_failed_atomic_write_leaves_no_temp_file(tmp_path):
    with pytest.raises(TypeError):
        atomic_write_bytes(tmp_path / "x.pt", object())  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []


def test_debug_shows_the_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pwl.run", str(experiment(tmp_path)), "--set", "env.laps=true",
                           "--debug"], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode != 0 and "Traceback" in proc.stderr


@pytest.mark.parametrize("tool", ["render", "analysis", "plot"])
def test_other_tools_report_bad_folders_in_one_line(tmp_path, tool):
    bad = tmp_path / "notarun"
    bad.mkdir()
    (bad / "episodes.csv").write_bytes(b"\xff\xfe\x00garbage")
    args = {"render": [str(bad)], "analysis": [str(bad)], "plot": ["snapshots", str(bad)]}[tool]
    proc = subprocess.run([sys.executable, "-m", f"pwl.{tool}", *args], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("sections, expect", [
    ({"stages": ["eval", "eval"]}, "stages: eval listed twice"),
    ({"eval": {"tracks": {"a/b": {"pool": [str(ROOT / "assets" / "tracks" / "heldout")]}}}}, "'a/b' is no usable name"),
    ({"eval": {"tracks": {"": {"pool": [str(ROOT / "assets" / "tracks" / "heldout")]}}}}, "'' is no usable name"),
    ({"agent": {"name": "lattice", "checkpoint": str(SKIR / "skir_map.yaml")}}, "agent 'lattice' loads no checkpoint"),
    ({"agent": {"name": "zero", "checkpoint": str(SKIR / "skir_map.yaml")}}, "agent 'zero' loads no checkpoint"),
    ({"agent": {"name": "zero", "init": str(SKIR / "skir_map.yaml")}}, "agent.init: only stage ppo starts from it"),
    ({"agent": {"name": "lattice", "swerve_lat_accel_mps2": 3.0}}, "needs a speed entry in the action"),
    ({"env": {"planner_hz": 0.5, "time_limit_s": 0.5}}, "shorter than a planning period"),
    ({"env": {"predict_time": 20.0, "time_limit_s": 0.5}}, "longer than half the 31.0 m lap"),  # skir at 2 m/s
    ({"eval": {"tracks": {"h": {"pool": [str(ROOT / "assets" / "tracks" / "heldout")]}}, "obstacles": {"layout": "2obs"},
               "episodes": 1, "video": False, "progress_bar": False}},
     "obstacles.layout needs obstacles.file"),  # the held-out track has no obstacles.yaml: refused before eval
])
def test_settings_that_would_be_ignored_or_fail_late_are_refused(tmp_path, capsys, sections, expect):
    assert_refused(capsys, experiment(tmp_path, **sections), expect=expect)


def test_a_planners_refusal_comes_before_any_stage_runs(tmp_path, capsys):
    """The dagger expert's option that its env cannot carry: refused at validation, not after collect and bc
    have run for minutes (the run's folder would not show it: a run only moves into place when it completes)."""
    train = {"collect": {"steps": 20, "expert": "lattice"}, "bc": {"samples": 100, "target": "expert"},
             "dagger": {"rounds": 1, "steps": 10, "samples": 100, "expert_params": {"swerve_lat_accel_mps2": 3.0}}}
    assert_refused(capsys, experiment(tmp_path, stages=["collect", "bc", "dagger"], train=train),
                   expect="needs a speed entry in the action")
    assert main([str(experiment(tmp_path, stages=["collect", "bc", "dagger"], train=train))]) == 2
    assert "stage collect" not in capsys.readouterr().out


def test_a_late_error_does_not_touch_an_earlier_run(tmp_path, capsys):
    """An eval track set that cannot take the eval obstacles is refused in prepare(): the earlier
    run's files in the same folder stay as they were (the eval used to run, then fail)."""
    path = experiment(tmp_path)
    assert main([str(path)]) == 0
    before = {p: p.read_bytes() for p in (tmp_path / "out").rglob("*") if p.is_file() and p.name != ".lock"}
    bad = experiment(tmp_path, eval={"tracks": {"h": {"pool": [str(ROOT / "assets" / "tracks" / "heldout")]}},
                                     "obstacles": {"layout": "2obs"}, "episodes": 1, "video": False,
                                     "progress_bar": False})
    capsys.readouterr()
    assert main([str(bad)]) == 2
    assert {p: p.read_bytes() for p in (tmp_path / "out").rglob("*") if p.is_file() and p.name != ".lock"} == before


def test_sweeping_output_or_name_is_refused(tmp_path, capsys):
    for key in ("output", "name"):
        path = experiment(tmp_path)
        data = yaml.safe_load(path.read_text())
        data["sweep"] = {key: ["a", "b"]}
        path.write_text(yaml.safe_dump(data))
        assert_refused(capsys, path, expect=f"sweep: {key} cannot be swept")


def test_no_stages_is_refused(tmp_path, capsys):
    assert_refused(capsys, experiment(tmp_path, stages=[]), expect="stages: empty, nothing to run")


@pytest.mark.parametrize("override", ["output=~no-such-user-pwl/x", "track.map=~no-such-user-pwl/m.yaml",
                                      "track.pool=[~no-such-user-pwl/a]", "obstacles.file=~no-such-user-pwl/o.yaml"])
def test_a_home_of_no_user_is_a_config_error(tmp_path, capsys, override):
    assert_refused(capsys, experiment(tmp_path), override, expect="cannot expand '~'")


@pytest.mark.parametrize("module, args", [
    ("pwl.app.pipeline.run", ["exp.yaml", "--bogus"]),
    ("pwl.app.pipeline.run", ["exp.yaml", "--workers", "0"]),
    ("pwl.app.pipeline.tracks", ["generate", "out", "--count", "abc"]),
    ("pwl.app.results.report", ["folder", "--resamples", "x"]),
    ("pwl.raceline.cli", []),
    ("pwl.app.results.analysis", ["--no-such-flag"]),
])
def test_usage_errors_are_one_line(capsys, module, args):
    import importlib

    with pytest.raises(SystemExit) as e:
        importlib.import_module(module).main(args)
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.strip().splitlines()) == 1 and "--help" in err, err


# ----------------------------------------------------------------------------- property-based test

BAD = st.sampled_from([float("nan"), float("inf"), -float("inf"), True, False, "x", -1, 0, 1e12, None, [1]])


def pick(valid, invalid=BAD):
    """Mostly valid (1 in 12 draws invalid): most examples run, each key is still often bad."""
    return st.integers(0, 11).flatmap(lambda i: invalid if i == 0 else valid)


SCHEMA = {
    "seed": pick(st.integers(0, 1000), st.sampled_from([-1, 2**31, True, 1.5])),
    "name": pick(st.sampled_from(["ok", "ünï", "a-b_c"]), st.sampled_from(["", "a/b", ".hidden", "x" * 200, "t\tb"])),
    "env.speed": pick(st.floats(0.5, 4.0)),
    "env.horizon": pick(st.integers(2, 30), st.sampled_from([1, 3000, True, 2.5])),
    "env.lidar_beams": pick(st.integers(1, 300), st.sampled_from([0, 10**6, True])),
    "env.lidar_fov_deg": pick(st.floats(10.0, 360.0), st.sampled_from([361.0, float("nan"), True])),
    "env.lidar_range": pick(st.floats(1.0, 50.0)),
    "env.lidar_offset": pick(st.floats(-0.3, 0.5)),
    "env.predict_time": pick(st.floats(0.2, 3.0)),
    "env.max_offset": pick(st.floats(0.1, 2.0)),
    "env.planner_hz": pick(st.sampled_from([10, 5, 20, 4]), st.sampled_from([3, 0, float("nan"), True])),
    "env.laps": pick(st.integers(1, 2), st.sampled_from([0, True, 1.5])),
    "env.time_limit_s": pick(st.sampled_from([0.3, 0.5])),
    "env.start_speed": pick(st.floats(0.0, 3.0)),
    "env.random_start": pick(st.booleans(), st.sampled_from([1, "yes", None])),
    "env.reward.collision": pick(st.floats(0.0, 2000.0)),
    "env.vehicle.width": pick(st.floats(0.1, 0.5)),
    "obstacles.layout": pick(st.sampled_from(["none", "random", "2obs", "4obs"]), st.sampled_from(["bogus", 3])),
    "obstacles.count": pick(st.integers(1, 6), st.sampled_from([-1, 500, True])),
    "obstacles.size": pick(st.floats(0.1, 0.6)),
    "obstacles.min_spacing_m": pick(st.floats(0.5, 5.0)),
    "controller.name": pick(st.sampled_from(["pure_pursuit", "stanley", "lqr", "mpc"]), st.just("nope")),
    "controller.speed": pick(st.floats(0.5, 4.0)),
    "eval.seed": pick(st.one_of(st.none(), st.integers(0, 10**6)), st.sampled_from([-1, 2**53, True])),
    "eval.deterministic": pick(st.booleans(), st.sampled_from([0, "no"])),
}
FINITE_COLUMNS = ["progress", "mean_cte_m", "max_cte_m", "mean_abs_offset_m", "steps", "sim_time_s", "return"]


def nested(flat: dict) -> dict:
    out: dict = {}
    for key, value in flat.items():
        node = out
        *parents, last = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    return out


# PWL_HYPOTHESIS_EXAMPLES=500 for a deeper search than the suite's 30 (a few seconds).
@settings(max_examples=int(os.environ.get("PWL_HYPOTHESIS_EXAMPLES", 30)), deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.fixed_dictionaries({}, optional=SCHEMA))
def test_any_config_is_refused_in_one_line_or_runs_finite(flat):
    import contextlib
    import io
    import tempfile

    import pandas as pd

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base = {"name": "prop", "output": str(tmp / "out"), "env": {"time_limit_s": 0.3},
                "eval": {"episodes": 1, "video": False, "progress_bar": False}}
        data = nested(flat)
        for section, value in data.items():
            base[section] = {**base[section], **value} if isinstance(value, dict) and isinstance(
                base.get(section), dict) else value
        path = tmp / "exp.yaml"
        path.write_text(yaml.safe_dump(base, allow_unicode=True))
        err, out = io.StringIO(), io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            code = main([str(path)])
        err_text = err.getvalue()
        assert "Traceback" not in err_text
        if code == 2:
            assert len(err_text.strip().splitlines()) == 1, err_text
            assert not (tmp / "out").exists()
        else:
            assert code == 0, err_text
            df = pd.read_csv(tmp / "out" / "episodes.csv")
            assert len(df) == 1
            for col in FINITE_COLUMNS:
                assert math.isfinite(float(df[col][0])), (col, df[col][0])


@pytest.mark.parametrize("ppo, expect", [
    ({"matmul_precision": "fp8"}, "train.ppo.matmul_precision"),
    ({"groups": 0}, "train.ppo.groups"),
])
def test_bad_ppo_speed_settings_are_refused_before_training(tmp_path, capsys, ppo, expect):
    path = experiment(tmp_path, stages=["ppo"], agent={"name": "ppo"}, train={"ppo": ppo})
    assert_refused(capsys, path, expect=expect)


@pytest.mark.parametrize("stages, train, expect", [
    (["collect"], {"collect": {"streams": 0}}, "train.collect.streams"),
    (["collect"], {"collect": {"streams": "two"}}, "train.collect.streams"),
    (["collect"], {"collect": {"steps": 10, "streams": 11}}, "must not exceed steps"),
    (["collect", "bc", "dagger"], {"collect": {"expert": "lattice"}, "dagger": {"streams": 0}}, "train.dagger.streams"),
])
def test_bad_stream_counts_are_refused_before_anything_runs(tmp_path, capsys, stages, train, expect):
    path = experiment(tmp_path, stages=stages, agent={"name": "ppo"}, train=train)
    assert_refused(capsys, path, expect=expect)


@pytest.mark.parametrize("section, value", [
    ("eval", {"obstacles": {"count": 3}}),  # eval.obstacles replaces obstacles: no layout = none, no boxes
    ("obstacles", {"layout": "4obs", "count": 2}),
])
def test_an_obstacle_count_without_the_random_layout_is_refused(tmp_path, capsys, section, value):
    path = experiment(tmp_path, **{section: value})
    assert_refused(capsys, path, expect="set layout: random too")
