"""Tracks: a map (pwl/core/maps.py) and a raceline/centerline CSV -> reference waypoints and walls.

Everything downstream (world, planner, renderer) reads a `Track`. Waypoint arrays are (n, 5)
`[x, y, v, theta, kappa]`; the loop is open (the last row is not a copy of the first) and its
direction is the order of the rows. Headings are always derived from the x/y geometry; a file's
`psi_rad` column is only used to report which convention it follows (TUM tools measure psi from
+y, F1TENTH's converted files from +x, and nothing in the header says which).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pwl.core.geometry import loop_heading_curvature, wrap_angle
from pwl.core.maps import OccupancyMap, TrackError, load_map, wall_polygons  # noqa: F401 (re-exported)

log = logging.getLogger("pwl")
_warned: set[str] = set()


def warn_once(message: str) -> None:
    """`message` as a warning on the `pwl` log, once per process: every env built on a track (the
    vector env's, the eval's) loads and checks it again, and would repeat it."""
    if message not in _warned:
        _warned.add(message)
        log.warning(message)

RACELINE_COLUMNS = ("s_m", "x_m", "y_m", "psi_rad", "kappa_radpm", "vx_mps", "ax_mps2")
CENTERLINE_COLUMNS = ("x_m", "y_m", "w_tr_right_m", "w_tr_left_m")
# What a closed reference line must be (`check_loop`): the car is 0.58 m long and looks 2-4 m ahead
# (speed x predict_time), so a loop under 5 m (~9 car lengths) is a fragment or a unit mistake;
# consecutive segments turning by more than 150 degrees double back on themselves (no car drives
# that; real racelines turn by a few degrees per point); a closing gap (last point to first) above
# 2.5x the median point spacing, and 1.5x the longest other segment, is an open fragment, not a loop.
MIN_LOOP_LENGTH = 5.0  # m
MAX_TURN_DEG = 150.0
MAX_CLOSING_GAP = 2.5  # x the median point spacing


# --------------------------------------------------------------------------- waypoint files


def read_table(path: str | Path) -> tuple[np.ndarray, list[str] | None]:
    """Numbers (n, k) of a CSV with '#' comment lines, and its column names if a header gives them.

    The delimiter (';', ',' or whitespace) is sniffed from the first data line; the names come
    from the last comment line with exactly k non-numeric fields (e.g. `# s_m; x_m; y_m; ...`), or
    from a first line of names without '#' (as pandas writes). A UTF-8 byte order mark (Excel) is
    ignored.
    """
    path = Path(path)
    if not path.is_file():
        raise TrackError(f"waypoint file not found: {path}")
    lines = path.read_text(encoding="utf-8-sig", errors="replace").splitlines()
    data_lines = [ln for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]
    if not data_lines:
        raise TrackError(f"{path}: no data rows")
    first = data_lines[0]
    delimiter = ";" if ";" in first else ("," if "," in first else None)
    header = [f.strip() for f in first.split(delimiter)]
    if not all(f and not _is_number(f) for f in header):
        header = None
    else:  # a line of names, not numbers
        data_lines = data_lines[1:]
        if not data_lines:
            raise TrackError(f"{path}: no data rows (only the header {first.strip()!r})")
    try:
        data = np.loadtxt(data_lines, delimiter=delimiter, comments="#", ndmin=2)
    except ValueError as e:
        raise TrackError(f"{path}: cannot parse as {delimiter or 'whitespace'}-separated numbers ({e})") from None
    if not np.all(np.isfinite(data)):
        raise TrackError(f"{path}: contains non-finite values")
    names = header if header is not None and len(header) == data.shape[1] else None
    for ln in lines:
        if ln.lstrip().startswith("#"):
            fields = [f.strip() for f in ln.lstrip()[1:].split(delimiter)]
            if len(fields) == data.shape[1] and all(f and not _is_number(f) for f in fields):
                names = fields
    return data, names


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def _columns(path: Path, data: np.ndarray, names: list[str] | None, expected: tuple[str, ...],
             required: tuple[str, ...]) -> np.ndarray:
    """Columns of `expected` (by header name if the file names the `required` ones, else by position)."""
    if names is not None and all(n in names for n in required):
        out = np.full((len(data), len(expected)), np.nan)
        for j, n in enumerate(expected):
            if n in names:
                out[:, j] = data[:, names.index(n)]
        return out
    if data.shape[1] < len(expected):
        raise TrackError(f"{path}: expected {len(expected)} columns ({', '.join(expected)}), got {data.shape[1]}")
    return data[:, : len(expected)]


def _check_rows(path: Path, data: np.ndarray) -> None:
    if len(data) < 4:
        raise TrackError(f"{path}: need at least 4 waypoints for a closed loop, got {len(data)}")


def read_raceline_csv(path: str | Path) -> np.ndarray:
    """Rows (n, 7) `s_m; x_m; y_m; psi_rad; kappa_radpm; vx_mps; ax_mps2` (by header names if given;
    columns a named header lacks are NaN)."""
    path = Path(path)
    data, names = read_table(path)
    out = _columns(path, data, names, RACELINE_COLUMNS, required=("x_m", "y_m"))
    _check_rows(path, out)
    return out


def read_centerline_csv(path: str | Path) -> np.ndarray:
    """Rows (n, 4) `x_m, y_m, w_tr_right_m, w_tr_left_m` (by header names if given)."""
    path = Path(path)
    data, names = read_table(path)
    out = _columns(path, data, names, CENTERLINE_COLUMNS, required=CENTERLINE_COLUMNS)
    _check_rows(path, out)
    if np.any(out[:, 2:4] <= 0):
        raise TrackError(f"{path}: track widths must be > 0")
    return out


def waypoint_format(path: str | Path) -> str:
    """"raceline" or "centerline": by header names, else by column count (7+ = raceline, 4 = centerline)."""
    data, names = read_table(path)
    if names is not None:
        if "w_tr_right_m" in names and "w_tr_left_m" in names:
            return "centerline"
        if "x_m" in names and "y_m" in names:
            return "raceline"
    if data.shape[1] >= 7:
        return "raceline"
    if data.shape[1] == 4:
        return "centerline"
    raise TrackError(f"{path}: {data.shape[1]} columns is neither a raceline ({'; '.join(RACELINE_COLUMNS)}) "
                     f"nor a centerline ({', '.join(CENTERLINE_COLUMNS)})")


def write_raceline_csv(path: str | Path, waypoints: np.ndarray, accel: np.ndarray | None = None,
                       psi_convention: str = "north", comment: str = "") -> None:
    """Write (n, 5) waypoints as a closed raceline CSV (the first row repeated at the end).

    `psi_convention="north"` writes psi = theta - pi/2 (the TUM/skir convention), "x" writes theta.
    """
    wp = np.asarray(waypoints, dtype=float)
    closed = np.vstack([wp, wp[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(closed[:, :2], axis=0).T))])
    psi = wrap_angle(closed[:, 3] - (np.pi / 2 if psi_convention == "north" else 0.0))
    ax = np.zeros(len(closed)) if accel is None else np.append(accel, accel[0])
    rows = np.column_stack([s, closed[:, 0], closed[:, 1], psi, closed[:, 4], closed[:, 2], ax])
    header = f"{comment}\n" if comment else ""
    header += f"psi convention: {psi_convention}\n" + "; ".join(RACELINE_COLUMNS)
    np.savetxt(path, rows, fmt="%.7f", delimiter="; ", header=header, comments="# ")


def _drop_closing_duplicate(rows: np.ndarray, xy_cols: slice) -> np.ndarray:
    """Drop trailing rows that repeat the first point (closed files list it twice)."""
    xy = rows[:, xy_cols]
    step = np.median(np.hypot(*np.diff(xy, axis=0).T))
    n = len(rows)
    while n > 3 and np.hypot(*(xy[n - 1] - xy[0])) < 0.25 * step:
        n -= 1
    return rows[:n]


def _distinct_rows(path: Path, rows: np.ndarray, xy_cols: slice) -> np.ndarray:
    """Rows without exact consecutive repeats of a point (dropped, as `pwl.raceline` does) and
    without the closing duplicate; fewer than 4 distinct points is an error."""
    xy = rows[:, xy_cols]
    rows = rows[np.concatenate([[True], np.any(np.diff(xy, axis=0) != 0, axis=1)])]
    if len(rows) >= 4:
        rows = _drop_closing_duplicate(rows, xy_cols)
    if len(rows) < 4:
        raise TrackError(f"{path}: need at least 4 distinct waypoints for a closed loop, got "
                         f"{len(np.unique(xy, axis=0))}")
    return rows


def _at(p: np.ndarray) -> str:
    """A point for a message: "(x, y)" in cm, or 3 digits when absurdly large."""
    return "({:.2f}, {:.2f})".format(*p) if np.max(np.abs(p)) < 1e6 else "({:.3g}, {:.3g})".format(*p)


def check_loop(xy: np.ndarray, where: str, crossing: bool = False) -> None:
    """Refuse (TrackError, one line) a closed polyline (n, 2), without repeated points, that is no
    reference line: shorter than MIN_LOOP_LENGTH, an open fragment (closing gap much larger than the
    point spacing), doubling back (consecutive segments turning by > MAX_TURN_DEG) or, with
    `crossing`, crossing itself."""
    seg = np.roll(xy, -1, axis=0) - xy
    lengths = np.hypot(*seg.T)
    total = float(lengths.sum())
    if total < MIN_LOOP_LENGTH:
        raise TrackError(f"{where}: the closed line is only {total:.3g} m long; a track must be at least "
                         f"{MIN_LOOP_LENGTH:g} m (a fragment of a line, or the wrong units?)")
    inner, gap = lengths[:-1], float(lengths[-1])
    spacing = float(np.median(inner))
    if gap > MAX_CLOSING_GAP * spacing and gap > 1.5 * inner.max():
        raise TrackError(f"{where}: not a closed loop: the last point {_at(xy[-1])} is "
                         f"{gap:.3g} m from the first, {gap / spacing:.0f}x the point spacing of "
                         f"{spacing:.3g} m (an open fragment of a line?)")
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    turn = np.degrees(np.abs(wrap_angle(np.roll(heading, -1) - heading)))  # turn[i] at point i + 1
    if turn.max() > MAX_TURN_DEG:
        i = int(np.argmax(turn > MAX_TURN_DEG))
        k = (i + 1) % len(xy)
        raise TrackError(f"{where}: the line doubles back at point {k} {_at(xy[k])}: "
                         f"consecutive segments turn by {turn[i]:.0f} degrees (at most {MAX_TURN_DEG:g})")
    if crossing:
        hit = first_self_crossing(xy)
        if hit is not None:
            raise TrackError(f"{where}: the line crosses itself at {_at(hit)}; "
                             "a track must be a simple loop")


def first_self_crossing(xy: np.ndarray) -> np.ndarray | None:
    """A point where the closed polyline (n, 2) crosses itself (None: a simple loop).

    Two crossing segments have midpoints at most the longest segment apart, so only such pairs
    (a k-d tree) are tested; neighbours (sharing a vertex) are not."""
    from scipy.spatial import cKDTree

    n = len(xy)
    d = np.roll(xy, -1, axis=0) - xy
    pairs = cKDTree(xy + 0.5 * d).query_pairs(float(np.hypot(*d.T).max()), output_type="ndarray")
    if len(pairs) == 0:
        return None
    i, j = pairs.min(axis=1), pairs.max(axis=1)
    far = (j - i > 1) & ~((i == 0) & (j == n - 1))
    i, j = i[far], j[far]

    def cross(a, b):
        return a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]

    den, r = cross(d[i], d[j]), xy[j] - xy[i]
    with np.errstate(divide="ignore", invalid="ignore"):
        s, t = cross(r, d[j]) / den, cross(r, d[i]) / den
    hit = (den != 0) & (s >= 0) & (s < 1) & (t >= 0) & (t < 1)
    if not hit.any():
        return None
    k = int(np.argmax(hit))
    return xy[i[k]] + s[k] * d[i[k]]


def detect_psi_convention(psi: np.ndarray, theta: np.ndarray, tol: float = 0.3) -> str:
    """Which convention a psi column follows against the geometric heading theta.

    Returns "x" (psi = theta), "north" (psi = theta - pi/2, TUM tools) or "unknown".
    """
    err_x = np.median(np.abs(wrap_angle(psi - theta)))
    err_n = np.median(np.abs(wrap_angle(psi + np.pi / 2 - theta)))
    if min(err_x, err_n) > tol:
        return "unknown"
    return "x" if err_x <= err_n else "north"


def load_waypoints(path: str | Path, speed: float | None = None) -> tuple[np.ndarray, dict]:
    """Waypoints (n, 5) `[x, y, v, theta, kappa]` from a raceline or centerline CSV, plus metadata.

    The format is told by the header names, else by the column count. Heading always
    comes from the x/y geometry; `meta["psi_convention"]` reports what the file's psi followed
    (a warning on the `pwl` logger when it follows neither). Exact consecutive repeats of a point
    are dropped; a line that is no closed loop is refused (`check_loop`). Centerlines get `v = speed` (default 2 m/s),
    heading and curvature from a smoothing periodic spline, and `meta["widths"]` (n, 2) right/left.
    """
    path = Path(path)
    meta: dict = {"path": str(path)}
    if waypoint_format(path) == "raceline":
        raw = _distinct_rows(path, read_raceline_csv(path), slice(1, 3))
        xy = raw[:, 1:3]
        check_loop(xy, str(path))
        theta, kappa_geo = loop_heading_curvature(xy)
        conv = "none" if np.isnan(raw[:, 3]).any() else detect_psi_convention(raw[:, 3], theta)
        if conv == "unknown":  # a log line (pwl's logger), not Python's two-line warning
            warn_once(f"{path}: psi_rad follows neither the +x nor the +y (north) convention; "
                        "using the heading of the x/y geometry")
        meta.update(format="raceline", psi_convention=conv)
        kappa = raw[:, 4]
        if np.isnan(kappa).any():
            kappa = kappa_geo
        elif np.dot(kappa, kappa_geo) < 0:  # sign convention opposite to the geometry
            kappa = -kappa
            meta["kappa_flipped"] = True
        if speed is not None:
            v = np.full(len(raw), float(speed))
        else:
            v = np.where(np.isnan(raw[:, 5]), 2.0, raw[:, 5])
        wp = np.column_stack([xy, v, theta, kappa])
    else:
        raw = _distinct_rows(path, read_centerline_csv(path), slice(0, 2))
        check_loop(raw[:, :2], str(path))
        xy, theta, kappa = _smooth_loop(raw[:, :2])
        meta.update(format="centerline", psi_convention="none", widths=raw[:, 2:4].copy())
        v = np.full(len(xy), 2.0 if speed is None else float(speed))
        wp = np.column_stack([xy, v, theta, kappa])
    return wp, meta


def _smooth_loop(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heading/curvature of a (possibly pixel-jagged) closed loop from a smoothing periodic spline.

    The points keep their positions; only the derivatives come from the spline.
    """
    from scipy.interpolate import splev, splprep

    closed = np.vstack([xy, xy[:1]])
    step = np.median(np.hypot(*np.diff(closed, axis=0).T))
    tck, u = splprep(closed.T, s=len(closed) * (0.5 * step) ** 2, per=True, quiet=2)
    dx, dy = splev(u[:-1], tck, der=1)
    ddx, ddy = splev(u[:-1], tck, der=2)
    theta = np.arctan2(dy, dx)
    kappa = (dx * ddy - dy * ddx) / np.maximum((dx * dx + dy * dy) ** 1.5, 1e-12)
    return xy, theta, kappa


# --------------------------------------------------------------------------- track


@dataclass
class Track:
    """A track: reference waypoints (closed loop), wall polygons and (optionally) the map image."""

    name: str
    waypoints: np.ndarray
    walls: list[np.ndarray] = field(default_factory=list)
    occupancy: OccupancyMap | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        wp = np.asarray(self.waypoints, dtype=float)
        if wp.ndim != 2 or wp.shape[1] != 5 or len(wp) < 4:
            raise TrackError(f"track {self.name}: waypoints must be (n >= 4, 5), got {wp.shape}")
        self.waypoints = wp
        seg = np.hypot(*(np.roll(wp[:, :2], -1, axis=0) - wp[:, :2]).T)
        # s[i] = arc length at waypoint i; s[n] = length (the closing segment included).
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(self.s[-1])

    @classmethod
    def load(cls, map: str | Path | None = None, raceline: str | Path | None = None,
             centerline: str | Path | None = None, name: str | None = None,
             speed: float | None = None, wall_tolerance_px: float = 1.0) -> "Track":
        """Load from a ROS map yaml and a raceline CSV (or a centerline CSV: its middle line)."""
        source = raceline if raceline is not None else centerline
        if source is None:
            raise TrackError("a track needs a raceline or a centerline CSV")
        waypoints, meta = load_waypoints(source, speed=speed)
        occupancy, walls = None, []
        if map is not None:
            occupancy = load_map(map)
            walls = wall_polygons(occupancy, wall_tolerance_px)
        if name is None:
            name = Path(map).stem.removesuffix("_map") if map is not None else Path(source).stem
        return cls(name, waypoints, walls, occupancy, meta)


# --------------------------------------------------------------------------- track folders and pools


def track_files(folder: str | Path) -> dict[str, Path | None]:
    """The map yaml and the raceline / centerline CSV of a track folder (e.g. assets/tracks/skir).

    The map is `*_map.yaml` (else the one yaml with an `image:` key); the reference line is
    `*_raceline.csv` if there is one, else `*_centerline.csv` (`Track.load` drives the raceline
    when both are given).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise TrackError(f"track folder not found: {folder}")
    maps = sorted(folder.glob("*_map.yaml")) or [p for p in sorted(folder.glob("*.yaml"))
                                                  if "image:" in p.read_text(errors="replace")]
    racelines, centerlines = sorted(folder.glob("*_raceline.csv")), sorted(folder.glob("*_centerline.csv"))
    if len(maps) > 1 or len(racelines) > 1 or (not racelines and len(centerlines) > 1):
        raise TrackError(f"{folder}: more than one map or line in the folder; name the files in the config")
    if not racelines and not centerlines:
        raise TrackError(f"{folder}: no *_raceline.csv or *_centerline.csv in the track folder")
    return {"map": maps[0] if maps else None, "raceline": racelines[0] if racelines else None,
            "centerline": centerlines[0] if len(centerlines) == 1 else None}


def expand_pool(entries: list[str | Path]) -> list[Path]:
    """Track folders of a pool: folders as given, glob patterns expanded (sorted), no duplicates."""
    import glob

    out: list[Path] = []
    for entry in entries:
        text = str(entry)
        if any(ch in text for ch in "*?["):
            found = [Path(p) for p in sorted(glob.glob(text)) if Path(p).is_dir()]
            if not found:
                raise TrackError(f"track pool: {text!r} matches no track folder")
        else:
            found = [Path(text)]
            if not found[0].is_dir():
                raise TrackError(f"track pool: track folder not found: {text}")
        out.extend(p for p in found if p not in out)
    if not out:
        raise TrackError("track pool is empty")
    return out


def load_track_folder(folder: str | Path, speed: float | None = None) -> Track:
    """`Track.load` of a folder's files (see `track_files`), named after the folder."""
    files = track_files(folder)
    return Track.load(map=files["map"], raceline=files["raceline"], centerline=files["centerline"],
                      name=Path(folder).name, speed=speed)


def draw_weights(tracks: list, weights: dict[str, float]) -> np.ndarray | None:
    """track.weights -> a pool's draw probabilities (None: uniform, the draws of before)."""
    if not weights:
        return None
    names = [t.name for t in tracks]
    unknown = sorted(set(weights) - set(names))
    if unknown:
        raise TrackError(f"track.weights: {', '.join(unknown)} not in the pool ({', '.join(names[:4])}, ...)")
    w = np.array([weights.get(n, 1.0) for n in names], dtype=float)
    if w.sum() <= 0:
        raise TrackError("track.weights: every track has weight 0")
    return w / w.sum()
