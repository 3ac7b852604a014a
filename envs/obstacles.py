"""Static box obstacles: named layouts from a YAML file, or `count` random boxes on the raceline.

Random layouts are drawn from the env's seeded generator every episode; no box is placed where
it would overlap the start pose or leave the car no run-up (DESIGN.md §4, issue: never on top of
the start pose).
"""
from __future__ import annotations

import weakref
from pathlib import Path

import numpy as np

from pwl.core.results import read_yaml
from pwl.core.maps import TrackError, is_real
from pwl.core.planning import ReferencePath, left_normals


def load_layouts(path: str | Path) -> tuple[dict[str, np.ndarray], tuple[float, float]]:
    """Layouts {name: centres (k, 2)} and the box size from an obstacles YAML.

    Format: `size: [w, h]` and `layouts: {name: [[x, y], ...]}` (see assets/tracks/skir).
    """
    path = Path(path)
    if not path.is_file():
        raise TrackError(f"obstacle file not found: {path}")
    data = read_yaml(path, TrackError)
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
            isinstance(p, list) and len(p) == 2 and all(is_real(v) for v in p) for p in pts)
        if not ok:
            raise TrackError(f"{path}: layouts.{name}: expected a list of [x, y] box centres (finite numbers)")
        layouts[name] = np.asarray(pts, dtype=float).reshape(-1, 2)
    return layouts, size


def check_layouts(layouts: dict[str, np.ndarray], size: tuple[float, float], checker, path: str | Path,
                  track: str = "the track") -> None:
    """Refuse (TrackError) a box off the track's map or wholly inside its walls: centres given in
    pixels, or a layout made for another map, would otherwise run clean laps past boxes nobody can
    meet. `checker` is the track's FootprintChecker (None: a track without a map, nothing to check)."""
    if checker is None:
        return
    # the signed distance is sqrt(2)-Lipschitz (pwl/core/trackcheck.py): below -sqrt(2) x the box's
    # half diagonal at its centre, no point of the box is in free space
    buried_below = -np.sqrt(2.0) * 0.5 * float(np.hypot(*size))
    x0, y0, x1, y1 = checker.occ.extent
    for name, centres in layouts.items():
        if not len(centres):
            continue
        d = checker.field(centres)
        for bad, what in ((~np.isfinite(d), f"is off {track}'s map (it spans x {x0:.1f}..{x1:.1f}, "
                                            f"y {y0:.1f}..{y1:.1f} m)"),
                          (d < buried_below, f"lies wholly inside a wall of {track}")):
            if bad.any():
                k = int(np.argmax(bad))
                raise TrackError(f"{path}: layouts.{name}: box {k} at ({centres[k, 0]:.2f}, {centres[k, 1]:.2f}) "
                                 f"{what}; box centres are metres in the map's frame, on the track")


def _box_size(path: Path, size) -> tuple[float, float]:
    """`size: s` or `size: [w, h]`: finite, > 0 and at most 10 m."""
    sides = [size] if not isinstance(size, list) else size
    if len(sides) not in (1, 2) or not all(is_real(v) and 0 < v <= 10 for v in sides):
        raise TrackError(f"{path}: size: expected s or [w, h] in metres, each in (0, 10], got {size!r}")
    return (float(sides[0]), float(sides[-1]))


def random_layout(ref: ReferencePath, count: int, rng: np.random.Generator, start_s: float,
                  min_spacing: float = 3.0, start_clearance: float = 2.0,
                  lateral_jitter: float = 0.0, walls: list[np.ndarray] | None = None,
                  size: tuple[float, float] = (0.35, 0.35), lane: tuple[float, float] | None = None,
                  tries: int = 200, occluded: tuple[float, float] | None = None) -> np.ndarray:
    """`count` box centres on the raceline at random arc lengths, passable if `walls` and `lane` are given.

    Boxes keep `min_spacing` metres of arc length between each other and stay out of
    [start_s - 1, start_s + start_clearance] so the car neither starts inside one nor faces one
    it cannot steer around. `lateral_jitter` moves each box up to that far along the normal.
    With `walls` (polygons) and `lane = (width, length)` (car width + 2 margins, car length), a
    layout is redrawn (same generator) until it is `passable`; TrackError after `tries` draws.

    `occluded = (share, view_m)` (obstacles.occluded_share / occluded_view_m; None: off, no extra
    draws): with probability `share` per layout one box is drawn where the wall hides it, see
    `occluded_layout`.
    """
    if occluded is not None and occluded[0] > 0 and count > 0 and walls is not None \
            and rng.random() < occluded[0]:
        centres = occluded_layout(ref, count, rng, start_s, min_spacing, start_clearance, lateral_jitter,
                                  walls, size, lane, tries, occluded[1])
        if centres is not None:
            return centres
    if walls is None or lane is None or count <= 0:
        return _draw_layout(ref, count, rng, start_s, min_spacing, start_clearance, lateral_jitter)
    segments = wall_segments(walls)
    for _ in range(tries):
        centres = _draw_layout(ref, count, rng, start_s, min_spacing, start_clearance, lateral_jitter)
        if passable(ref, segments, centres, size, lane[0], lane[1]).all():
            return centres
    raise TrackError(f"no passable layout of {count} random obstacles in {tries} draws (a gap of "
                     f"{lane[0]:.2f} m beside every box); lower obstacles.count, lateral_jitter_m or "
                     f"passage_margin_m")


# --------------------------------------------------------------------------- boxes behind wall tips


# Arc lengths (on a 0.05 m grid) whose raceline point is hidden by a wall from the raceline point
# view_m before it, per reference path and (view_m, walls).
_HIDDEN: "weakref.WeakKeyDictionary[ReferencePath, dict[tuple, np.ndarray]]" = weakref.WeakKeyDictionary()
HIDDEN_GRID_M = 0.05


def sight_blocked(segments: np.ndarray, eye: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Per target (k, 2): a wall segment (m, 2, 2) properly crosses the straight line from `eye` (k, 2 or
    2) to it (touching an end point counts)."""
    eye = np.broadcast_to(np.asarray(eye, dtype=float), np.shape(targets))
    targets = np.asarray(targets, dtype=float)
    if len(segments) == 0 or len(targets) == 0:
        return np.zeros(len(targets), dtype=bool)
    p, r = eye[:, None, :], (targets - eye)[:, None, :]  # sight lines p + t r, t in [0, 1]
    q, w = segments[None, :, 0, :], (segments[:, 1, :] - segments[:, 0, :])[None]  # walls q + u w
    cross = r[..., 0] * w[..., 1] - r[..., 1] * w[..., 0]
    qp = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[..., 0] * w[..., 1] - qp[..., 1] * w[..., 0]) / cross
        u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / cross
    hit = (np.abs(cross) > 1e-12) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    return hit.any(axis=1)


def hidden_arc_lengths(ref: ReferencePath, walls: list[np.ndarray], view_m: float) -> np.ndarray:
    """Arc lengths s (0.05 m grid) where a wall blocks the line of sight from the raceline point at
    s - view_m to the raceline point at s: a box there is hidden until the car is closer than view_m."""
    known = _HIDDEN.setdefault(ref, {})
    key = (float(view_m), len(walls), sum(len(w) for w in walls))
    if key not in known:
        segments = wall_segments(walls)
        s = np.arange(0.0, ref.length, HIDDEN_GRID_M)
        blocked = np.zeros(len(s), dtype=bool)
        for i in range(0, len(s), 256):  # memory: lines x segments per block
            chunk = s[i:i + 256]
            blocked[i:i + 256] = sight_blocked(segments, ref.sample(chunk - view_m)[:, :2], ref.sample(chunk)[:, :2])
        known[key] = s[blocked]
    return known[key]


def occluded_layout(ref: ReferencePath, count: int, rng: np.random.Generator, start_s: float,
                    min_spacing: float, start_clearance: float, lateral_jitter: float, walls: list[np.ndarray],
                    size: tuple[float, float], lane: tuple[float, float] | None, tries: int,
                    view_m: float) -> np.ndarray | None:
    """A layout of `count` boxes of which the first is hidden: seen from the raceline point `view_m`
    before it (in arc length), a wall blocks the line of sight to its centre (boxes past a wall's tip,
    around a hairpin's divider, behind an inner corner). Drawn by rejection from the same generator: the
    hidden box uniformly over the hidden arc lengths outside the start's keep-out (then the jitter),
    the others as `random_layout` places them, the one nearest the hidden box replaced by it; kept if
    the boxes are `min_spacing` apart, the hidden one still hidden and (with `lane`) every box passable.
    None if the track has no hidden arc length or `tries` draws found none (then a plain layout)."""
    hidden = hidden_arc_lengths(ref, walls, view_m)
    ahead = np.array([ref.advance(start_s, s) for s in hidden]) if len(hidden) else hidden
    hidden = hidden[~((ahead >= -1.0) & (ahead <= start_clearance))]
    if len(hidden) == 0:
        return None
    segments = wall_segments(walls)
    for _ in range(tries):
        s0 = float(hidden[rng.integers(len(hidden))])
        pt = ref.sample(np.array([s0]))
        box = pt[0, :2].copy()
        if lateral_jitter > 0:
            box += rng.uniform(-lateral_jitter, lateral_jitter) * left_normals(pt[:, 3])[0]
        centres = _draw_layout(ref, count, rng, start_s, min_spacing, start_clearance, lateral_jitter)
        s_all = np.array([ref.project(c)[0] for c in centres])
        gap = np.abs([ref.advance(s0, s) for s in s_all])
        k = int(np.argmin(gap))
        others = np.delete(centres, k, axis=0)
        centres = np.concatenate([box[None], others])
        s_others = np.delete(s_all, k)
        if len(s_others) and np.min(np.abs([ref.advance(s0, s) for s in s_others])) < min_spacing - 1e-9:
            continue
        eye = ref.sample(np.array([s0 - view_m]))[0, :2]
        if not sight_blocked(segments, eye, box[None])[0]:
            continue
        if lane is None or passable(ref, segments, centres, size, lane[0], lane[1]).all():
            return centres
    return None


def _draw_layout(ref: ReferencePath, count: int, rng: np.random.Generator, start_s: float,
                 min_spacing: float, start_clearance: float, lateral_jitter: float) -> np.ndarray:
    """One draw of `random_layout` (no passability check)."""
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


# Arc lengths of fixed layouts' boxes per reference path (a reset may test many start poses).
_PROJECTED: "weakref.WeakKeyDictionary[ReferencePath, dict[bytes, list[float]]]" = weakref.WeakKeyDictionary()


def start_is_clear(ref: ReferencePath, start_s: float, obstacles: np.ndarray,
                   start_clearance: float = 2.0) -> bool:
    """True if no obstacle projects into [start_s - 1, start_s + start_clearance] of arc length."""
    obstacles = np.asarray(obstacles, dtype=float)
    known = _PROJECTED.setdefault(ref, {})
    key = obstacles.tobytes() + bytes(str(obstacles.shape), "ascii")
    if key not in known:
        if len(known) > 64:  # random layouts never repeat: keep the cache small
            known.clear()
        known[key] = [ref.project(c)[0] for c in obstacles]
    for s_obs in known[key]:
        ahead = ref.advance(start_s, s_obs)
        if -1.0 <= ahead <= start_clearance:
            return False
    return True


# --------------------------------------------------------------------------- passability


def wall_segments(walls: list[np.ndarray]) -> np.ndarray:
    """All edges (k, 2, 2) of the closed wall polygons."""
    segs = [np.stack([w, np.roll(w, -1, axis=0)], axis=1) for w in walls if len(w) >= 2]
    return np.concatenate(segs) if segs else np.zeros((0, 2, 2))


def side_lanes(ref: ReferencePath, centre: np.ndarray, size: tuple[float, float], width: float,
               length: float) -> tuple[np.ndarray, np.ndarray]:
    """The two lanes (4, 2) beside a box, left then right of the raceline's direction at the box.

    A lane is `width` wide from the box's edge outwards along the raceline's normal and
    (box extent + `length`) long along its tangent, centred on the box.
    """
    s, _, _ = ref.project(centre)
    theta = ref.sample(np.array([s]))[0, 3]
    t = np.array([np.cos(theta), np.sin(theta)])
    n = np.array([-t[1], t[0]])
    hx, hy = 0.5 * size[0], 0.5 * size[1]
    ext_n = hx * abs(n[0]) + hy * abs(n[1])  # the axis-aligned box's half extent along n (and t)
    half_len = 0.5 * (2 * (hx * abs(t[0]) + hy * abs(t[1])) + length)
    lanes = []
    for side in (1.0, -1.0):
        v0, v1 = side * ext_n, side * (ext_n + width)
        corners = [(u, v) for u, v in ((-half_len, v0), (half_len, v0), (half_len, v1), (-half_len, v1))]
        lanes.append(np.array([centre + u * t + v * n for u, v in corners]))
    return lanes[0], lanes[1]


def _segments_hit_rect(segs: np.ndarray, origin: np.ndarray, t: np.ndarray, n: np.ndarray,
                       u_lim: tuple[float, float], v_lim: tuple[float, float]) -> bool:
    """Any segment (k, 2, 2) meets the rectangle u in u_lim, v in v_lim of the frame (origin, t, n)."""
    if len(segs) == 0:
        return False
    rel = segs - origin
    u, v = rel @ t, rel @ n  # (k, 2) endpoint coordinates
    # Liang-Barsky clipping of every segment against the rectangle, vectorised.
    t0, t1 = np.zeros(len(segs)), np.ones(len(segs))
    for p0, d, lo, hi in ((u[:, 0], u[:, 1] - u[:, 0], *u_lim), (v[:, 0], v[:, 1] - v[:, 0], *v_lim)):
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = (lo - p0) / d, (hi - p0) / d
        parallel = np.abs(d) < 1e-12
        inside = (p0 >= lo) & (p0 <= hi)
        enter = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(a, b))
        leave = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(a, b))
        t0, t1 = np.maximum(t0, enter), np.minimum(t1, leave)
    return bool(np.any(t0 <= t1))


def _boxes_hit_rect(others: np.ndarray, size: tuple[float, float], origin: np.ndarray, t: np.ndarray,
                    n: np.ndarray, u_lim: tuple[float, float], v_lim: tuple[float, float]) -> bool:
    """Any axis-aligned box (centres (k, 2)) overlaps the rectangle (separating axis test, 4 axes)."""
    if len(others) == 0:
        return False
    hx, hy = 0.5 * size[0], 0.5 * size[1]
    rect = np.array([origin + u * t + v * n for u in u_lim for v in v_lim])  # (4, 2)
    for axis in (t, n):  # the rectangle's axes: box projection vs the rectangle's interval
        c = (others - origin) @ axis
        r = hx * abs(axis[0]) + hy * abs(axis[1])
        lim = u_lim if axis is t else v_lim
        apart = (c + r < lim[0]) | (c - r > lim[1])
        others = others[~apart]
        if len(others) == 0:
            return False
    for k, h in ((0, hx), (1, hy)):  # the boxes' axes x, y
        lo, hi = rect[:, k].min(), rect[:, k].max()
        apart = (others[:, k] + h < lo) | (others[:, k] - h > hi)
        others = others[~apart]
        if len(others) == 0:
            return False
    return True


def passable(ref: ReferencePath, segments: np.ndarray, centres: np.ndarray, size: tuple[float, float],
             width: float, length: float) -> np.ndarray:
    """Per box (k,): a lane `width` wide and (box + `length`) long beside it on at least one side is
    free of walls and of the other boxes (so boxes closer than `length` are passed as one)."""
    centres = np.asarray(centres, dtype=float).reshape(-1, 2)
    ok = np.zeros(len(centres), dtype=bool)
    for i, c in enumerate(centres):
        others = np.delete(centres, i, axis=0)
        on_line = ref.sample(np.array([ref.project(c)[0]]))[0, :2]  # where the car meets the box
        for lane in side_lanes(ref, c, size, width, length):
            origin = lane[0]
            t = (lane[1] - lane[0]) / np.linalg.norm(lane[1] - lane[0])
            n = (lane[3] - lane[0]) / np.linalg.norm(lane[3] - lane[0])
            u_lim = (0.0, float(np.linalg.norm(lane[1] - lane[0])))
            v_lim = (0.0, float(np.linalg.norm(lane[3] - lane[0])))
            if not (_segments_hit_rect(segments, origin, t, n, u_lim, v_lim)
                    or _boxes_hit_rect(others, size, origin, t, n, u_lim, v_lim)
                    or _beyond_a_wall(segments, on_line, lane.mean(axis=0))):
                ok[i] = True
                break
    return ok


def _beyond_a_wall(segments: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether a wall segment crosses the way from `a` (the raceline at a box) to `b` (a lane's centre):
    a lane clear of walls can still lie behind one (beside a box wider than the corridor, or on the
    other side of a thin wall), where no car gets to."""
    d = b - a
    length = float(np.hypot(*d))
    if length < 1e-9:
        return False
    t = d / length
    return _segments_hit_rect(segments, a, t, np.array([-t[1], t[0]]), (0.0, length), (0.0, 0.0))
