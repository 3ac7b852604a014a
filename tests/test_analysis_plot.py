"""pandas summary over result folders, and the figure CLIs."""
from pathlib import Path

import pandas as pd
import yaml

from pwl.app.analysis import load, main as analysis_main, summary
from pwl.app.plot import main as plot_main
from pwl.app.run import main as run_main

ROOT = Path(__file__).resolve().parent.parent


def run(tmp_path, name, **eval_):
    exp = {"name": name, "output": str(tmp_path / name), "obstacles": {"layout": "4obs" if name == "obs" else "none"},
           "eval": {"episodes": 4, "video": False, "save_steps": True, "progress_bar": False, **eval_}}
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(exp))
    assert run_main([str(p)]) == 0
    return tmp_path / name


def test_load_and_summary(tmp_path, capsys):
    a, b = run(tmp_path, "free"), run(tmp_path, "obs")
    df = load(a, b)
    assert len(df) == 8 and {"run", "cfg_layout", "cfg_controller", "cfg_predict_time"} <= set(df.columns)
    s = summary(df).set_index("run")
    raw_a = pd.read_csv(a / "episodes.csv")
    assert s.loc["free", "lap_rate"] == raw_a.lap_completed.mean()
    assert abs(s.loc["free", "mean_cte_m"] - raw_a.mean_cte_m.mean()) < 1e-15
    assert s.loc["obs", "collision_rate"] > 0.5
    assert analysis_main([str(a), str(b), "--csv", str(tmp_path / "s.csv"), "--markdown", str(tmp_path / "s.md")]) == 0
    assert "| run |" in (tmp_path / "s.md").read_text()
    assert len(pd.read_csv(tmp_path / "s.csv")) == 2
    assert analysis_main([str(tmp_path / "nothing")]) == 2


def test_snapshot_figure(tmp_path):
    a = run(tmp_path, "obs")
    out = tmp_path / "snap.png"
    assert plot_main(["snapshots", str(a), "-o", str(out), "--steps", "5", "10"]) == 0
    assert out.stat().st_size > 10_000
    assert plot_main(["curves", str(a), "-o", str(tmp_path / "c.png")]) == 2  # no train.csv: clear error
