"""Reading the CSV files of a run folder (episodes.csv, train.csv): a damaged file is one ValueError
naming it, never a table of NaNs. Shared by pwl.analysis, pwl.report, pwl.plot and pwl.plot_ppo."""
from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pandas as pd

BOOL_COLUMNS = ("lap_completed", "collided")
NUMBER_COLUMNS = ("mean_cte_m", "max_cte_m", "lap_time_s", "mean_abs_offset_m")
EPISODE_COLUMNS = ("track", "controller", "agent", "obstacles", *BOOL_COLUMNS, *NUMBER_COLUMNS)  # what summary reads


def read_table(path: str | Path) -> pd.DataFrame:
    """A CSV file the project wrote, refused (ValueError naming it) when it is not UTF-8, empty, or
    has a row of the wrong length: a row cut short (a truncated file, or a stray line) would otherwise
    be read as a row of NaNs and counted."""
    path = Path(path)
    data = path.read_bytes()  # OSError (missing, a folder, unreadable): reported as is
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: damaged (not UTF-8 text: byte {e.start})") from None
    if not text.strip():
        raise ValueError(f"{path}: damaged (empty file)")
    rows = list(csv.reader(io.StringIO(text)))
    width = len(rows[0])
    for line, row in enumerate(rows[1:], start=2):
        if row and len(row) != width:
            cut = ": the file is cut short" if line == len(rows) and not text.endswith("\n") else ""
            raise ValueError(f"{path}: damaged (line {line} has {len(row)} of {width} fields{cut})")
    if len(rows) > 1 and not text.endswith(("\n", "\r")):
        raise ValueError(f"{path}: damaged (the last row is cut short: no line end)")
    try:
        return pd.read_csv(io.StringIO(text))
    except (pd.errors.ParserError, pd.errors.EmptyDataError, ValueError) as e:
        raise ValueError(f"{path}: damaged ({' '.join(str(e).split())[:200]})") from None


def read_episodes(run: str | Path) -> pd.DataFrame:
    """A run's episodes.csv (`read_table`), with the columns the summary reads and of the right kind;
    a header without rows is an error too (no episodes to summarise)."""
    path = Path(run) / "episodes.csv"
    df = read_table(path)
    missing = [c for c in EPISODE_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"{path}: damaged (no column {missing[0]!r}; columns: {', '.join(map(str, df.columns))})")
    if df.empty:
        raise ValueError(f"{path}: no episodes (only a header)")
    for col in BOOL_COLUMNS:
        if df[col].dtype != bool:
            raise ValueError(f"{path}: damaged (a row has a non-boolean {col})")
    for col in (*NUMBER_COLUMNS, *(c for c in ("return",) if c in df.columns)):
        if not pd.api.types.is_numeric_dtype(df[col]) or pd.api.types.is_bool_dtype(df[col]):
            raise ValueError(f"{path}: damaged (a row has a non-numeric {col})")
    return df


def read_train(run: str | Path) -> pd.DataFrame:
    """A run's train.csv (`read_table`); only a header is fine (a training killed before its first log)."""
    return read_table(Path(run) / "train.csv")


def numbers(df: pd.DataFrame, col: str, path: Path) -> np.ndarray:
    """A column as floats (empty cells NaN); a cell that is not a number is a ValueError naming the file."""
    values = pd.to_numeric(df[col], errors="coerce")
    if (values.isna() & df[col].notna()).any() or pd.api.types.is_bool_dtype(df[col]):
        raise ValueError(f"{path}: damaged (a row has a non-numeric {col})")
    return values.to_numpy(float)


def _na(v) -> bool:
    return isinstance(v, float) and np.isnan(v)


def to_markdown(table: pd.DataFrame) -> str:
    """A GitHub Markdown table (floats to 4 significant digits), without extra dependencies."""
    def cell(v) -> str:
        return "-" if _na(v) else f"{v:.4g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(table.columns) + " |", "|" + "---|" * len(table.columns)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in table.itertuples(index=False)]
    return "\n".join(lines) + "\n"
