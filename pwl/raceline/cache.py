"""`load_or_optimize`: the raceline file of a centerline and/or map, computed once and cached."""
from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

from pwl.core.results import TMP_SUFFIX, atomic_write_bytes
from pwl.core.track import TrackError, load_map, read_centerline_csv
from pwl.raceline.from_map import centerline_from_map, infer_direction, loop_direction
from pwl.raceline.optimizer import RacelineResult, optimize_raceline, write_raceline
from pwl.raceline.options import ALGORITHM_VERSION, RacelineOptions

log = logging.getLogger("pwl")


def check_walls(result: RacelineResult, source: str, map_name: str) -> None:
    """A line whose car body would touch a wall is a TrackError; one that keeps less than the
    margin a warning."""
    clear = result.footprint_clearance
    if clear is None:
        return
    x, y = result.waypoints[result.footprint_at, :2]
    where = f"at ({x:.2f}, {y:.2f}) m"
    if clear <= 0.0:
        hint = ("the centerline widths exceed the map's free space (bounds from the map: --bounds map)"
                if result.bounds == "csv" else "the map's free space is too narrow for the car")
        raise TrackError(f"{source}: the raceline puts the car's body into a wall of {map_name} "
                         f"{where}: {hint}")
    if clear < result.options.margin - 1e-3:
        log.warning("raceline %s: the car's body comes %.3f m from a wall of %s %s (margin %.3f m)",
                    source, clear, map_name, where, result.options.margin)


def load_or_optimize(centerline_path: str | Path | None, cache_dir: str | Path,
                     map_path: str | Path | None = None, direction: str | None = None,
                     **options) -> Path:
    """Path of the raceline CSV for a centerline file (or, without one, for a map), cached.

    Computed once: the cache key hashes the centerline file's bytes (and the map's occupancy
    grid when `map_path` is given), the options and the algorithm version, so a changed input or
    option gives a new file. With a map the bounds come from its free space (`bounds` option:
    "map" by default, "both" to keep the widths too, "csv" the widths only) and the line is
    checked against its walls: a car body in a wall is a TrackError. Without a centerline, one
    is traced from the map in `direction` (default: inferred, see `infer_direction`). Files are
    written under a temporary name and renamed, so concurrent runs never read a half-written
    raceline; a `.json` summary sits next to the CSV.
    """
    opts = RacelineOptions(**options)
    occ = load_map(map_path) if map_path is not None else None
    if centerline_path is None and occ is None:
        raise TrackError("an optimised raceline needs a centerline CSV or a map")
    key = hashlib.sha256()
    if centerline_path is not None:
        centerline_path = Path(centerline_path)
        if not centerline_path.is_file():
            raise TrackError(f"centerline file not found: {centerline_path}")
        key.update(centerline_path.read_bytes())
        stem, source = centerline_path.stem, centerline_path.name
    else:
        stem, source = Path(map_path).stem, Path(map_path).name
        if direction is None:
            direction, why = infer_direction(map_path)
            log.info("raceline: driving direction %s, from %s", direction, why)
        key.update(direction.encode())
    if occ is not None:
        key.update(np.packbits(occ.occupied).tobytes())
        key.update(repr((occ.shape, occ.resolution, occ.origin)).encode())
    key.update(json.dumps(asdict(opts), sort_keys=True).encode() + ALGORITHM_VERSION.encode())
    out = Path(cache_dir) / f"{stem}_raceline_{key.hexdigest()[:16]}.csv"
    if out.is_file():
        return out
    if centerline_path is not None:
        centerline = read_centerline_csv(centerline_path)
        log.info("raceline: driving direction %s, the row order of %s", loop_direction(centerline),
                 source)
    else:
        centerline = centerline_from_map(occ, direction=direction)
    result = optimize_raceline(centerline, occ, **asdict(opts))
    if occ is not None:
        check_walls(result, source, Path(map_path).name)
    summary = dict(result.summary(), source=source, options=asdict(opts))
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out.with_suffix(".json"), json.dumps(summary, indent=2).encode())
    tmp = out.with_name(f".{out.name}.{os.getpid()}{TMP_SUFFIX}")  # the CSV writer wants a path
    try:
        write_raceline(tmp, result, source)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return out
