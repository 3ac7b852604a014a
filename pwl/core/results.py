"""Result files: CSV rows flushed one at a time (a crash keeps what was written), atomic writes,
and the lock that keeps one run per folder."""
from __future__ import annotations

import csv
import fcntl
import io
import math
import os
import re
import secrets
import socket
import time
from pathlib import Path
from typing import Any, Iterable

import yaml

from pwl.core.errors import UserError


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

    def __init__(self, path: str | Path, columns: Iterable[str] | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.columns = list(columns) if columns is not None else None
        self._file = open_for_writing(self.path)
        self._writer = csv.writer(self._file, lineterminator="\n")
        self._header_written = False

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


def csv_text(rows: Iterable[dict[str, Any]], columns: list[str]) -> str:
    """The CSV text CsvLog would write for `rows` (the same formatting), for files written whole and atomically."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows([_fmt(r.get(c, "")) for c in columns] for r in rows)
    return buf.getvalue()


def open_for_writing(path: Path, append: bool = False):
    """`path` opened for writing text (from scratch, or at its end with `append`), never through a
    symbolic link: a link in its place (an episodes.csv pointing outside the run folder) is replaced
    by the file, as atomic writes replace it, and the file it pointed to is left alone."""
    if path.is_symlink():
        path.unlink()
    mode = os.O_APPEND if append else os.O_TRUNC
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | mode | os.O_NOFOLLOW, 0o666)
    return os.fdopen(fd, "a" if append else "w", newline="")


TMP_SUFFIX = ".tmp"  # temporary files of atomic writes: .<name>.<pid>.<random>.tmp


_TEMP_NAME = re.compile(r"^\..+\.\d+\.[0-9a-f]{8}\.tmp(\.[A-Za-z0-9]+)?$")


def temp_path(path: Path, keep_suffix: bool = False) -> Path:
    """A fresh temporary name beside `path` (`.<name>.<pid>.<random>.tmp`, or `...tmp.<suffix>` for
    writers that pick the format by the name), removed by `clean_temp_files` if a kill leaves it."""
    tail = path.suffix if keep_suffix else ""
    return path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}{TMP_SUFFIX}{tail}"


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, then rename (never a half-written file).

    The file is created with mode 0666 minus the umask (like open(); mkstemp's 0600 is not), and
    the temporary file is removed if anything fails; one left by a killed process is removed by
    `clean_temp_files` when the next run takes the folder.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def clean_temp_files(folder: str | Path) -> list[Path]:
    """Remove the temporary files of atomic writes interrupted by a kill (call while holding the lock)."""
    removed = []
    for p in Path(folder).rglob(".*"):
        if p.is_file() and _TEMP_NAME.match(p.name):  # .<name>.<pid>.<random>.tmp[.<suffix>]
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


class FolderLockedError(UserError):
    """Another live process writes into this folder; the message names it."""


INCOMPLETE_NAME = "INCOMPLETE"  # in a run folder from the start of a run until its last stage is done


class IncompleteRunError(UserError):
    """A run folder whose run is still going or was interrupted: its files may look whole but are not."""


def mark_incomplete(folder: str | Path, what: str) -> None:
    """Mark `folder` as being written (call while holding its lock, before anything else is written)."""
    atomic_write_bytes(Path(folder) / INCOMPLETE_NAME,
                       f"{what} started writing this folder at {time.strftime('%Y-%m-%dT%H:%M:%S%z')} and has "
                       "not finished: it was interrupted or is still running (see .lock). Its files are not "
                       "results until this file is gone.\n".encode())


def mark_complete(folder: str | Path) -> None:
    """The run into `folder` is done: every file in it is whole."""
    (Path(folder) / INCOMPLETE_NAME).unlink(missing_ok=True)


def incomplete_reason(folder: str | Path) -> str | None:
    """Why `folder` holds no complete run ("still running ..." / "incomplete ..."), None if it does."""
    holder = RunLock.holder(folder)
    if holder is not None:
        return f"still running (held by {holder})"
    if (Path(folder) / INCOMPLETE_NAME).exists():
        return "incomplete (its run was interrupted or failed: run it again, or resume it)"
    return None


PARTIAL_HELP = "also read folders whose run is still going or was interrupted (refused by default)"


def check_complete(folder: str | Path) -> None:
    """IncompleteRunError naming `folder` if its run is still going or was interrupted."""
    reason = incomplete_reason(folder)
    if reason is not None:
        raise IncompleteRunError(f"{folder}: {reason}; --partial to look at it anyway")


class RunLock:
    """An exclusive lock on a run folder: `<folder>/.lock` held with flock while the run writes.

    The file records pid, host and start time. The kernel drops a flock when its process dies,
    so a lock left by a killed run is free again: the next run takes it over (and says so).
    """

    NAME = ".lock"

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.path = self.folder / self.NAME
        self._fd: int | None = None
        self.previous: str = ""  # what a stale lock file said (empty if there was none)

    @staticmethod
    def holder(folder: str | Path) -> str | None:
        """Who holds the lock on `folder` right now (None if nobody does); creates nothing."""
        path = Path(folder) / RunLock.NAME
        try:
            fd = os.open(path, os.O_RDONLY)
        except FileNotFoundError:
            return None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                return _describe_holder(os.read(fd, 4096))
            fcntl.flock(fd, fcntl.LOCK_UN)
            return None
        finally:
            os.close(fd)

    def acquire(self) -> "RunLock":
        """Create the folder if needed and lock it; FolderLockedError if a live process holds it."""
        self.folder.mkdir(parents=True, exist_ok=True)
        for _ in range(10):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                text = os.read(fd, 4096)
                os.close(fd)
                raise FolderLockedError(f"{self.folder} is in use by {_describe_holder(text)}; "
                                        "wait for it or choose another output") from None
            # The file may have been replaced between open and flock (a run releasing it): retry.
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        else:  # pragma: no cover
            raise FolderLockedError(f"{self.folder}: cannot take the lock (it keeps changing)")
        self.previous = os.read(fd, 4096).decode(errors="replace").strip()
        info = f"pid {os.getpid()} host {socket.gethostname()} started {time.strftime('%Y-%m-%dT%H:%M:%S%z')}\n"
        os.ftruncate(fd, 0)
        os.pwrite(fd, info.encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)  # before unlocking: a waiting run then retries on a new file
        finally:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _describe_holder(text: bytes) -> str:
    line = text.decode(errors="replace").strip()
    return line if line else "another process (no details recorded yet)"


MAX_YAML_VALUES = 100_000  # values of a YAML document once its aliases are expanded


class YamlTooLargeError(yaml.YAMLError):
    """A YAML document whose aliases expand beyond MAX_YAML_VALUES values, or refer to themselves."""


def _expanded_size(root: yaml.Node, limit: int) -> int:
    """The number of nodes of `root` with every alias expanded, without expanding them (each distinct
    node is sized once); YamlTooLargeError as soon as it exceeds `limit` or a node contains itself."""
    sizes: dict[int, int] = {}
    open_: set[int] = set()
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, children_done = stack.pop()
        if id(node) in sizes:
            continue
        kids = ([n for pair in node.value for n in pair] if isinstance(node, yaml.MappingNode)
                else list(node.value) if isinstance(node, yaml.SequenceNode) else [])
        if children_done:
            open_.discard(id(node))
            size = 1 + sum(sizes[id(k)] for k in kids)
            if size > limit:
                raise YamlTooLargeError(f"aliases expand to more than {limit:,} values")
            sizes[id(node)] = size
            continue
        if id(node) in open_:
            raise YamlTooLargeError("an alias refers to the value that contains it")
        open_.add(id(node))
        stack.append((node, True))
        for k in kids:
            if id(k) in open_:
                raise YamlTooLargeError("an alias refers to the value that contains it")
            if id(k) not in sizes:
                stack.append((k, False))
    return sizes[id(root)]


class BoundedSafeLoader(yaml.SafeLoader):
    """PyYAML's safe loader (no python tags) that refuses alias bombs before constructing anything:
    `a: &a [x, x, ...]`, `b: &b [*a, *a, ...]`, ... is a few lines but billions of values."""

    def construct_document(self, node):
        _expanded_size(node, MAX_YAML_VALUES)
        return super().construct_document(node)


def load_yaml(text: str) -> Any:
    """`yaml.safe_load` with alias expansion bounded (YamlTooLargeError, a yaml.YAMLError)."""
    return yaml.load(text, Loader=BoundedSafeLoader)  # noqa: S506 (a SafeLoader subclass)


def read_yaml(path: str | Path, error: type[Exception] = ValueError) -> Any:
    """A YAML file's content; `error` naming the file (and the line of a syntax error) if it cannot be read."""
    try:
        return load_yaml(Path(path).read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"{path}: cannot read ({e.__class__.__name__})") from None
    except YamlTooLargeError as e:
        raise error(f"{path}: refused: {e}") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}:" if mark is not None else ""
        raise error(f"{path}:{where} not valid YAML ({e.__class__.__name__})") from None


def write_yaml(path: str | Path, data: dict) -> None:
    atomic_write_bytes(path, yaml.safe_dump(data, sort_keys=False).encode())
