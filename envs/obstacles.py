"""Static box obstacles: named layouts from a YAML file, or `count` random boxes on the raceline.

Random layouts are drawn from the env's seeded generator every episode; no box is placed where
it would overlap the start pose or leave the car no run-up (DESIGN.md §4, issue: never on top of
the start pose).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from pwl.core.track import TrackError
from pwl.core.planning import ReferencePath, left_normals


def load_layouts(path: str | Path) -> tuple[dict[str, np.ndarray], tuple[float, float]]:
    """Layouts {name: centres (k, 2)} and the box size from an obstacles YAML.

    Format: `size: [w, h]` and `layouts: {name: [[x, y], ...]}` (see assets/tracks/skir).
    """
    path = Path(path)
    if not path.is_file():
        raise TrackError(f"obstacle file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise TrackError(f"{path}: cannot read ({e.__class__.__name__})") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise TrackError(f"{path}:{where} not valid YAML ({e.__class__.__name__})") from None
    if not isinstance(data, dict) or not isinstance(data.get("layouts"), dict):
        raise TrackError(f"{path}: expected a mapping with 'layouts: {{name: [[x, y], ...]}}'")
    unknown = set(data) - {"size", "layouts"}
    if unknown:
        raise TrackError(f"{path}: unknown key {sorted(map(str, unknown))[0]!r}; allowed: size, layouts")
    size = _box_size(path, data.get("size", [0.35, 0.35]))
    layouts = {}
    for name, pts in data["layouts"].items():
        if name in ("none", "random") or not isinstance(name, str) or not name:
            raise TrackError(f"{path}: layouts: {name!r} is not a usable layout name (reserved or not text)")
        pts = [] if pts is None else pts
        ok = isinstance(pts, list) and all(
            isinstance(p, list) and len(p) == 2 and all(_is_real(v) for v in p) for p in pts)
        if not ok:
            raise TrackError(f"{path}: layouts.{name}: expected a list of [x, y] box centres (finite numbers)")
        layouts[name] = np.asarray(pts, dtype=float).reshape(-1, 2)
    return layouts, size


def _is_real(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and bool(np.isfinite(v))


def _box_size(path: Path, size) -> tuple[float, float]:
    """`size: s` or `size: [w, h]`: finite, > 0 and at most 10 m."""
    sides = [size] if not isinstance(size, list) else size
    if len(sides) not in (1, 2) or not all(_is_real(v) and 0 < v <= 10 for v in sides):
        raise TrackError(f"{path}: size: expected s or [w, h] in metres, each in (0, 10], got {size!r}")
    return (float(sides[0]), float(sides[-1]))


def random_layout(ref: ReferencePath, count: int, rng: np.random.Generator, start_s: float,
                  min_spacing: float = 3.0, start_clearance: float = 2.0,
                  lateral_jitter: float = 0.0) -> np.ndarray:
    """`count` box centres on the raceline at random arc lengths.

    Boxes keep `min_spacing` metres of arc length between each other and stay out of
    [start_s - 1, start_s + start_clearance] so the car neither starts inside one nor faces one
    it cannot steer around. `lateral_jitter` moves each box up to that far along the normal.
    """
    if count <= 0:
        return np.zeros((0, 2))
    free = ref.length - start_clearance - 1.0
    if free < count * min_spacing:
        raise TrackError(f"cannot place {count} obstacles {min_spacing} m apart on a "
                         f"{ref.length:.1f} m raceline; lower obstacles.count or min_spacing_m")
    # Place on the free stretch by sorted uniform gaps: exact and never rejection-looping.
    slack = free - count * min_spacing
    gaps = np.sort(rng.uniform(0.0, slack, size=count))
    s = start_s + start_clearance + gaps + np.arange(count) * min_spacing + 0.5 * min_spacing
    pts = ref.sample(s)
    centres = pts[:, 0:2].copy()
    if lateral_jitter > 0:
        centres += rng.uniform(-lateral_jitter, lateral_jitter, size=(count, 1)) * left_normals(pts[:, 3])
    return centres


def start_is_clear(ref: ReferencePath, start_s: float, obstacles: np.ndarray,
                   start_clearance: float = 2.0) -> bool:
    """True if no obstacle projects into [start_s - 1, start_s + start_clearance] of arc length."""
    for c in obstacles:
        s_obs, _, _ = ref.project(c)
        ahead = ref.advance(start_s, s_obs)
        if -1.0 <= ahead <= start_clearance:
            return False
    return True
