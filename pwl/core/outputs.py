"""Output files of the commands: checked before any work, written all or nothing.

A command that writes files (`pwl.analysis --csv`, `pwl.report -o`, `pwl.plot -o`, `pwl.raceline -o
--plot`, `pwl.tracks generate --plot`) first asks `check_output_file` of each path, so a bad one is
refused before minutes of work, and then writes them through `write_outputs`: every file under a
temporary name first, renamed into place only when all are written, so a failure leaves neither a
partial file nor the folders it made. `check_distinct` refuses, before any work as well, an output
that is one of the command's input files or another of its outputs.
"""
from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

from pwl.core.results import TMP_SUFFIX, atomic_write_bytes

Content = bytes | str | Callable[[Path], None]  # the bytes, a text, or a function writing the file at a path


def image_formats() -> set[str]:
    """The file extensions matplotlib's Agg canvas saves (pgf only where a LaTeX can run)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    formats = set(FigureCanvasAgg.get_supported_filetypes())
    if not any(shutil.which(tex) for tex in ("pdflatex", "xelatex", "lualatex")):
        formats.discard("pgf")
    return formats


def check_output_file(path: str | Path, option: str, image: bool = False, create_parents: bool = False) -> Path:
    """`path` if a file can be written there, else a ValueError naming `option` (e.g. "--plot"): not a
    folder, in a folder this process can write (with `create_parents`, one it can create: the missing
    folders are made and removed again, the only sure test) and, with `image`, with the extension of
    a format matplotlib saves (it would otherwise write `<name>.png` beside it)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{option} {path}: is a folder; give a file name")
    if image and path.suffix.lower().lstrip(".") not in (formats := image_formats()):
        raise ValueError(f"{option} {path}: give an image file name ending in one of "
                         f"{', '.join('.' + f for f in sorted(formats))}")
    parent, missing = Path(os.path.abspath(path)).parent, []
    while create_parents and not parent.exists() and parent != parent.parent:
        missing.append(parent)
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{option} {path}: {parent} is {'not a folder' if parent.exists() else 'not an existing folder'}")
    if not os.access(parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise ValueError(f"{option} {path}: cannot write into {parent}")
    if missing:
        try:
            missing[0].mkdir(parents=True)
        except OSError as e:
            raise ValueError(f"{option} {path}: cannot create {missing[0]} ({e.strerror})") from None
        for folder in missing:  # deepest first
            folder.rmdir()
    return path


def _same(a: Path, b: Path) -> bool:
    """Whether `a` and `b` name one file: the same path once symlinks and `..` are resolved, or (both
    existing) the same inode, e.g. a hard link or another spelling on a case-insensitive disk."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist (yet): only the path could tell
        return False


def check_distinct(outputs: dict[str, str | Path | None], inputs: list[str | Path] | dict[str, str | Path]) -> None:
    """Refuse (one-line ValueError naming both) an output that is the same file as an input or as
    another output, before any work: writing it would replace the input the command reads (a run's
    episodes.csv, a centerline) or leave only the last of two outputs.

    `outputs` is `{option: path}` (None: not given); `inputs` the files the command reads, a list of
    paths or `{what: path}` to name them in the message. An input need not exist: writing one of the
    names a command would read (e.g. a run folder's train.csv) is refused too, as the next reading
    would take the output for it."""
    given = [(option, Path(path)) for option, path in outputs.items() if path is not None]
    named = list(inputs.items()) if isinstance(inputs, dict) else [(str(p), p) for p in inputs]
    for i, (option, path) in enumerate(given):
        for other, other_path in given[:i]:
            if _same(path, other_path):
                raise ValueError(f"{option} {path}: the same file as {other} {other_path}; give each output its own file")
        for what, source in named:
            if _same(path, Path(source)):
                where = "" if str(what) == str(source) else f" ({source})"
                raise ValueError(f"{option} {path}: is an input file, {what}{where}; writing it would replace it")


def write_outputs(outputs: dict[Path, Content]) -> None:
    """Write every file (missing parent folders made) under a temporary name beside it, then rename
    them all into place; if anything fails, remove the temporary files and the folders this call
    made. A function's temporary file keeps the extension (matplotlib reads the format from it)."""
    made: list[Path] = []
    staged: list[tuple[Path, Path]] = []
    try:
        for path, content in outputs.items():
            path = Path(path)
            parent, missing = Path(os.path.abspath(path)).parent, []
            while not parent.exists():
                missing.append(parent)
                parent = parent.parent
            for folder in reversed(missing):
                folder.mkdir()
                made.append(folder)
            tmp = path.with_name(f".{path.stem}.{os.getpid()}{TMP_SUFFIX}{path.suffix}")
            staged.append((tmp, path))
            if callable(content):
                content(tmp)
            else:
                atomic_write_bytes(tmp, content.encode() if isinstance(content, str) else content)
        for tmp, path in staged:
            os.replace(tmp, path)
    except BaseException:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
        for folder in reversed(made):
            shutil.rmtree(folder, ignore_errors=True)
        raise
