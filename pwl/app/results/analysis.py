"""Analysis with pandas: many result folders -> one DataFrame of episodes -> a per-run summary,
and seed statistics over runs that differ only by their seed.

    python -m pwl.analysis results/* [--csv out.csv] [--markdown out.md] [--columns lap_rate,max_cte_m]
    python -m pwl.analysis results/<sweep> [--stats-csv stats.csv] [--stats-markdown stats.md]

A folder without an episodes.csv stands for its sub-folders (a sweep). Runs whose resolved
config.yaml are equal once `seed`, `name`, `output` and the output-only settings (OUTPUT_KEYS,
OUTPUT_NAMES) are removed form a group; per group and metric (each run's mean over its episodes; a
per-episode maximum or minimum is labelled as such, STAT_LABELS) the table gives the mean and the
interquartile mean (IQM, the mean of the middle 50 % of runs) with 95 % percentile bootstrap
confidence intervals, resampling the runs within each group (rliable's stratified bootstrap, Agarwal
et al. 2021; `scipy.stats.bootstrap`). Runs of a group that evaluated the same episodes are named in
a warning (docs/design.md §5).
"""
from __future__ import annotations

import inspect
import json
import logging
import sys
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from pwl.app.pipeline.errors import error_types, report
from pwl.app.results.steps import read_run_config
from pwl.app.results.tables import numbers, read_episodes, read_train, to_markdown
from pwl.core.cli import Parser
from pwl.core.outputs import check_distinct, check_output_file, write_outputs
from pwl.core.results import PARTIAL_HELP, check_complete

# Config values that tell runs apart, as `column: dotted config key`.
CONFIG_COLUMNS = {
    "run": "name",
    "cfg_seed": "seed",
    "cfg_track": "track.name",
    "cfg_layout": "obstacles.layout",
    "cfg_predict_time": "env.predict_time",
    "cfg_speed": "env.speed",
    "cfg_planner_hz": "env.planner_hz",
    "cfg_controller": "controller.name",
    "cfg_agent": "agent.name",
}


def _get(cfg: dict, key: str):
    node = cfg
    for k in key.split("."):
        if not isinstance(node, dict) or k not in node:
            return None
        node = node[k]
    return node


def _config(run: Path) -> dict:
    """The run's config.yaml (`read_run_config`), or {} if it has none."""
    return read_run_config(run) if (run / "config.yaml").is_file() else {}


def load(*paths: str | Path) -> pd.DataFrame:
    """The episodes of every given result folder (those with an episodes.csv), with config columns."""
    frames = []
    for p in run_folders(*paths):
        if not (p / "episodes.csv").is_file():
            continue
        df = read_episodes(p)
        cfg = _config(p)
        for col, key in CONFIG_COLUMNS.items():
            df[col] = _get(cfg, key)
        df["run"] = df["run"].fillna(p.name) if "run" in df else p.name
        df["path"] = str(p)
        frames.append(df)
    if not frames:
        raise FileNotFoundError("no results folder with an episodes.csv among: " + ", ".join(map(str, paths)))
    return _distinct_runs(pd.concat(frames, ignore_index=True))


def _distinct_runs(df: pd.DataFrame) -> pd.DataFrame:
    """`run` (the config's name) made unique per folder: two folders of one YAML run with other
    `--set` values share a name, and the per-run table would average them into one row. Such
    names get the folder appended, `name (folder)`, or its path where folder names repeat too."""
    paths = df.groupby("run", sort=False)["path"].unique()
    shared = {run: list(p) for run, p in paths.items() if len(p) > 1}
    if not shared:
        return df
    label = {}
    for run, folders in shared.items():
        names = [Path(f).name for f in folders]
        for f, name in zip(folders, names):
            label[f] = f"{run} ({name if names.count(name) == 1 else f})"
    df = df.copy()
    df["run"] = [label.get(p, r) for p, r in zip(df["path"], df["run"])]
    return df


# The per-run table: column -> (episodes.csv column, how the run's episodes are combined). A `max_*`
# column is the largest over the run's episodes, a `min_*` the smallest, the rest the mean (lap time:
# over completed laps). The seed statistics combine each run's episodes by their mean instead, and say
# so in the metric's label (`STAT_LABELS`).
SUMMARY_COLUMNS = {
    "track": ("track", "first"),
    "controller": ("controller", "first"),
    "agent": ("agent", "first"),
    "obstacles": ("obstacles", "first"),
    "episodes": (None, "size"),  # the run's number of episodes
    "lap_rate": ("lap_completed", "mean"),
    "collision_rate": ("collided", "mean"),
    "mean_cte_m": ("mean_cte_m", "mean"),
    "max_cte_m": ("max_cte_m", "max"),
    "lap_time_s": ("lap_time_s", "mean"),
    "mean_abs_offset_m": ("mean_abs_offset_m", "mean"),
    "min_clearance_m": ("min_clearance_m", "min"),  # to the boxes (empty without boxes)
    "min_wall_clearance_m": ("min_wall_clearance_m", "min"),
    "max_lat_accel_mps2": ("max_lat_accel_mps2", "max"),
    "overtake_rate": ("overtakes", "per_caught"),  # opponent cars: overtakes / opponents caught, all episodes
    "opponent_collision_rate": ("opponent_collisions", "mean"),
    "time_behind_s": ("time_behind_s", "mean"),
    "min_opponent_clearance_m": ("min_opponent_clearance_m", "min"),
}
# Episode columns (and the per-run metrics of the last ones) an older run or one without opponents may lack: in
# the default table when some run has them, a run without them shows NaN ('-' in the printed, Markdown and HTML).
OPTIONAL_COLUMNS = ("min_clearance_m", "min_wall_clearance_m", "max_lat_accel_mps2", "overtakes", "opponent_collisions",
                    "time_behind_s", "min_opponent_clearance_m", "overtake_rate", "opponent_collision_rate")


def summary_columns(columns: str | list[str] | None, df: pd.DataFrame | None = None) -> list[str]:
    """The per-run table's columns: `run`, then `columns` (a list, or a comma-separated string, as
    `--columns`) in the order given; by default every column of SUMMARY_COLUMNS, the OPTIONAL_COLUMNS
    only when `df` has them. An unknown name is a ValueError naming the known ones."""
    if columns is None:
        return ["run"] + [c for c, (src, _) in SUMMARY_COLUMNS.items()
                          if (c not in OPTIONAL_COLUMNS and src not in OPTIONAL_COLUMNS) or df is None
                          or src in df.columns]
    names = [c.strip() for c in columns.split(",")] if isinstance(columns, str) else list(columns)
    known = ["run", *SUMMARY_COLUMNS]
    bad = [c for c in names if c not in known]
    if bad or not names:
        what = f"unknown column {bad[0]!r}" if bad else "no column given"
        raise ValueError(f"--columns: {what}; known: {', '.join(known)}")
    return ["run"] + [c for c in dict.fromkeys(names) if c != "run"]


def _overtake_rate(g) -> pd.Series:
    """Per group of episodes: overtakes / opponents caught, over all of them (NaN where none was caught)."""
    return (g["overtakes"].sum() / g["opponents_caught"].sum().replace(0, np.nan)).astype(float)


def _numeric(df: pd.DataFrame, col: str) -> None:
    """A ValueError naming a run whose `col` holds something else than numbers (an optional column
    `read_episodes` does not check)."""
    if col in df.columns and (not pd.api.types.is_numeric_dtype(df[col]) or pd.api.types.is_bool_dtype(df[col])):
        bad = pd.to_numeric(df[col], errors="coerce").isna() & df[col].notna()
        path = df.loc[bad, "path"].iloc[0] if bad.any() and "path" in df.columns else "a run"
        raise ValueError(f"{Path(path) / 'episodes.csv'}: damaged (a row has a non-numeric {col})")


def summary(df: pd.DataFrame, columns: str | list[str] | None = None) -> pd.DataFrame:
    """One row per run (`summary_columns`): episodes, lap rate, collision rate, mean CTE, the largest
    CTE of any episode, lap time, |offset|, the smallest box / wall clearance and the largest lateral
    acceleration of any episode (SUMMARY_COLUMNS)."""
    cols = summary_columns(columns, df)
    g = df.groupby("run", sort=False)
    out = {}
    for col in cols[1:]:
        src, how = SUMMARY_COLUMNS[col]
        if how == "size":
            out[col] = g.size()
        elif how == "per_caught" and src in df.columns:
            _numeric(df, "opponents_caught")
            out[col] = _overtake_rate(g)
        elif src not in df.columns:
            out[col] = pd.Series(np.nan, index=g.size().index)
        else:
            if src in OPTIONAL_COLUMNS:
                _numeric(df, src)
            out[col] = getattr(g[src], how)()
    return pd.DataFrame(out, index=g.size().index).reset_index()[cols]


def unfinished_folders(*paths: str | Path) -> list[Path]:
    """Run folders among `paths` (given, or inside a given sweep) with a config.yaml but neither
    episodes.csv nor train.csv: runs that failed or have not finished, left out of every table."""
    out = []
    for p in map(Path, paths):
        if not p.is_dir():
            continue
        for c in [p, *sorted(q for q in p.iterdir() if q.is_dir())]:
            if (c / "config.yaml").is_file() and not any((c / f).is_file() for f in ("episodes.csv", "train.csv")):
                out.append(c)
    return out


def note_unfinished(*paths: str | Path) -> None:
    """One line on stderr naming the runs left out (`unfinished_folders`), so a seed statistic over
    fewer seeds than run is not read as the whole sweep."""
    left = unfinished_folders(*paths)
    if left:
        names = ", ".join(str(p) for p in left[:5]) + (f", ... ({len(left)} in all)" if len(left) > 5 else "")
        print(f"note: left out {len(left)} run folder(s) with no results (failed or unfinished): {names}",
              file=sys.stderr)


def check_complete_runs(*paths: str | Path) -> None:
    """IncompleteRunError naming the first of `paths` (or of a given sweep's variants) whose run is
    still writing (its .lock is held) or never finished (its INCOMPLETE mark, pwl/app/pipeline/run.py): its
    episodes.csv may hold 2 of 30 episodes and would read as a whole run."""
    for p in map(Path, paths):
        if p.is_dir():
            for folder in [p, *sorted(q for q in p.iterdir() if q.is_dir())]:
                check_complete(folder)


def run_folders(*paths: str | Path) -> list[Path]:
    """The result folders among `paths`: a folder without episodes.csv stands for its sub-folders that
    have one (a sweep, sorted by name)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir() and not (p / "episodes.csv").is_file() and not (p / "train.csv").is_file():
            out += sorted(c for c in p.iterdir() if (c / "episodes.csv").is_file() or (c / "train.csv").is_file())
        else:
            out.append(p)
    return out


RUN_FILES = ("episodes.csv", "train.csv", "config.yaml")  # what a results folder is read by


def input_files(*paths: str | Path) -> dict[str, Path]:
    """The files `pwl.analysis` reads from `paths`, `{description: path}`, for `check_distinct`: the
    episodes.csv, train.csv and config.yaml of every run folder and of every folder given (a sweep).

    The rule is by these names, whether the file exists or not, and not "any file in a run folder":
    an output written as one of them would replace the run's data, or (a missing train.csv, or an
    episodes.csv in a sweep folder) be read as it by the next analysis and turn a sweep into a broken
    run. Any other name is a new file the commands never read, so a summary written into a sweep or
    run folder (`results/sweep/summary.csv`, a report's default `<folder>/report.html`) stays allowed,
    and writing it again on the next call too."""
    out: dict[str, Path] = {}
    for folder in dict.fromkeys([*map(Path, paths), *run_folders(*paths)]):
        for name in RUN_FILES:
            out.setdefault(f"the {name} of {folder}", folder / name)
    return out


# ---- seed statistics ---------------------------------------------------------------------------------

IGNORED_KEYS = ("seed", "name", "output")  # top-level keys that may differ between the runs of one group
# Settings that change only what a run writes, never its episodes: they neither split a group nor label
# one (a box sweep with eval.save_steps beside an obstacle-free run without: groups named by obstacles.*).
OUTPUT_KEYS = ("eval.save_steps", "eval.video", "eval.video_episodes", "eval.frames", "eval.progress_bar",
               "eval.fps", "eval.ppm", "eval.view", "eval.max_frame")
OUTPUT_NAMES = ("progress_bar", "log")  # at any depth: train.ppo.progress_bar, train.ppo.log, ...
# Per-run metrics (the mean over the run's episodes; lap time over completed laps only).
METRICS = ["clean_lap_rate", "collision_rate", "lap_time_s", "mean_cte_m", "max_cte_m", "mean_abs_offset_m",
           "min_clearance_m", "min_wall_clearance_m", "max_lat_accel_mps2", "return", "overtake_rate",
           "opponent_collision_rate"]
# The seed statistics' name of a metric whose per-episode value is an extreme: the statistic is over
# the runs' means of it, not over the runs' extremes (what the per-run table's column of that name is).
STAT_LABELS = {"max_cte_m": "max_cte_m (mean of episode maxima)",
               "min_clearance_m": "min_clearance_m (mean of episode minima)",
               "min_wall_clearance_m": "min_wall_clearance_m (mean of episode minima)",
               "max_lat_accel_mps2": "max_lat_accel_mps2 (mean of episode maxima)"}


def iqm(x, axis=None):
    """Interquartile mean: the mean of the middle 50 % (scipy.stats.trim_mean, 25 % cut on each side),
    as in rliable."""
    return stats.trim_mean(x, 0.25, axis=axis)


def _mean(x, axis=None):
    return np.mean(x, axis=axis)


STATISTICS = {"mean": _mean, "iqm": iqm}
_RNG_KEY = "rng" if "rng" in inspect.signature(stats.bootstrap).parameters else "random_state"  # scipy < 1.15


@contextmanager
def quiet_numerics():
    """No numpy/scipy RuntimeWarning on stderr (invalid value, degrees of freedom <= 0, scipy's
    DegenerateDataWarning) for inputs where one is expected: a group of few runs, all runs equal, an
    infinite value. The result says it instead (NaN or a zero-width interval)."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def bootstrap_ci(values, statistic="iqm", confidence: float = 0.95, n_resamples: int = 9999, seed: int = 0,
                 axis: int = 0) -> tuple:
    """Percentile bootstrap CI of `statistic` ("mean", "iqm" or a function of (x, axis)) over `axis`
    (the runs of one group); NaN for fewer than 2 runs. With 2 runs the resamples take only three
    values, so the interval is about the range of the two (coarse, but not an error); runs all equal
    give a zero-width interval. Seeded: the same input gives the same interval. No RuntimeWarning is
    printed for such degenerate inputs (`quiet_numerics`)."""
    if n_resamples < 2:  # scipy's standard error (ddof=1) needs two; the commands ask for MIN_RESAMPLES
        raise ValueError(f"bootstrap resamples must be at least 2, got {n_resamples}")
    fn = STATISTICS[statistic] if isinstance(statistic, str) else statistic
    x = np.asarray(values, dtype=float)
    if x.shape[axis] < 2:
        nan = np.full(np.delete(x.shape, axis), np.nan) if x.ndim > 1 else np.nan
        return nan, nan
    with quiet_numerics():
        res = stats.bootstrap((x,), fn, n_resamples=n_resamples, confidence_level=confidence, method="percentile",
                              vectorized=True, axis=axis, **{_RNG_KEY: np.random.default_rng(seed)})
    return res.confidence_interval.low, res.confidence_interval.high


def _config_key(run: Path) -> str:
    if not (run / "config.yaml").is_file():
        return f"path:{run}"
    cfg = read_run_config(run)
    return json.dumps(_without_nulls(_what_decides_episodes(cfg)), sort_keys=True, default=str)


def _what_decides_episodes(cfg: dict, prefix: str = "") -> dict:
    """The config without IGNORED_KEYS (top level) and the output-only settings (OUTPUT_KEYS, OUTPUT_NAMES)."""
    out = {}
    for k, v in cfg.items():
        key = f"{prefix}{k}"
        if (not prefix and k in IGNORED_KEYS) or key in OUTPUT_KEYS or k in OUTPUT_NAMES:
            continue
        out[k] = _what_decides_episodes(v, f"{key}.") if isinstance(v, dict) else v
    return out


def _without_nulls(d):
    """A config with its null entries removed: a key an older version did not write equals its null default."""
    if not isinstance(d, dict):
        return d
    return {k: _without_nulls(v) for k, v in d.items() if v is not None}


def _flat(d, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = json.dumps(v, default=str)
    return out


def _common_prefix(names: list[str]) -> str:
    prefix = names[0]
    for n in names[1:]:
        while not n.startswith(prefix):
            prefix = prefix[:-1]
    return prefix.rstrip("-_ ")


def seed_groups(*paths: str | Path) -> dict[str, list[Path]]:
    """Runs that differ only by seed, `{label: [run folders]}` in the order first seen: their configs
    are equal once IGNORED_KEYS (seed, name, output) and the output-only settings (OUTPUT_KEYS,
    OUTPUT_NAMES: video, steps files, progress bars, logs) are left out. The label names the config
    values that tell the groups apart (`controller.name=mpc`), else the runs' common name."""
    groups: dict[str, list[Path]] = {}
    for run in run_folders(*paths):
        groups.setdefault(_config_key(run), []).append(run)
    configs = [json.loads(k) if not k.startswith("path:") else {} for k in groups]
    flats = [_flat(c) for c in configs]
    keys = sorted(set().union(*flats)) if flats else []
    differing = [k for k in keys if len({f.get(k) for f in flats}) > 1]
    # the fewest keys that tell the groups apart, keys set in every group first (controller.name
    # rather than the controller parameters that come with it)
    differing.sort(key=lambda k: (sum(k not in f for f in flats), k))
    chosen: list[str] = []
    for k in differing:
        distinct = len({tuple(f.get(c) for c in chosen) for f in flats})
        if len({tuple(f.get(c) for c in chosen + [k]) for f in flats}) > distinct:
            chosen.append(k)
        if len({tuple(f.get(c) for c in chosen) for f in flats}) == len(flats):
            break
    differing = chosen
    labels = {}
    for key, flat, runs in zip(groups, flats, groups.values()):
        parts = [f"{k}={json.loads(flat[k]) if k in flat else '-'}" for k in differing]
        label = ", ".join(parts) if parts and not key.startswith("path:") else ""
        label = label or _common_prefix([r.name for r in runs] if key.startswith("path:") else
                                        [_run_name(r) for r in runs]) or runs[0].name
        while label in labels:
            label += "'"
        labels[label] = runs
    return labels


def _run_name(run: Path) -> str:
    return str(_config(run).get("name") or run.name)


def run_metrics(df: pd.DataFrame) -> pd.DataFrame:
    """One row per run folder (`path`): the mean of each metric over the run's episodes."""
    opp = {"opponent_collision_rate": df["opponent_collisions"].astype(float)} if "overtakes" in df.columns else {}
    d = df.assign(clean_lap_rate=(df["lap_completed"].astype(bool) & ~df["collided"].astype(bool)).astype(float),
                  collision_rate=df["collided"].astype(float), **opp)
    cols = [m for m in METRICS if m in d.columns]
    for col in OPTIONAL_COLUMNS:
        _numeric(d, col)
    out = d.groupby("path", sort=False)[cols].mean()
    if "overtakes" in d.columns:
        out["overtake_rate"] = _overtake_rate(d.groupby("path", sort=False))
    return out


def shared_episodes(df: pd.DataFrame, groups: dict[str, list[Path]]) -> list[tuple[str, str, str, int]]:
    """`(group, run, other run, episodes in common)` for every two runs of one group (`seed_groups`) that
    evaluated the same episode: the same track and seed (in one group the config is the same, so the
    seed also gives the same start and boxes). Such runs are not independent samples; their spread
    understates the seed-to-seed one. Empty when episodes.csv has no seed column (hand-made folders)."""
    if "seed" not in df.columns:
        return []
    episodes = df[["path", "track", "seed"]].dropna().drop_duplicates()
    out = []
    for label, runs in groups.items():
        members = {str(r) for r in runs}
        mine = episodes[episodes["path"].isin(members)]
        runs_of = mine.groupby(["track", "seed"], sort=False)["path"].apply(list)
        pairs: dict[tuple[str, str], int] = {}
        for paths in runs_of[runs_of.map(len) > 1]:
            for i, a in enumerate(paths):
                for b in paths[i + 1:]:
                    pairs[(a, b)] = pairs.get((a, b), 0) + 1
        out += [(label, a, b, n) for (a, b), n in pairs.items()]
    return out


def warn_shared_episodes(df: pd.DataFrame, groups: dict[str, list[Path]]) -> None:
    """One warning line on the `pwl` log (stderr from the commands) naming the runs of a group that
    share evaluation episodes (`shared_episodes`); nothing when none do."""
    shared = shared_episodes(df, groups)
    if not shared:
        return
    named = [f"{a} and {b} ({n} shared)" for _, a, b, n in shared[:4]]
    more = f", ... ({len(shared)} pairs in all)" if len(shared) > 4 else ""
    logging.getLogger("pwl").warning(
        f"warning: runs of one group evaluated the same episodes (same track and seed), so their seed "
        f"statistics are not over independent runs: {', '.join(named)}{more}; give each run its own eval "
        "seeds (the default eval.seed does)")


def training_metrics(*paths: str | Path, rate: float = 0.9) -> pd.DataFrame:
    """Per run with a PPO train.csv (index `path`): the first step whose rolling training lap rate
    (last 50 episodes) reaches `rate` (NaN if never), whether it did (1/0), and the final rolling rate."""
    from pwl.app.results.plot_ppo import NotAPPOLog, load_train, rolling_lap_rate, steps_to_lap_rate

    rows = {}
    for run in run_folders(*paths):
        if not (run / "train.csv").is_file():
            continue
        try:
            df = load_train(run)
        except NotAPPOLog:  # e.g. a BC-only run's train.csv (a damaged one is an error)
            continue
        steps, roll = steps_to_lap_rate(df, rate), rolling_lap_rate(df).dropna()
        pct = int(round(rate * 100))
        rows[str(run)] = {f"train_steps_to_{pct}pct_laps": steps, f"train_reached_{pct}pct_laps": float(steps == steps),
                          "train_final_lap_rate": float(roll.iloc[-1]) if len(roll) else np.nan}
    return pd.DataFrame.from_dict(rows, orient="index")


def seed_statistics(*paths: str | Path, confidence: float = 0.95, n_resamples: int = 9999,
                    seed: int = 0) -> pd.DataFrame:
    """Per group (`seed_groups`) and metric: runs, mean, IQM and their bootstrap CIs (long format). A
    metric whose episode value is an extreme is named as the mean of those (STAT_LABELS); runs of a
    group that evaluated the same episodes are named in a warning (`warn_shared_episodes`)."""
    episodes = load(*paths)
    groups = seed_groups(*paths)
    warn_shared_episodes(episodes, groups)
    per_run = run_metrics(episodes).join(training_metrics(*paths), how="left")
    rows = []
    for label, runs in groups.items():
        runs = [str(r) for r in runs if str(r) in per_run.index]
        if not runs:
            continue
        for metric in per_run.columns:
            x = per_run.loc[runs, metric].dropna().to_numpy()
            row = {"group": label, "metric": STAT_LABELS.get(metric, metric), "runs": len(x)}
            for name, fn in STATISTICS.items():
                with quiet_numerics():  # e.g. inf - inf in an IQM
                    row[name] = float(fn(x)) if len(x) else np.nan
                lo, hi = bootstrap_ci(x, name, confidence, n_resamples, seed) if len(x) else (np.nan, np.nan)
                row[f"{name}_lo"], row[f"{name}_hi"] = float(lo), float(hi)
            rows.append(row)
    return pd.DataFrame(rows, columns=["group", "metric", "runs", "mean", "mean_lo", "mean_hi", "iqm", "iqm_lo",
                                       "iqm_hi"])


def format_statistics(table: pd.DataFrame) -> pd.DataFrame:
    """`value [lo, hi]` strings for printing."""
    def cell(v, lo, hi) -> str:
        ci = "" if np.isnan(lo) else f" [{lo:.4g}, {hi:.4g}]"
        return "-" if np.isnan(v) else f"{v:.4g}{ci}"

    out = table[["group", "metric", "runs"]].copy()
    for name in STATISTICS:
        out[f"{name} [95% CI]"] = [cell(*r) for r in table[[name, f"{name}_lo", f"{name}_hi"]].to_numpy()]
    return out


def curve_statistics(runs: list[Path], x: str, y: str, statistic: str = "iqm", confidence: float = 0.95,
                     n_resamples: int = 9999, seed: int = 0) -> pd.DataFrame:
    """Training curves of several runs (train.csv) -> columns x, value, lo, hi: `statistic` over the runs
    at each x and its bootstrap CI. Curves logged at different x are interpolated onto the union of
    their x values within the range they share."""
    series = []
    for run in runs:
        df = read_train(run)
        if y not in df.columns or x not in df.columns:
            raise ValueError(f"{run}/train.csv: no column {y if y not in df.columns else x!r}")
        path = Path(run) / "train.csv"
        d = pd.DataFrame({x: numbers(df, x, path), y: numbers(df, y, path)}).dropna().drop_duplicates(x, keep="last")
        series.append(pd.Series(d[y].to_numpy(float), index=d[x].to_numpy(float)))
    wide = pd.concat(series, axis=1).sort_index()
    wide = wide.interpolate(method="index", limit_area="inside").dropna()
    values = wide.to_numpy().T  # (runs, x)
    lo, hi = bootstrap_ci(values, statistic, confidence, n_resamples, seed, axis=0)
    with quiet_numerics():
        value = STATISTICS[statistic](values, axis=0)
    return pd.DataFrame({"x": wide.index, "value": value, "lo": lo, "hi": hi})


# A 95 % percentile interval is the 2.5th and 97.5th percentile of the resampled statistic: below ~100
# resamples those rest on one or two resamples each (at 1, numpy warns and the interval has width 0).
# scipy.stats.bootstrap's default is 9,999; rliable uses 2,000 and more.
MIN_RESAMPLES = 100
MAX_RESAMPLES = 1_000_000  # the bootstrap holds resamples x runs values per metric
RESAMPLES_HELP = (f"bootstrap resamples, {MIN_RESAMPLES} to {MAX_RESAMPLES:,} (default 9999, scipy's): fewer than "
                  f"{MIN_RESAMPLES} leave the 2.5 %% / 97.5 %% percentiles of a 95 %% interval resting on one or two "
                  "resamples")


COLUMNS_HELP = ("the per-run table's columns, comma-separated (run comes first anyway): "
                + ", ".join(SUMMARY_COLUMNS) + "; default: all (the last three when the runs have them)")


def check_resamples(n: int) -> None:
    """`--resamples`: enough for the percentiles of a 95 % interval (MIN_RESAMPLES); a cap keeps the
    bootstrap's memory bounded."""
    if not MIN_RESAMPLES <= n <= MAX_RESAMPLES:
        raise ValueError(f"--resamples must be between {MIN_RESAMPLES} and {MAX_RESAMPLES:,} "
                         f"(a 95 % interval needs the tails of the resamples), got {n}")


def check_reading_options(args) -> None:
    """The options pwl.analysis and pwl.report share, checked before anything is read: the run folders
    complete (unless --partial), --resamples, --columns."""
    if not args.partial:
        check_complete_runs(*args.runs)
    check_resamples(args.resamples)
    if args.columns is not None:
        summary_columns(args.columns)


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m pwl.analysis",
                    description="Per-run summary of result folders, and seed statistics.")
    parser.add_argument("runs", nargs="+", type=Path, help="results/<name> folders (or a sweep folder)")
    parser.add_argument("--csv", type=Path, help="also write the summary as CSV")
    parser.add_argument("--markdown", type=Path, help="also write the summary as a Markdown table")
    parser.add_argument("--stats-csv", type=Path, help="also write the seed statistics as CSV")
    parser.add_argument("--stats-markdown", type=Path, help="also write the seed statistics as Markdown")
    parser.add_argument("--columns", help=COLUMNS_HELP)
    parser.add_argument("--resamples", type=int, default=9999, help=RESAMPLES_HELP)
    parser.add_argument("--partial", action="store_true", help=PARTIAL_HELP)
    parser.add_argument("--debug", action="store_true", help="show the traceback of an input error")
    args = parser.parse_args(argv)
    outputs = {"--csv": args.csv, "--markdown": args.markdown, "--stats-csv": args.stats_csv,
               "--stats-markdown": args.stats_markdown}
    try:
        check_reading_options(args)
        for option, path in outputs.items():
            if path is not None:
                check_output_file(path, option)
        check_distinct(outputs, input_files(*args.runs))  # not a file it reads, nor two outputs in one file
        table = summary(load(*args.runs), args.columns)
        st = seed_statistics(*args.runs, n_resamples=args.resamples)
        texts = {"--csv": lambda: table.to_csv(index=False), "--markdown": lambda: to_markdown(table),
                 "--stats-csv": lambda: st.to_csv(index=False),
                 "--stats-markdown": lambda: to_markdown(format_statistics(st))}
        write_outputs({path: texts[option]() for option, path in outputs.items() if path is not None})
    except (*error_types(), KeyError, ValueError) as e:  # bad input: one line, exit 2 (pwl/app/pipeline/errors.py)
        if args.debug:
            raise
        return report(e)
    note_unfinished(*args.runs)
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(table.to_string(index=False, float_format=lambda v: f"{v:.4g}", na_rep="-"))
        if (st["runs"] > 1).any():
            print("\nseed statistics: per group of runs differing only by seed, 95 % bootstrap CIs over runs")
            print(format_statistics(st).to_string(index=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
