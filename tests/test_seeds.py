"""Seeds a user can trust: each run seed evaluates its own episodes, runs of one group that share
episodes are named, the summaries keep one meaning per metric name, and groups are told apart by
what decides their episodes, never by an output setting."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from pwl.app.results.analysis import (METRICS, OPTIONAL_COLUMNS, SUMMARY_COLUMNS, load, main as analysis_main, seed_groups,
                              seed_statistics, shared_episodes, summary, to_markdown)
from pwl.app.pipeline.config import EVAL_SEED_LIMIT, MAX_EPISODES, SEED_LIMIT, load_experiments, validate
from pwl.app.results.report import main as report_main
from pwl.app.pipeline.run import main as run_main

ROOT = Path(__file__).resolve().parent.parent
SKIR = ROOT / "assets" / "tracks" / "skir"
pytestmark = pytest.mark.usefixtures("fresh_log_handler")  # the warning goes to stderr (no stdout handler)


# ---- 1. eval seed streams ------------------------------------------------------------------------------

def exp(**data):
    base = {"name": "s", "track": {"map": str(SKIR / "skir_map.yaml"), "raceline": str(SKIR / "skir_raceline.csv")}}
    return validate({**base, **data})


def eval_seeds(e) -> range:
    return range(e.eval_seed0, e.eval_seed0 + e.eval.episodes)


def test_default_eval_streams_are_disjoint_across_run_seeds_and_seed_0_keeps_its_episodes():
    assert exp().eval_seed0 == 1_000_000  # seed 0: 1,000,000 + k, as before
    assert exp(seed=3).eval_seed0 == 4_000_000  # 1,000,000 x (seed + 1)
    assert exp(seed=3, eval={"seed": 17}).eval_seed0 == 17  # an explicit eval.seed is the first episode's
    top = SEED_LIMIT - 2 * MAX_EPISODES - 1  # the largest run seed allowed
    for s in (0, 1, 2, 999, 10**6, top - 1):
        a, b = eval_seeds(exp(seed=s, eval={"episodes": MAX_EPISODES})), eval_seeds(exp(seed=s + 1))
        assert a.stop <= b.start  # at the episode cap the stream of s ends where s + 1's begins
        # never a seed of the run's training: PPO's envs seed + i, BC's closed-loop eval seed + 500,000 + k,
        # DAgger's generator seed + 700,000, all below seed + 1,000,000 (for < 300,000 envs or episodes)
        assert a.start >= s + 1_000_000
    assert eval_seeds(exp(seed=top, eval={"episodes": MAX_EPISODES})).stop <= EVAL_SEED_LIMIT


def test_the_largest_run_seed_evaluates_and_records_its_seed_exactly(tmp_path):
    top = SEED_LIMIT - 2 * MAX_EPISODES - 1
    data = {"name": "top", "seed": top, "output": str(tmp_path / "top"), "env": {"time_limit_s": 0.3},
            "track": {"map": str(SKIR / "skir_map.yaml"), "raceline": str(SKIR / "skir_raceline.csv")},
            "eval": {"episodes": 2, "video": False, "progress_bar": False}}
    (tmp_path / "top.yaml").write_text(yaml.safe_dump(data))
    assert run_main([str(tmp_path / "top.yaml")]) == 0
    seeds = pd.read_csv(tmp_path / "top" / "episodes.csv")["seed"]
    assert seeds.dtype == np.int64 and list(seeds) == [1_000_000 * (top + 1), 1_000_000 * (top + 1) + 1]


def test_a_5_seed_quickstart_sweep_evaluates_5_x_episodes_distinct_episodes(tmp_path, capsys, caplog):
    """The acceptance: seeds_quickstart.yaml (a sweep of seed over 5 values) gives 20 distinct (track,
    seed) episodes for 4 episodes a run (it gave 8 with seed + 1,000,000 + k), and the analysis says nothing
    about shared episodes."""
    sweep_file = ROOT / "assets" / "experiments" / "seeds_quickstart.yaml"
    sets = [f"output={tmp_path / 'sq'}", "eval.video=false", "eval.progress_bar=false", "env.time_limit_s=1"]
    exps = load_experiments(sweep_file, sets)
    assert sorted(e.seed for e in exps) == [0, 1, 2, 3, 4]
    assert run_main([str(sweep_file), *[a for s in sets for a in ("--set", s)], "--workers", "1"]) == 0
    df = load(tmp_path / "sq")
    episodes = exps[0].eval.episodes
    assert len(df) == 5 * episodes and len(df[["track", "seed"]].drop_duplicates()) == 5 * episodes
    assert shared_episodes(df, seed_groups(tmp_path / "sq")) == []
    capsys.readouterr()
    caplog.clear()
    assert analysis_main([str(tmp_path / "sq"), "--resamples", "100"]) == 0
    out = capsys.readouterr()
    assert "warning" not in out.err + out.out and warnings_of(caplog) == []


# ---- hand-made result folders ----------------------------------------------------------------------------

def fake_run(folder: Path, seed: int, seeds=None, track="skir", cfg=None, **columns) -> Path:
    """A run folder: config.yaml (`cfg` merged in) and an episodes.csv of len(seeds) episodes with the
    given eval seeds (default 1,000,000 x (seed + 1) + k) and extra columns."""
    seeds = list(seeds if seeds is not None else [1_000_000 * (seed + 1) + k for k in range(3)])
    folder.mkdir(parents=True)
    config = {"name": f"exp-{folder.name}", "seed": seed, "output": str(folder), "env": {"speed": 2.0},
              "controller": {"name": "pure_pursuit"}, "eval": {"episodes": len(seeds)}}
    for key, value in (cfg or {}).items():
        config[key] = {**config[key], **value} if isinstance(value, dict) and isinstance(config.get(key), dict) \
            else value
    (folder / "config.yaml").write_text(yaml.safe_dump(config))
    n = len(seeds)
    base = {"episode": range(n), "seed": seeds, "track": track, "controller": "pure_pursuit", "agent": "zero",
            "obstacles": "none", "lap_completed": True, "collided": False, "lap_time_s": 15.0,
            "mean_cte_m": [0.01 * (k + 1) for k in range(n)], "max_cte_m": [0.05 * (k + 1) for k in range(n)],
            "mean_abs_offset_m": 0.0, "return": 1.0}
    pd.DataFrame({**base, **columns}).to_csv(folder / "episodes.csv", index=False)
    return folder


def warnings_of(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "pwl" and r.levelname == "WARNING"]


def test_runs_of_a_group_sharing_episodes_are_named_in_one_warning_line(tmp_path, caplog):
    sweep = tmp_path / "sweep"
    a = fake_run(sweep / "a", 0, seeds=[1_000_000, 1_000_001, 1_000_002])
    b = fake_run(sweep / "b", 1, seeds=[1_000_001, 1_000_002, 1_000_003])  # the old seed + 1,000,000 + k
    c = fake_run(sweep / "c", 2, seeds=[1_000_003, 1_000_004, 1_000_005])
    d = fake_run(sweep / "d", 3, seeds=[1_000_000, 1_000_001, 1_000_002], track="other")  # same seeds, other track
    shared = shared_episodes(load(sweep), seed_groups(sweep))
    assert {(x, y): n for _, x, y, n in shared} == {(str(a), str(b)): 2, (str(b), str(c)): 1}
    for tool in (analysis_main, report_main):
        caplog.clear()
        assert tool([str(sweep), "--resamples", "100"]) == 0
        lines = warnings_of(caplog)
        assert len(lines) == 1 and "\n" not in lines[0], lines
        assert f"{a} and {b} (2 shared)" in lines[0] and f"{b} and {c} (1 shared)" in lines[0] and str(d) not in lines[0]
    assert "Warning:</b> runs of one group evaluated the same episodes" in (sweep / "report.html").read_text()
    # the command, as a user runs it: that one line on stderr
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "pwl.analysis", str(sweep), "--resamples", "100"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and len(done.stderr.splitlines()) == 1, done.stderr
    assert done.stderr.startswith("warning: runs of one group") and f"{a} and {b} (2 shared)" in done.stderr


def test_disjoint_episodes_or_other_groups_give_no_warning(tmp_path, capsys, caplog):
    sweep = tmp_path / "sweep"
    for s in range(3):
        fake_run(sweep / f"pp{s}", s)  # the default streams: disjoint
    # another group (controller) evaluating the same seeds as pp0: comparing on common episodes is fine
    fake_run(sweep / "st0", 0, cfg={"controller": {"name": "stanley"}})
    assert len(seed_groups(sweep)) == 2 and shared_episodes(load(sweep), seed_groups(sweep)) == []
    for tool in (analysis_main, report_main):
        capsys.readouterr()
        caplog.clear()
        assert tool([str(sweep), "--resamples", "100"]) == 0
        assert capsys.readouterr().err == "" and warnings_of(caplog) == []
    assert "Warning:" not in (sweep / "report.html").read_text()


# ---- 2. the summaries' columns and names ----------------------------------------------------------------

OPPONENT_SOURCES = ("overtakes", "opponent_collisions", "time_behind_s", "min_opponent_clearance_m")


def test_summary_extremes_are_extremes_and_the_seed_statistics_say_they_are_means(tmp_path):
    sweep = tmp_path / "sweep"
    clear = {0: [0.30, 0.10, 0.20], 1: [0.05, 0.40, 0.25]}
    wall = {0: [0.5, 0.6, 0.7], 1: [0.2, 0.9, 0.8]}
    accel = {0: [1.0, 3.0, 2.0], 1: [4.0, 1.5, 2.5]}
    for s in (0, 1):
        fake_run(sweep / str(s), s, min_clearance_m=clear[s], min_wall_clearance_m=wall[s],
                 max_lat_accel_mps2=accel[s])
    table = summary(load(sweep)).set_index("run")
    # every column, the new ones too; the opponents' only for runs with opponent cars (none here)
    assert list(table.columns) == [c for c, (src, _) in SUMMARY_COLUMNS.items() if src not in OPPONENT_SOURCES]
    for s in (0, 1):
        row = table.loc[f"exp-{s}"]
        assert row["max_cte_m"] == max(0.05 * (k + 1) for k in range(3)) and row["mean_cte_m"] == pytest.approx(0.02)
        assert (row["min_clearance_m"], row["min_wall_clearance_m"], row["max_lat_accel_mps2"]) == \
            (min(clear[s]), min(wall[s]), max(accel[s]))
    st = seed_statistics(sweep, n_resamples=200).set_index("metric")
    assert "max_cte_m" not in st.index and "min_clearance_m" not in st.index  # never under the table's name
    assert st.loc["max_cte_m (mean of episode maxima)", "mean"] == pytest.approx(0.10)  # (0.05 + 0.10 + 0.15) / 3
    assert st.loc["min_clearance_m (mean of episode minima)", "mean"] == pytest.approx(
        np.mean([np.mean(clear[0]), np.mean(clear[1])]))
    assert st.loc["min_wall_clearance_m (mean of episode minima)", "mean"] == pytest.approx(
        np.mean([np.mean(wall[0]), np.mean(wall[1])]))
    assert st.loc["max_lat_accel_mps2 (mean of episode maxima)", "mean"] == pytest.approx(
        np.mean([np.mean(accel[0]), np.mean(accel[1])]))
    assert st.loc["mean_cte_m", "mean"] == pytest.approx(0.02)  # a mean stays under its own name
    assert len(st) == len(METRICS) - 2  # all but overtake_rate and opponent_collision_rate


def test_new_columns_of_some_runs_are_dashes_for_the_others(tmp_path, capsys):
    new = fake_run(tmp_path / "new", 0, min_clearance_m=[0.2, 0.3, 0.1], min_wall_clearance_m=[0.4, 0.5, 0.6],
                   max_lat_accel_mps2=[2.0, 2.5, 3.0])
    old = fake_run(tmp_path / "old", 1)  # an older episodes.csv: none of the three columns
    table = summary(load(new, old)).set_index("run")
    assert table.loc["exp-new", "min_wall_clearance_m"] == 0.4 and table.loc["exp-new", "max_lat_accel_mps2"] == 3.0
    assert table.loc["exp-old", ["min_clearance_m", "min_wall_clearance_m", "max_lat_accel_mps2"]].isna().all()
    assert "| exp-old | skir |" in to_markdown(table.reset_index()) and " - | - | - |" in to_markdown(table.reset_index())
    assert list(summary(load(old)).columns) == ["run"] + [c for c, (src, _) in SUMMARY_COLUMNS.items()
                                                          if c not in OPTIONAL_COLUMNS and src not in OPTIONAL_COLUMNS]
    capsys.readouterr()
    assert analysis_main([str(new), str(old), "--resamples", "100"]) == 0
    printed = capsys.readouterr().out.splitlines()
    old_row = next(line for line in printed if line.startswith("exp-old")).split()
    assert old_row[-3:] == ["-", "-", "-"]
    st = seed_statistics(new, old, n_resamples=100).set_index("metric")  # one group: the seeds differ
    assert st.loc["max_lat_accel_mps2 (mean of episode maxima)", "runs"] == 1  # the old run has none
    assert st.loc["max_cte_m (mean of episode maxima)", "runs"] == 2


def test_columns_option_chooses_the_summary_and_refuses_unknown_names(tmp_path, capsys):
    run = fake_run(tmp_path / "r", 0, min_clearance_m=[0.2, 0.3, 0.1])
    out = tmp_path / "s.csv"
    assert analysis_main([str(run), "--columns", "max_cte_m, min_clearance_m,episodes", "--csv", str(out),
                          "--resamples", "100"]) == 0
    table = pd.read_csv(out)
    assert list(table.columns) == ["run", "max_cte_m", "min_clearance_m", "episodes"]
    assert table.loc[0, "min_clearance_m"] == 0.1 and table.loc[0, "episodes"] == 3
    # a column no run has is shown, empty
    assert analysis_main([str(run), "--columns", "max_lat_accel_mps2", "--csv", str(out), "--resamples", "100"]) == 0
    assert pd.read_csv(out)["max_lat_accel_mps2"].isna().all()
    page = tmp_path / "p.html"
    assert report_main([str(run), "--columns", "lap_rate,min_clearance_m", "-o", str(page), "--resamples", "100"]) == 0
    assert "<th>min_clearance_m</th>" in page.read_text() and "<th>mean_abs_offset_m</th>" not in page.read_text()
    for tool, target in ((analysis_main, ["--csv", str(tmp_path / "x.csv")]), (report_main, ["-o", str(tmp_path / "x.html")])):
        capsys.readouterr()
        assert tool([str(run), "--columns", "lap_rate,min_clerance_m", *target]) == 2
        err = capsys.readouterr().err
        assert len(err.splitlines()) == 1 and "Traceback" not in err, err
        assert "'min_clerance_m'" in err and "known: run, track" in err and "max_lat_accel_mps2" in err
        assert not (tmp_path / "x.csv").exists() and not (tmp_path / "x.html").exists()


# ---- 3. group labels: output-only settings neither split nor label groups -------------------------------

def test_groups_are_labelled_by_what_decides_the_episodes_not_by_output_settings(tmp_path):
    root = tmp_path / "cmp"
    boxes = {"obstacles": {"layout": "random", "count": 3}, "eval": {"save_steps": True, "video": True, "fps": 30}}
    for s in range(3):  # a box sweep, recorded; one seed also with other output settings
        extra = {"eval": {**boxes["eval"], "video": s != 1, "progress_bar": s == 2, "frames": s, "ppm": 20 + s,
                          "view": "follow", "video_episodes": s, "max_frame": [640, 480]},
                 "train": {"ppo": {"log": ["csv"] + ["tensorboard"] * s, "progress_bar": bool(s)}}}
        fake_run(root / f"box{s}", s, cfg={**boxes, **extra})
    for s in range(2):  # obstacle-free, not recorded
        fake_run(root / f"free{s}", s, cfg={"obstacles": {"layout": "none", "count": 3},
                                            "eval": {"save_steps": False, "video": False},
                                            "train": {"ppo": {"log": ["csv"], "progress_bar": True}}})
    groups = seed_groups(root)
    assert [sorted(p.name for p in runs) for runs in groups.values()] == [["box0", "box1", "box2"], ["free0", "free1"]]
    assert list(groups) == ["obstacles.layout=random", "obstacles.layout=none"]
    # a setting that changes the episodes still splits a group (log_std_init is no log setting)
    fake_run(root / "box_std", 3, cfg={**boxes, "train": {"ppo": {"log_std_init": -1.0}}})
    labels = list(seed_groups(root))
    assert len(labels) == 3 and all("eval." not in label for label in labels), labels
    assert any("log_std_init" in label for label in labels), labels


def test_overtake_rate_is_overtakes_per_opponent_caught_over_the_runs_episodes(tmp_path):
    a = fake_run(tmp_path / "a", 0, overtakes=[1, 0, 2], opponents_caught=[1, 1, 2], opponent_collisions=[0, 1, 0],
                 time_behind_s=[1.0, 2.0, 3.0], min_opponent_clearance_m=[0.3, 0.0, 0.2])
    b = fake_run(tmp_path / "b", 1, overtakes=[0, 0, 0], opponents_caught=[0, 0, 0], opponent_collisions=[0, 0, 0],
                 time_behind_s=[0.0, 0.0, 0.0], min_opponent_clearance_m=[1.0, 1.1, 1.2])
    table = summary(load(a, b)).set_index("run")
    assert table.loc["exp-a", "overtake_rate"] == pytest.approx(3 / 4)  # not the mean of per-episode rates
    assert np.isnan(table.loc["exp-b", "overtake_rate"])  # none caught: no rate
    assert table.loc["exp-a", "opponent_collision_rate"] == pytest.approx(1 / 3)
    assert table.loc["exp-a", "time_behind_s"] == pytest.approx(2.0)
    assert table.loc["exp-a", "min_opponent_clearance_m"] == 0.0
    st = seed_statistics(a, n_resamples=100).set_index("metric")
    assert st.loc["overtake_rate", "mean"] == pytest.approx(3 / 4)
