"""What a crash hit and what kind of failure it was: the contact geometry of the car's footprint
against boxes and walls (which object, which side of the car), where the student's and the teacher's
offsets diverged, and the failure kinds of `python -m pwl.failures` (pwl/app/results/failures.py)."""
from __future__ import annotations

import math
from typing import Any

import numpy as np

GAP_STEPS = 2  # agreeing planning steps allowed inside one divergence
LATE_STEPS = 2  # the student's plan clears a box this many planning steps after the teacher's: late
SIDE_M = 0.05  # a plan whose centre line never moves this far off the box's centre chose no side


# --------------------------------------------------------------------------- what was hit


def _clip_to_rect(p0: np.ndarray, p1: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Liang-Barsky: the parts of segments p0 -> p1 (m, 2) inside the rectangle [lo, hi]; (a, b, inside)."""
    d = p1 - p0
    t0, t1 = np.zeros(len(p0)), np.ones(len(p0))
    ok = np.ones(len(p0), dtype=bool)
    for axis in (0, 1):
        for p, q in ((-d[:, axis], p0[:, axis] - lo[axis]), (d[:, axis], hi[axis] - p0[:, axis])):
            parallel = np.abs(p) < 1e-15
            ok &= ~(parallel & (q < 0))
            with np.errstate(divide="ignore", invalid="ignore"):
                r = np.where(parallel, 0.0, q / np.where(parallel, 1.0, p))
            t0 = np.where(~parallel & (p < 0), np.maximum(t0, r), t0)
            t1 = np.where(~parallel & (p > 0), np.minimum(t1, r), t1)
    ok &= t0 <= t1
    return p0 + t0[:, None] * d, p0 + t1[:, None] * d, ok


def _rect_segment_distance(p0: np.ndarray, p1: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance (m,) from segments to the rectangle [lo, hi] when they do not cross it (the segment's end
    points to the rectangle, the rectangle's corners to the segment)."""
    def to_rect(pts):
        e = np.maximum(np.maximum(lo - pts, pts - hi), 0.0)
        return np.hypot(e[:, 0], e[:, 1])

    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    d = p1 - p0
    dd = np.maximum((d * d).sum(axis=1), 1e-30)
    best = np.minimum(to_rect(p0), to_rect(p1))
    for c in corners:
        t = np.clip(((c - p0) * d).sum(axis=1) / dd, 0.0, 1.0)
        foot = p0 + t[:, None] * d
        best = np.minimum(best, np.hypot(*(foot - c).T))
    return best


def contact(pose: tuple[float, float, float], vehicle, boxes: np.ndarray, box_size, walls: list[np.ndarray],
            opponents: np.ndarray | None = None) -> dict[str, Any]:
    """What the car's footprint at `pose` touches: `hit` ("box", "wall" or "opponent"), `box` (its index;
    for an opponent, the opponent's), `side` of the car (front, left, right, rear: the car edge nearest to
    the centre of what lies inside the footprint), `point` (world x, y), `also` (the other kinds of object
    touching too, or ""), `depth` (length of the object's outline inside the footprint, 0 when nothing
    overlaps: then the nearest object, `gap` away). `opponents` (k, 6): each opponent car's x, y, theta
    (rear axle), front, rear and half width, as the step records keep them."""
    x, y, th = (float(v) for v in pose)
    c, s = math.cos(th), math.sin(th)
    front, rear, half = vehicle.length - vehicle.rear_overhang, vehicle.rear_overhang, vehicle.width / 2
    lo, hi = np.array([-rear, -half]), np.array([front, half])

    def local(pts):  # world -> car frame (rear axle, x forward, y left)
        d = np.asarray(pts, dtype=float).reshape(-1, 2) - (x, y)
        return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])

    objects: list[tuple[str, int, np.ndarray, np.ndarray]] = []  # kind, index, segment starts, ends (car frame)
    hx, hy = float(box_size[0]) / 2, float(box_size[1]) / 2
    for i, (bx, by) in enumerate(np.asarray(boxes, dtype=float).reshape(-1, 2)):
        corners = local([[bx - hx, by - hy], [bx + hx, by - hy], [bx + hx, by + hy], [bx - hx, by + hy]])
        objects.append(("box", i, corners, np.roll(corners, -1, axis=0)))
    cars = []  # per opponent: its rear axle (world), its frame's axes (rows: forward, left), its extent lo, hi
    for k, (ox, oy, oth, ofront, orear, ohalf) in enumerate(np.asarray(
            opponents if opponents is not None else np.zeros((0, 6)), dtype=float).reshape(-1, 6)):
        axes = np.array([[math.cos(oth), math.sin(oth)], [-math.sin(oth), math.cos(oth)]])
        cars.append(((ox, oy), axes, (-orear, -ohalf), (ofront, ohalf)))
        corners = local(np.array([[ofront, ohalf], [-orear, ohalf], [-orear, -ohalf], [ofront, -ohalf]]) @ axes
                        + (ox, oy))
        objects.append(("opponent", k, corners, np.roll(corners, -1, axis=0)))
    if walls:
        a = np.vstack([local(w) for w in walls])
        b = np.vstack([local(np.roll(np.asarray(w, dtype=float), -1, axis=0)) for w in walls])
        objects.append(("wall", -1, a, b))
    scored = []
    for kind, index, a, b in objects:
        p, q, inside = _clip_to_rect(a, b, lo, hi)
        pts = [p[inside], q[inside]]
        lengths = np.hypot(*(q[inside] - p[inside]).T)
        if kind in ("box", "opponent"):  # car corners inside it count too (its edges may lie wholly outside the car)
            car = np.array([[front, half], [-rear, half], [-rear, -half], [front, -half]])
            world = np.column_stack([x + c * car[:, 0] - s * car[:, 1], y + s * car[:, 0] + c * car[:, 1]])
            if kind == "box":
                bx, by = np.asarray(boxes, dtype=float).reshape(-1, 2)[index]
                within = (np.abs(world[:, 0] - bx) <= hx) & (np.abs(world[:, 1] - by) <= hy)
            else:
                origin, axes, o_lo, o_hi = cars[index]
                u = (world - origin) @ axes.T  # the car's corners in the opponent's frame
                within = np.all((u >= o_lo) & (u <= o_hi), axis=1)
            pts.append(car[within])
        pts = np.vstack(pts)
        depth = float(lengths.sum()) + 1e-3 * len(pts)
        if len(pts):
            scored.append((depth, 0.0, kind, index, pts.mean(axis=0)))
        else:  # the nearest segment; the footprint's point nearest to it
            gaps = _rect_segment_distance(a, b, lo, hi)
            j = int(np.argmin(gaps))
            d = b[j] - a[j]
            feet = [a[j] + np.clip(((q - a[j]) @ d) / max(float(d @ d), 1e-30), 0.0, 1.0) * d
                    for q in (lo, hi, (lo[0], hi[1]), (hi[0], lo[1]))]
            cands = np.array([a[j], b[j], *feet])
            near = np.clip(cands, lo, hi)
            i = int(np.argmin(np.hypot(*(cands - near).T)))
            scored.append((0.0, float(gaps[j]), kind, index, near[i]))
    if not scored:
        raise ValueError("the track has no walls and the episode no boxes: nothing to collide with")
    touching = [sc for sc in scored if sc[0] > 0]
    best = max(touching, key=lambda sc: sc[0]) if touching else min(scored, key=lambda sc: sc[1])
    depth, gap, kind, index, (u, v) = best
    edges = {"front": front - u, "left": half - v, "right": v + half, "rear": u + rear}
    side = min(edges, key=lambda k: abs(edges[k]))
    also = sorted({sc[2] for sc in touching if sc[2] != kind})
    return {"hit": kind, "box": index if kind in ("box", "opponent") else None, "side": side,
            "point": (x + c * u - s * v, y + s * u + c * v), "also": ",".join(also), "depth": depth, "gap": gap}


# --------------------------------------------------------------------------- divergence and kinds


def divergence(diff: np.ndarray, crash: int, threshold: float, gap: int = GAP_STEPS) -> tuple[int | None, int | None]:
    """(start of the last divergence before the crash, first diverged step): steps k <= crash with
    diff[k] > threshold; the last divergence is the run of such steps, up to `gap` agreeing steps apart,
    whose last step is at most `gap` steps before the crash (None if the plans agree there)."""
    over = [k for k in range(crash + 1) if diff[k] > threshold]
    if not over:
        return None, None
    first = over[0]
    if crash - over[-1] > gap:
        return None, first
    start = over[-1]
    for k in reversed(over[:-1]):
        if start - k > gap + 1:
            break
        start = k
    return start, first


class Stations:
    """Arc lengths along the raceline of each planning step's horizon points, and lookups at a point."""

    def __init__(self, ref, frames: list[dict[str, Any]]):
        self.ref, self.L = ref, ref.length
        self.s0 = np.empty(len(frames))
        self.rel = []  # per step: stations minus the first, (H,), increasing
        for k, f in enumerate(frames):
            hp = np.asarray(f["horizon_path"], dtype=float)
            s = np.array([ref.project(p)[0] for p in hp])
            rel = np.mod(s - s[0], self.L)
            rel[0] = 0.0
            self.s0[k] = s[0]
            self.rel.append(np.maximum.accumulate(rel))

    def ahead(self, k: int, s: float) -> float:
        """How far `s` lies ahead of step k's first horizon point, in [0, L)."""
        return float(np.mod(s - self.s0[k], self.L))

    def at(self, k: int, s: float, offsets: np.ndarray) -> float | None:
        """The offset of a plan of step k at arc length s (linear between stations; None beyond the horizon)."""
        d, rel = self.ahead(k, s), self.rel[k]
        if d > rel[-1]:
            return None
        return float(np.interp(d, rel, offsets))


def signed_ahead(ref, s_from: float, s_to: float) -> float:
    """s_to - s_from along the loop, in (-L/2, L/2]."""
    d = np.mod(s_to - s_from, ref.length)
    return float(d - ref.length if d > ref.length / 2 else d)


def box_extent(ref, s: float, size) -> float:
    """Half the extent of an axis-aligned box across the raceline at arc length s."""
    th = float(ref.sample(np.array([s]))[0, 3])
    return 0.5 * float(size[0]) * abs(math.sin(th)) + 0.5 * float(size[1]) * abs(math.cos(th))


def box_pass(stations: Stations, crash: int, s_b: float, l_b: float, need: float, student: np.ndarray,
             teacher: np.ndarray) -> dict[str, Any]:
    """How student and teacher plans pass the box at (s_b, l_b) over the approach (the steps up to the crash
    whose horizon reached it): sides (+1 left, -1 right), the first step each plan clears it by `need`
    (half the box's and the car's widths), their largest planned margins on the teacher's side."""
    steps, o_s, o_t = [], [], []
    for k in range(crash + 1):
        a, b = stations.at(k, s_b, student[k]), stations.at(k, s_b, teacher[k])
        if a is not None and b is not None:
            steps.append(k)
            o_s.append(a)
            o_t.append(b)
    if not steps:
        return {}
    o_s, o_t = np.array(o_s) - l_b, np.array(o_t) - l_b  # planned lateral position relative to the box

    def side(rel: np.ndarray) -> int | None:
        wide = np.abs(rel) >= need  # plans that pass beside it: the last one decides; else the widest,
        pick = np.flatnonzero(wide)[-1] if wide.any() else int(np.argmax(np.abs(rel)))
        if abs(rel[pick]) < SIDE_M:  # unless no plan moves off the box's centre: no side chosen
            return None
        return 1 if rel[pick] > 0 else -1

    side_t, side_s = side(o_t), side(o_s)
    ref_side = side_t or side_s or 1  # margins are measured on the teacher's side (else the student's)
    margin_t, margin_s = ref_side * o_t - need, ref_side * o_s - need

    def clears(margin: np.ndarray) -> int | None:
        hit = np.flatnonzero(margin >= 0)
        return steps[int(hit[0])] if len(hit) else None

    return {"teacher_side": side_t, "student_side": side_s, "teacher_clears_step": clears(margin_t),
            "student_clears_step": clears(margin_s), "teacher_margin_m": float(margin_t.max()),
            "student_margin_m": float(margin_s.max()), "approach": steps}


def classify(hit: dict[str, Any], passing: dict[str, Any], late_steps: int = LATE_STEPS) -> str:
    """The failure kind (module docstring) from `contact`'s hit and `box_pass`'s comparison (or, for a wall,
    `passing["far_side"]`)."""
    if hit["hit"] == "opponent":
        return "opponent"
    if hit["hit"] == "wall":
        return "wall_far_side" if passing.get("far_side") else "other"
    if not passing or passing["teacher_side"] is None:
        return "other"
    if passing["student_side"] is not None and passing["student_side"] != passing["teacher_side"]:
        return "wrong_side"
    t, s = passing["teacher_clears_step"], passing["student_clears_step"]
    if t is not None and (s is None or s - t >= late_steps) and hit["side"] == "front":
        return "late_reaction"
    return "clip_corner"
