"""Analysis with pandas: many result folders -> one DataFrame of episodes -> a per-run summary.

    python -m pwl.analysis results/* [--csv out.csv] [--markdown out.md]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd
import yaml

# Config values that tell runs apart, as `column: (section, key)`.
CONFIG_COLUMNS = {
    "run": ("name",),
    "cfg_seed": ("seed",),
    "cfg_track": ("track", "name"),
    "cfg_layout": ("obstacles", "layout"),
    "cfg_predict_time": ("env", "predict_time"),
    "cfg_speed": ("env", "speed"),
    "cfg_planner_hz": ("env", "planner_hz"),
    "cfg_controller": ("controller", "name"),
    "cfg_agent": ("agent", "name"),
}


def _get(cfg: dict, keys: tuple[str, ...]):
    node = cfg
    for k in keys:
        if not isinstance(node, dict) or k not in node:
            return None
        node = node[k]
    return node


def load(*paths: str | Path) -> pd.DataFrame:
    """The episodes of every given result folder (those with an episodes.csv), with config columns."""
    frames = []
    for p in paths:
        p = Path(p)
        csv = p / "episodes.csv"
        if not csv.is_file():
            continue
        df = pd.read_csv(csv)
        cfg_path = p / "config.yaml"
        cfg = yaml.safe_load(cfg_path.read_text()) if cfg_path.is_file() else {}
        for col, keys in CONFIG_COLUMNS.items():
            df[col] = _get(cfg, keys)
        df["run"] = df["run"].fillna(p.name) if "run" in df else p.name
        df["path"] = str(p)
        frames.append(df)
    if not frames:
        raise FileNotFoundError("no results folder with an episodes.csv among: " + ", ".join(map(str, paths)))
    return pd.concat(frames, ignore_index=True)


def summary(df: pd.DataFrame) -> pd.DataFrame:
    """One row per run: episodes, lap rate, collision rate, mean/max CTE, lap time, |offset|."""
    g = df.groupby("run", sort=False)
    out = pd.DataFrame({
        "track": g["track"].first(),
        "controller": g["controller"].first(),
        "agent": g["agent"].first(),
        "obstacles": g["obstacles"].first(),
        "episodes": g.size(),
        "lap_rate": g["lap_completed"].mean(),
        "collision_rate": g["collided"].mean(),
        "mean_cte_m": g["mean_cte_m"].mean(),
        "max_cte_m": g["max_cte_m"].max(),
        "lap_time_s": g["lap_time_s"].mean(),
        "mean_abs_offset_m": g["mean_abs_offset_m"].mean(),
    })
    return out.reset_index()


def to_markdown(table: pd.DataFrame) -> str:
    """A GitHub Markdown table (floats to 4 significant digits), without extra dependencies."""
    def cell(v) -> str:
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(table.columns) + " |", "|" + "---|" * len(table.columns)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in table.itertuples(index=False)]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pwl.analysis", description="Per-run summary of result folders.")
    parser.add_argument("runs", nargs="+", type=Path, help="results/<name> folders")
    parser.add_argument("--csv", type=Path, help="also write the summary as CSV")
    parser.add_argument("--markdown", type=Path, help="also write the summary as a Markdown table")
    args = parser.parse_args(argv)
    try:
        table = summary(load(*args.runs))
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(table.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    if args.csv:
        table.to_csv(args.csv, index=False)
    if args.markdown:
        args.markdown.write_text(to_markdown(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
