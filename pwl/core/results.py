"""Result files: CSV rows flushed one at a time (a crash keeps what was written), atomic writes."""
from __future__ import annotations

import csv
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Iterable

import yaml


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "True" if v else "False"
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    if hasattr(v, "item"):  # numpy scalars
        return _fmt(v.item())
    return str(v)


class CsvLog:
    """Append rows to a CSV; the columns are fixed by the first row (or `columns`)."""

    def __init__(self, path: str | Path, columns: Iterable[str] | None = None, append: bool = False):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.columns = list(columns) if columns is not None else None
        exists = append and self.path.is_file() and self.path.stat().st_size > 0
        if exists:
            with self.path.open(newline="") as f:
                self.columns = next(csv.reader(f))
        self._file = self.path.open("a" if exists else "w", newline="")
        self._writer = csv.writer(self._file, lineterminator="\n")
        self._header_written = exists

    def write(self, row: dict[str, Any]) -> None:
        if self.columns is None:
            self.columns = list(row)
        if not self._header_written:
            self._writer.writerow(self.columns)
            self._header_written = True
        unknown = set(row) - set(self.columns)
        if unknown:
            raise KeyError(f"{self.path.name}: columns {sorted(unknown)} not in the header")
        self._writer.writerow([_fmt(row.get(c, "")) for c in self.columns])
        self._file.flush()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "CsvLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, then rename (never a half-written file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_yaml(path: str | Path, data: dict) -> None:
    atomic_write_bytes(path, yaml.safe_dump(data, sort_keys=False).encode())
