"""What a new user reaches for: a downloaded track folder with their own raceline, `pwl.tracks check`
saying which line it checked, a run.log for a single run, progress bars only on a terminal."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import yaml

from pwl.app.pipeline.run import main as run_main
from pwl.app.pipeline.tracks import main as tracks_main

ROOT = Path(__file__).resolve().parent.parent
SKIR = ROOT / "assets" / "tracks" / "skir"

pytestmark = pytest.mark.usefixtures("fresh_log_handler")


def experiment(tmp_path: Path, track: dict, name: str = "use") -> Path:
    data = {"name": name, "output": str(tmp_path / name), "track": track, "obstacles": {"layout": "none"},
            "env": {"time_limit_s": 1.0}, "eval": {"episodes": 1, "video": False, "progress_bar": False}}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_a_folder_with_ones_own_raceline(tmp_path):
    own = SKIR / "skir_centerline.csv"
    assert run_main([str(experiment(tmp_path, {"folder": str(SKIR), "raceline": str(own)}))]) == 0
    cfg = yaml.safe_load((tmp_path / "use" / "config.yaml").read_text())
    assert cfg["track"]["map"] == str(SKIR / "skir_map.yaml") and cfg["track"]["raceline"] == str(own)
    assert cfg["track"]["name"] == "skir"
    # the same as naming the map and the line by hand
    assert run_main([str(experiment(tmp_path, {"map": str(SKIR / "skir_map.yaml"), "raceline": str(own),
                                               "name": "skir"}, name="byhand"))]) == 0
    a, b = (pd.read_csv(tmp_path / n / "episodes.csv") for n in ("use", "byhand"))
    pd.testing.assert_frame_equal(a, b)


def test_a_folder_alone_drives_its_own_line(tmp_path):
    assert run_main([str(experiment(tmp_path, {"folder": str(SKIR)}))]) == 0
    cfg = yaml.safe_load((tmp_path / "use" / "config.yaml").read_text())
    assert cfg["track"]["raceline"] == str(SKIR / "skir_raceline.csv")


@pytest.mark.parametrize("track, expect", [
    ({"folder": "/no/such/folder"}, "track.folder: track folder not found"),
    ({"folder": str(SKIR), "map": str(SKIR / "skir_map.yaml")}, "track.folder gives the map"),
])
def test_bad_folders_are_one_line(tmp_path, capsys, track, expect):
    assert run_main([str(experiment(tmp_path, track))]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and expect in err, err


def test_tracks_check_names_the_line(capsys):
    assert tracks_main(["check", str(SKIR)]) == 0
    assert f"line {SKIR / 'skir_raceline.csv'}" in capsys.readouterr().out
    own = SKIR / "skir_centerline.csv"
    assert tracks_main(["check", str(SKIR), "--raceline", str(own)]) == 0
    assert f"line {own}" in capsys.readouterr().out


def test_tracks_check_with_a_raceline_takes_one_folder(capsys):
    assert tracks_main(["check", str(SKIR), str(SKIR), "--raceline", str(SKIR / "skir_raceline.csv")]) == 2
    assert "give one folder" in capsys.readouterr().err


def test_a_single_run_writes_run_log(tmp_path):
    path = experiment(tmp_path, {"folder": str(SKIR)})
    assert run_main([str(path)]) == 0
    assert run_main([str(path)]) == 0  # a second run appends
    text = (tmp_path / "use" / "run.log").read_text()
    assert text.count("[use] finished in") == 2 and text[:4].isdigit()


def test_progress_bars_stay_out_of_pipes(tmp_path):
    """The ppo and eval progress bars on, but stderr is a pipe: no carriage-return states in it."""
    path = experiment(tmp_path, {"folder": str(SKIR)})
    data = yaml.safe_load(path.read_text())
    data["eval"].update(progress_bar=True, episodes=2)
    data.update(stages=["ppo", "eval"], agent={"name": "ppo"},
                train={"ppo": {"total_steps": 128, "num_envs": 2, "num_steps": 32, "update_epochs": 1, "hidden": 16,
                               "layers": 1, "obs_norm_steps": 0, "progress_bar": True}})
    path.write_text(yaml.safe_dump(data))
    proc = subprocess.run([sys.executable, "-m", "pwl.run", str(path)], cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "\r" not in proc.stderr and "it/s" not in proc.stderr and "ep/s" not in proc.stderr
    assert "step/s" not in proc.stderr
