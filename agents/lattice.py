"""The `lattice` agent: a sampling (Frenet-style) local planner in the policy's action space.

It sees only what a policy with `env.observation: [lidar, horizon_path, ...]` sees: the lidar
ranges and the horizon path in the car frame (no obstacle list, no pose). Per planning step:

1. lidar hits -> car-frame points (beam i at -fov/2 + i fov/(n-1), `lidar_offset` ahead of the
   rear axle); consecutive hits closer than `join_m` are joined by extra points (walls are seen
   at grazing angles with gaps of ~1 m between beams; a box's edge and the wall behind it are not
   joined);
2. every point -> Frenet coordinates (s along the horizon path, l along its left normal), then
   an occupancy grid of rows `ds` m apart in s and lateral bins `dl` m wide;
3. candidates: quintic transitions from the car's own lateral offset and heading to each of
   `targets` lateral offsets over each of `transitions` metres, held, and (for each of
   `holds`) back to 0 over the same length; sampled at the H horizon stations = the action;
4. each candidate's executed path (the controller interpolates the H offsets linearly) sweeps
   the car's footprint (width, front/rear from the rear axle) along s; its clearance is the
   smallest lateral gap between the swept footprint and an occupied bin over all rows, negative
   when a point lies inside;
5. cost = collision (clearance below `margin_m`, so a blocked corridor still ranks candidates by
   how little they collide) + soft clearance + mean |offset| + smoothness (second differences)
   + consistency with the previous plan shifted by one planning step; the cheapest wins.

Everything is numpy over all candidates at once (0.78 ms per step on the 2-core VM, `python -m pwl.bench`:
`lattice_plan_us`).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from pwl.core.errors import UserError
from pwl.core.interfaces import Agent, VehicleParams
from pwl.core.obs_layout import ObsSpecError, spec_layout
from pwl.core.planning import candidate_offsets, start_state
from pwl.core.registry import register
from pwl.core.perception import frenet, obstacle_beams, segments as _segments, start_curvature
from agents.lattice_geometry import _sliding, quintic_basis, swerve_ratios
from agents.lattice_params import LatticeParams
from agents.tracking import MotionTracker, ego_advance, space_time_points


def path_turn(path: np.ndarray) -> float:
    """How far the horizon path (H, 2) turns: |heading of its last segment - heading of its first| [rad]."""
    d = np.diff(path, axis=0)
    a0, a1 = math.atan2(d[0, 1], d[0, 0]), math.atan2(d[-1, 1], d[-1, 0])
    return abs(math.remainder(a1 - a0, 2 * math.pi))


class LatticeError(UserError):
    """The observation does not contain what the planner needs."""


def observation_slices(obs_spec: dict[str, Any]) -> dict[str, slice]:
    """{component: slice} of the observation vector, from obs_spec (`obs_slices`, or the sizes).

    With `lidar_history` (k scans, newest first) and no `lidar`, "lidar" is the newest scan of it."""
    if "obs_slices" in obs_spec:
        return {k: slice(int(a), int(b)) for k, (a, b) in obs_spec["obs_slices"].items()}
    try:
        out = {name: slice(start, start + size) for name, start, size in spec_layout(obs_spec)}
    except ObsSpecError as e:
        raise LatticeError(str(e)) from None
    beams = int(obs_spec["lidar_beams"])
    if "lidar" not in out and "lidar_history" in out:
        out["lidar"] = slice(out["lidar_history"].start, out["lidar_history"].start + beams)
    return out


@register("agent", "lattice")
class LatticeAgent(Agent):
    """Sampling local planner on the lidar scan and the horizon path (see the module docstring)."""

    Params = LatticeParams

    def __init__(self, obs_spec: dict[str, Any], action_dim: int, seed: int = 0, **params: Any):
        super().__init__(obs_spec, action_dim, **params)
        names = list(obs_spec.get("observation", []))
        missing = [n for n in ("lidar", "horizon_path") if n not in names and not (n == "lidar" and "lidar_history" in names)]
        if missing:
            raise LatticeError(f"agent lattice needs {' and '.join(missing)} in env.observation (has {names})")
        p = self.params
        sl = observation_slices(obs_spec)
        self._lidar, self._path = sl["lidar"], sl["horizon_path"]
        self.H = int(obs_spec["horizon"])
        self.with_speed = obs_spec.get("action") == "offsets_speed"  # + a speed ratio (env.action)
        if p.swerve_lat_accel_mps2 is not None and not self.with_speed:
            raise LatticeError("agent lattice: swerve_lat_accel_mps2 sets the speed of a swerve, which needs a speed "
                               "entry in the action (env.action: offsets_speed)")
        if self.H + self.with_speed != self.action_dim:
            raise LatticeError(f"horizon {self.H}{' + 1 speed entry' if self.with_speed else ''} != action_dim "
                               f"{self.action_dim}")
        beams, fov = int(obs_spec["lidar_beams"]), math.radians(float(obs_spec["lidar_fov_deg"]))
        angles = np.linspace(-fov / 2, fov / 2, beams) if beams > 1 else np.zeros(1)
        self._cos, self._sin = np.cos(angles), np.sin(angles)
        self._dtheta = fov / max(beams - 1, 1)
        self._lidar_offset = float(obs_spec.get("lidar_offset", 0.0))
        self._range = float(obs_spec["lidar_range"])
        veh = obs_spec["vehicle"]
        wheelbase = float(veh["lf"]) + float(veh["lr"])
        self.rear = 0.5 * (float(veh["length"]) - wheelbase)
        self.front = float(veh["length"]) - self.rear
        self.half_width = 0.5 * float(veh["width"])
        self.max_offset = float(obs_spec["max_offset"])
        speed, hz = obs_spec.get("speed"), float(obs_spec.get("planner_hz", 10.0))
        self._step_m = (float(speed) if speed else 2.0) / hz  # arc length driven per planning step
        # Candidate parameters (target d, transition L, hold) flattened.
        lat = min(p.max_lateral_m, self.max_offset)
        d = np.linspace(-lat, lat, p.targets) if p.targets > 1 else np.zeros(1)
        if not np.any(np.isclose(d, 0.0)):
            d = np.append(d, 0.0)
        D, L, Hd = np.meshgrid(d, np.asarray(p.transitions, float), np.asarray(p.holds, float), indexing="ij")
        keep = ~((D == 0.0) & (Hd < 1e8))  # returning from 0 to 0 is the same plan
        self._d, self._L, self._hold = D[keep], L[keep], Hd[keep]
        # Join points between consecutive beams (fractions strictly inside each pair).
        self._join = np.linspace(0.0, 1.0, 5)[1:-1]
        # Stations of the horizon points: evenly spaced over speed x predict_time when the speed is
        # fixed (then the candidate basis is computed once); else measured on each path.
        reach = (float(speed) * float(obs_spec["predict_time"])) if speed and "predict_time" in obs_spec else None
        self._stations = np.linspace(0.0, reach, self.H) if reach else None
        self.n_bins = int(round(2 * p.lateral_range_m / p.dl))
        self._window = int(math.ceil((self.front + self.rear) / p.ds)) + 1
        self._table = np.concatenate([[-1e3], (np.arange(self.n_bins) + 0.5) * p.dl - p.lateral_range_m,
                                      [1e3]]).astype(np.float32)
        self._cache_key: tuple | None = None
        self._cache: tuple = ()
        self._fine: tuple | None = None  # (stations, length, tables) of _swerve_ratios
        self._rows: np.ndarray | None = None
        self.prev: np.ndarray | None = None
        self.prev_target: float | None = None
        self.last: dict[str, Any] = {}
        self._dt = 1.0 / hz
        self._predict_time = float(obs_spec.get("predict_time", 1.0))
        self.tracker = MotionTracker(self._dt) if p.motion else None
        self._point_cluster = np.zeros(0, int)
        self.speed_ratio = 1.0  # the speed entry of the last action (env.action: offsets_speed)
        # the speed levels `_choose_speed` tries behind a mover, fastest first (the candidates head's classes too)
        self.speed_levels = sorted(set(p.speed_levels) | {1.0}, reverse=True)
        self._speed = sl.get("ego_speed")  # observation ego_speed: the tracker's own motion from it
        self._ego_speed: float | None = None
        self.last_tracks: list = []
        self.closed_loop = self.new_closed_loop() if p.closed_loop_checks > 0 else None
        self.closed_loop_stats = {"checked": 0, "rollouts": 0, "changed": 0}

    def new_closed_loop(self):
        """The closed-loop rollouts of this planner's car and Pure Pursuit (agents/closed_loop.py)."""
        from agents.closed_loop import ClosedLoop

        p = self.params
        la = p.tracking_lookahead_m if p.tracking_lookahead_m > 0 else 0.8
        return ClosedLoop(VehicleParams.of(self.obs_spec["vehicle"]), la, 0.8 * self._predict_time,
                          p.closed_loop_dt, self._dt)

    def path_points(self, ranges: np.ndarray, path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`points` of the scan near the car-frame horizon path (H, 2): what `plan` plans against."""
        reach = self.params.lateral_range_m + self.front
        return self.points(ranges, (path.min(axis=0) - reach, path.max(axis=0) + reach))

    def observed_speed(self, obs: np.ndarray) -> float | None:
        """The car's own speed from the observation (`ego_speed`), None without it."""
        return float(obs[self._speed][0]) if self._speed is not None else None

    @property
    def candidates(self) -> int:
        return len(self._d)

    def reset(self) -> None:
        self.prev = None
        self.prev_target = None
        self.speed_ratio = 1.0
        if self.tracker is not None:
            self.tracker.reset()
        if self.closed_loop is not None:
            self.closed_loop.reset()
        self.closed_loop_stats = {k: 0 for k in self.closed_loop_stats}

    @property
    def stats(self) -> dict[str, int]:
        """Per-episode counters (episodes.csv `agent_*`): the closed-loop check's, when it is on."""
        return {f"closed_loop_{k}": v for k, v in self.closed_loop_stats.items()} if self.closed_loop is not None else {}

    # ---------------------------------------------------------------- perception

    def points(self, ranges: np.ndarray, box: tuple[np.ndarray, np.ndarray] | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """Lidar hits (k, 2) in the car frame with joining points along walls, and which are obstacles.

        Consecutive hits closer than `join_m` form a cluster; a cluster no longer than
        `obstacle_extent_m` is an obstacle (a box), the rest is wall. No-return beams are dropped.
        """
        r = np.asarray(ranges, dtype=float)
        x = self._lidar_offset + r * self._cos
        y = r * self._sin
        hit = r < self._range * 0.999
        pts = np.column_stack([x, y])
        a, b = pts[:-1], pts[1:]
        step = b - a
        joined = hit[:-1] & hit[1:] & (np.einsum("ij,ij->i", step, step) < self.params.join_m ** 2)
        p = self.params
        cluster, small_beam = obstacle_beams(r, pts, hit, self._range, self._dtheta, p.cluster_gap_m,
                                             p.occlusion_jump_m, p.obstacle_extent_m)
        keep = hit
        if box is not None:  # only what is near the horizon path (pairs: if either end is near)
            near = np.all((pts > box[0] - self.params.join_m) & (pts < box[1] + self.params.join_m), axis=1)
            keep = hit & near
            joined = joined & near[:-1] & near[1:]
        a, b = a[joined], b[joined]
        extra = (a[:, None, :] + self._join[None, :, None] * (b - a)[:, None, :]).reshape(-1, 2)
        small_extra = np.repeat((small_beam[:-1] & small_beam[1:])[joined], len(self._join))
        # the obstacle cluster of every point (-1: wall), for the motion tracker
        ids = np.where(small_beam, cluster, -1)
        self._point_cluster = np.concatenate([ids[keep], np.repeat(np.where(small_extra[::len(self._join)],
                                                                            ids[:-1][joined], -1), len(self._join))])
        return np.vstack([pts[keep], extra]), np.concatenate([small_beam[keep], small_extra])

    @staticmethod
    def frenet(points: np.ndarray, path: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, l) of points on the polyline `path` (H, 2) (ends extended), and the stations of its points."""
        return frenet(points, path)

    # ---------------------------------------------------------------- planning

    def candidate_offsets(self, S: np.ndarray, e: float, slope: float, rows=None) -> np.ndarray:
        """Offsets (C, len(S)) of every candidate at stations S, starting at lateral e with de/ds = slope
        (`rows`: only those candidates, e.g. one index)."""
        P0, P1, P2 = self._basis(S)
        if rows is not None:
            P0, P1, P2 = P0[rows], P1[rows], P2[rows]
        return candidate_offsets(P0, P1, P2, e, slope, self.max_offset)

    def path_candidates(self, path: np.ndarray, rows=None) -> np.ndarray:
        """The candidates' offsets for a car-frame horizon path (H, 2), as `plan` computes them."""
        S = self._stations if self._stations is not None else _segments(path)[2]
        return self.candidate_offsets(S, *start_state(path), rows=rows)

    def _basis(self, S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Candidates are linear in the start state: offsets = P0 + e P1 + slope P2 (cached per stations)."""
        key = tuple(np.round(S, 2))
        if self._cache_key != key:
            P0, P1, P2 = self._tables(np.asarray(key))
            grid = self._grid(np.asarray(key))
            for k in ("M", "me", "ms"):  # the (candidates x rows) arithmetic in float32: half the memory traffic
                grid[k] = grid[k].astype(np.float32)
            self._cache_key, self._cache = key, (P0.astype(np.float32), P1.astype(np.float32), P2.astype(np.float32),
                                                 grid)
        return self._cache[:3]

    def _tables(self, S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """P0, P1, P2 (C, len(S)) of the candidates at stations S (`_basis`)."""
        d, L, hold = self._d[:, None], self._L[:, None], self._hold[:, None]
        s = S[None, :]
        h0, h1 = quintic_basis(np.clip(s / L, 0.0, 1.0))
        ramp = s <= L + hold
        back = quintic_basis(np.clip((s - L - hold) / L, 0.0, 1.0))[0]  # 1 -> 0
        return (np.where(ramp, d * (1.0 - h0), d * back), np.where(ramp, h0, 0.0) + 0.0 * d,
                np.where(ramp & (s < L), L * h1, 0.0))

    def _grid(self, S: np.ndarray) -> dict[str, Any]:
        """Rows of the occupancy grid and the linear map from the H offsets to every row's footprint."""
        p = self.params
        s_lo = -self.rear - p.ds
        G = int(math.ceil((S[-1] + self.front + p.ds - s_lo) / p.ds)) + 1
        n_win = int(round((self.front + self.rear) / p.ds)) + 1
        k_lo = int(math.floor((s_lo - self.front) / p.ds))
        sig = (np.arange(G + n_win) + k_lo) * p.ds  # car (rear-axle) stations covering every row
        after = sig >= 0
        rows_after = np.nonzero(after)[0]
        M = np.zeros((len(sig), len(S)))  # the car's lateral at its stations = M @ action + e me + slope ms
        me, ms = np.zeros(len(sig)), np.zeros(len(sig))
        if p.tracking_lookahead_m > 0:
            M[rows_after], me[rows_after], ms[rows_after] = self._tracking(S, sig[after])
        else:  # the car on the plan: linear interpolation between the H points
            j = np.clip(np.searchsorted(S, sig[after]) - 1, 0, len(S) - 2)
            w = np.clip((sig[after] - S[j]) / (S[j + 1] - S[j]), 0.0, 1.0)
            M[rows_after, j] = 1 - w
            M[rows_after, j + 1] += w
        s_rows = s_lo + np.arange(G) * p.ds
        first = np.floor((s_rows - self.front - sig[0]) / p.ds + 1e-9).astype(int)
        assert np.all(np.diff(first) == 1) and first[0] >= 0  # a sliding window over the stations
        return {"s_lo": s_lo, "G": G, "M": M, "me": me, "ms": ms, "sig": np.minimum(sig, 0.0), "before": ~after,
                "first": int(first[0]), "n_win": n_win}

    def _tracking(self, S: np.ndarray, stations: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where a Pure Pursuit car (lookahead Ld) drives, linear in the plan and its start state.

        Small-angle pure pursuit: curvature 2 (o(s + Ld) - y - Ld y') / Ld^2, i.e.
        y'' + (2 / Ld) y' + (2 / Ld^2) y = (2 / Ld^2) o(s + Ld), damping 1/sqrt(2); o is the plan
        interpolated linearly between the H stations (held past the last). Integrated once per
        set of stations for unit plans and unit start states (superposition)."""
        L = self.params.tracking_lookahead_m
        H = len(S)
        h = self.params.ds / 4
        n = int(math.ceil(stations.max() / h)) + 1
        s = np.arange(n) * h
        q = np.clip(s + L, S[0], S[-1])
        j = np.clip(np.searchsorted(S, q) - 1, 0, H - 2)
        w = (q - S[j]) / (S[j + 1] - S[j])
        U = np.zeros((n, H + 2))  # inputs of the H unit plans; the start states have none
        U[np.arange(n), j] = 1 - w
        U[np.arange(n), j + 1] += w
        y, v = np.zeros(H + 2), np.zeros(H + 2)
        y[H], v[H + 1] = 1.0, 1.0  # unit start offset, unit start slope
        out = np.empty((n, H + 2))
        k2, k1 = 2.0 / L ** 2, 2.0 / L
        for i in range(n):
            out[i] = y
            v = v + h * (k2 * (U[i] - y) - k1 * v)
            y = y + h * v
        at = np.minimum(np.round(stations / h).astype(int), n - 1)
        rec = out[at]
        return rec[:, :H], rec[:, H], rec[:, H + 1]

    def _clearance(self, occ: np.ndarray, idx: dict[str, np.ndarray], lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Lateral gap (C, G) between each candidate's swept footprint [lo, hi] and the occupied bins of each row.

        Negative when a bin lies inside: minus the overlap of the nearest points below and above
        the footprint's centre (a footprint squeezed into a slot overlaps a little, one inside a
        wall a lot). `idx` holds flat (row, bin) indices of the footprint's edges and centre."""
        NB = self.n_bins
        T = self._table
        ar = np.arange(NB)
        # Lateral position of the first occupied bin at/above each bin, of the last at/below (+-1e3: none).
        up = T[np.minimum.accumulate(np.where(occ, ar, NB)[:, ::-1], axis=1)[:, ::-1] + 1].ravel()
        dn = T[np.maximum.accumulate(np.where(occ, ar, -1), axis=1) + 1].ravel()
        first_up = up.take(idx["lo"])
        inside = first_up <= hi
        gap = np.minimum(up.take(idx["hi1"]) - hi, lo - dn.take(idx["lo1"]))
        half = 0.5 * self.params.dl
        below = dn.take(idx["c"])
        above = up.take(idx["c1"])
        overlap = np.where(below >= lo, below - lo + half, 0.0) + np.where(above <= hi, hi - above + half, 0.0)
        return np.where(inside, -np.maximum(overlap, 1e-3), gap)

    def plan(self, ranges: np.ndarray, path: np.ndarray) -> np.ndarray:
        """Offsets (H,) for a scan and a car-frame horizon path (H, 2)."""
        pts, small = self.path_points(ranges, path)
        s_pts, l_pts, S = self.frenet(pts, path)
        if self._stations is not None:  # the nominal stations (speed x predict_time): one cached basis
            s_pts = s_pts * (self._stations[-1] / max(S[-1], 1e-9))
            S = self._stations
        e, slope = start_state(path)
        moving: list = []
        if self.tracker is not None:  # moving clusters out of the static points, planned against per speed
            s_pts, l_pts, small, moving = self._track(s_pts, l_pts, small, path, S, e, slope)
            if moving:  # the moving clusters are planned against in space-time, not by the closed-loop check
                pts = pts[self._static]
        ctx = self._context(s_pts, l_pts, small, S, e, slope, path)
        if not self.with_speed:
            best, A, cost, clear_w, clear_b = self._choose(ctx, moving, S, 1.0)
            ratio = 1.0
        else:
            best, A, cost, clear_w, clear_b, ratio = self._choose_speed(ctx, moving, S, path)
        if ctx["swerve"] is not None:  # the chosen plan's own swerve speed
            ratio = min(ratio, float(ctx["swerve"][best]))
        if self.closed_loop is not None:
            best = self._closed_loop(best, A, cost, clear_b, pts[small], path, ratio * S[-1] / self._predict_time)
        self.prev_target = float(self._d[best])
        self.speed_ratio = ratio
        self.last = {"clearance": float(min(clear_w[best], clear_b[best])), "wall_clearance": float(clear_w[best]),
                     "box_clearance": float(clear_b[best]), "cost": float(cost[best]), "index": best,
                     "target": float(self._d[best]), "transition": float(self._L[best]),
                     "hold": float(self._hold[best]), "speed_ratio": ratio}
        return A[best].copy()

    def _closed_loop(self, best: int, A: np.ndarray, cost: np.ndarray, clear_b: np.ndarray, boxes: np.ndarray,
                     path: np.ndarray, speed: float) -> int:
        """The plan to drive after the closed-loop check (agents/closed_loop.py): `best` when its modelled box
        clearance is at least `closed_loop_trigger_m`, else the first of the `closed_loop_checks` cheapest plans
        whose simulated car clears the box points by `closed_loop_margin_m` (or the one that clears them most)."""
        p, check = self.params, self.closed_loop
        if clear_b[best] >= p.closed_loop_trigger_m or len(boxes) == 0:
            check.advance(check.rollout(path, A[best], speed, self._ego_speed))
            return best
        order = np.argsort(cost[:-1], kind="stable")[:p.closed_loop_checks]
        chosen, _, n = check.pick(order, A, path, boxes, speed, p.closed_loop_margin_m, self._ego_speed)
        stats = self.closed_loop_stats
        stats["checked"] += 1
        stats["rollouts"] += n
        stats["changed"] += chosen != best
        return chosen

    def _choose_speed(self, ctx: dict[str, Any], moving, S, path):
        """Follow or overtake: each speed level's best plan, costed with its own plan cost (the moving objects met
        at that speed) + w_slow (1 - level) + w_speed_change |level - last level|; the cheapest wins. Levels below
        1 are tried only while every moving object is wholly ahead of the car's front (once beside one, the pass
        is completed at full speed); without moving objects slowing down changes nothing the planner sees. With
        `pass_max_turn_rad`, behind a car a swerving plan costs w_pass more while the horizon `path` turns further."""
        p = self.params
        # slower only behind everything that moves: never brake beside a car being passed (no abort mid-pass)
        behind = bool(moving) and all(float(ss.min()) > self.front + 0.05 for ss, _, _ in moving)
        levels = self.speed_levels if behind else [1.0]
        # no pass of a mover that drives along the track (a car, not a crossing box) started in a bend: follow
        no_pass = (behind and p.pass_max_turn_rad is not None and path_turn(path) > p.pass_max_turn_rad
                   and any(t.vs > 0.25 * S[-1] / self._predict_time for _, _, t in moving))
        best_total, choice = math.inf, None
        for ratio in levels:
            out = self._choose(ctx, moving, S, ratio)
            total = out[2][out[0]] + p.w_slow * (1.0 - ratio) + p.w_speed_change * abs(ratio - self.speed_ratio)
            if no_pass and abs(self._d[out[0]]) >= 0.15:  # a swerve: the start of a pass
                total += p.w_pass
            if total < best_total:
                best_total, choice = total, (*out, ratio)
        return choice

    def _context(self, s_pts, l_pts, small, S, e, slope, path) -> dict[str, Any]:
        """What every speed level shares: the candidates, their swept footprints, the static obstacles' grids
        and the cost terms that do not depend on the moving objects (`_choose` adds them up in order)."""
        p = self.params
        A = self.candidate_offsets(S, e, slope)  # (C, H): the actions
        A = np.vstack([A, np.zeros(self.H)])  # the raceline itself: its wall clearance is trusted
        grid = self._cache[3]
        G, NB = grid["G"], self.n_bins
        if self._rows is None or self._rows.shape[1] != G:
            self._rows = np.arange(G)[None, :]
        g_idx, b_idx, ok = self._cells(s_pts, l_pts, grid)
        walls = np.zeros((G, NB), dtype=bool)
        boxes = np.zeros((G, NB), dtype=bool)
        walls[g_idx[ok & ~small], b_idx[ok & ~small]] = True
        boxes[g_idx[ok & small], b_idx[ok & small]] = True
        # Offsets at every car station (the car's own line before 0), swept over the footprint window.
        O = A @ grid["M"].T + (e * grid["me"] + slope * grid["ms"])[None, :]
        O[:, grid["before"]] += e + slope * grid["sig"][grid["before"]]
        c0, n_win = grid["first"], grid["n_win"]
        lo = _sliding(O, n_win, np.minimum)[:, c0:c0 + G] - self.half_width
        hi = _sliding(O, n_win, np.maximum)[:, c0:c0 + G] + self.half_width
        lo_b = np.minimum(np.maximum(((lo + p.lateral_range_m) / p.dl).astype(int), 0), NB - 1)
        hi_b = np.minimum(np.maximum(((hi + p.lateral_range_m) / p.dl).astype(int), 0), NB - 1)
        base = (np.arange(G) * NB)[None, :]
        c_b = (lo_b + hi_b) // 2
        idx = {"lo": base + lo_b, "hi1": base + np.minimum(hi_b + 1, NB - 1), "lo1": base + np.maximum(lo_b - 1, 0),
               "c": base + c_b, "c1": base + np.minimum(c_b + 1, NB - 1)}
        ctx = {"A": A, "grid": grid, "idx": idx, "lo": lo, "hi": hi, "boxes": boxes, "wall_cost": None,
               "clear_w": np.full(len(A), 10.0)}
        if walls.any():
            rows_w = self._clearance(walls, idx, lo, hi)
            # Per row, never ask for more wall clearance than the raceline itself has there (it was
            # optimised with the walls); where the raceline row is blocked (a box seen as wall), ask it all.
            zero = rows_w[-1]
            need = np.where(zero >= 0.0, np.minimum(p.wall_margin_m, zero - 0.01), p.margin_m)
            ctx["wall_cost"] = p.w_collision * np.maximum(need[None, :] - rows_w, 0.0).max(axis=1)
            ctx["clear_w"] = rows_w.min(axis=1)
        ctx["offset_cost"] = p.w_offset * np.abs(A).mean(axis=1)
        d2 = A[:, 2:] - 2 * A[:, 1:-1] + A[:, :-2]
        ctx["smooth_cost"] = p.w_smooth * (d2 ** 2).sum(axis=1)
        ctx["consistency_cost"] = None
        if self.prev is not None:
            shifted = np.interp(S + self._step_m, S, self.prev)
            ctx["consistency_cost"] = p.w_consistency * np.abs(A - shifted[None, :]).mean(axis=1)
        ctx["swerve"] = self._swerve_ratios(path, S, e, slope) if p.swerve_lat_accel_mps2 is not None else None
        ctx["switch_cost"] = None
        if self.prev_target is not None and abs(self.prev_target) >= 0.15:  # keep the side to pass on
            ctx["switch_cost"] = p.w_switch * ((self._d * self.prev_target < 0) & (np.abs(self._d) >= 0.15))
        return ctx

    def _swerve_ratios(self, path: np.ndarray, S: np.ndarray, e: float, slope: float) -> np.ndarray:
        """Per candidate (and the raceline, last: 1), the speed ratio for swerve_lat_accel_mps2 (agents/
        lattice_geometry.py `swerve_ratios`) on 32 even stations over the horizon (their tables cached per length)."""
        key = round(float(S[-1]), 2)
        if self._fine is None or self._fine[1] != key:
            s_f = np.linspace(0.0, key, 32)
            self._fine = (s_f, key, self._tables(s_f))
        P0, P1, P2 = self._fine[2]
        offsets = candidate_offsets(P0, P1, P2, e, slope, self.max_offset)
        ratio = swerve_ratios(offsets, self._fine[0], path, S, self._predict_time, self.params.swerve_lat_accel_mps2)
        return np.append(ratio, 1.0)

    def _cells(self, s_pts, l_pts, grid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Grid row and lateral bin of every point, and which lie on the grid."""
        p = self.params
        g_idx = np.floor((s_pts - grid["s_lo"]) / p.ds + 0.5).astype(int)
        b_idx = np.floor((l_pts + p.lateral_range_m) / p.dl).astype(int)
        ok = (g_idx >= 0) & (g_idx < grid["G"]) & (b_idx >= 0) & (b_idx < self.n_bins)
        return g_idx, b_idx, ok

    def _choose(self, ctx: dict[str, Any], moving, S, ratio):
        """(best candidate, candidates, costs, wall and box clearances) with the moving objects met at the
        speed `ratio` x the reference (their rows added to the static boxes' grid of `_context`)."""
        p = self.params
        A, idx, lo, hi, boxes = ctx["A"], ctx["idx"], ctx["lo"], ctx["hi"], ctx["boxes"]
        if moving:
            v = ratio * S[-1] / self._predict_time
            extra = [space_time_points(ss, ll, t.vs, t.vl, v, p.moving_length_m, p.ds, self.front, self.rear,
                                       spread=p.lateral_spread_mps) for ss, ll, t in moving]
            g_idx, b_idx, ok = self._cells(np.concatenate([a for a, _ in extra]),
                                           np.concatenate([b for _, b in extra]), ctx["grid"])
            boxes = boxes.copy()
            boxes[g_idx[ok], b_idx[ok]] = True
        cost = np.zeros(len(A))
        clear_w, clear_b = ctx["clear_w"], np.full(len(A), 10.0)
        if ctx["wall_cost"] is not None:
            cost += ctx["wall_cost"]
        if boxes.any():
            clear_b = self._clearance(boxes, idx, lo, hi).min(axis=1)
            cost += p.w_collision * np.maximum(p.margin_m - clear_b, 0.0)
        cost += p.w_clearance * np.maximum(p.soft_clearance_m - clear_b, 0.0)
        if moving and p.soft_wall_m > 0:  # beside a mover, room from the walls too
            cost += p.w_clearance * np.maximum(p.soft_wall_m - clear_w, 0.0)
        cost += ctx["offset_cost"]
        cost += ctx["smooth_cost"]
        if ctx["consistency_cost"] is not None:
            cost += ctx["consistency_cost"]
        if ctx["switch_cost"] is not None:
            cost[:-1] += ctx["switch_cost"]
        if ctx["swerve"] is not None:  # the speed a swerve gives up below this level's
            cost += p.w_slow * (ratio - np.minimum(ratio, ctx["swerve"]))
        best = int(np.argmin(cost[:-1]))
        return best, A, cost, clear_w, clear_b

    def _track(self, s_pts, l_pts, small, path, S, e, slope):
        """Track the obstacle clusters (agents/tracking.py): the static points, and the moving clusters' points
        with their tracks [(s, l, track)] (planned against in `_choose` at the speed it tries)."""
        ids = self._point_cluster
        clusters = np.unique(ids[ids >= 0])
        centroids = np.array([[s_pts[ids == c].mean(), l_pts[ids == c].mean()] for c in clusters]).reshape(-1, 2)
        v = (self._ego_speed if self._ego_speed is not None  # the car's own speed (observation ego_speed), else
             else self.speed_ratio * S[-1] / self._predict_time)  # the speed commanded last (of the reference speed)
        tracks = self.tracker.update(centroids, ego_advance(v, self._dt, e, slope, start_curvature(path)))
        self.last_tracks = tracks
        moving_ids = [c for c, t in zip(clusters, tracks) if t.moving]
        if not moving_ids:
            return s_pts, l_pts, small, []
        moving = [(s_pts[ids == c], l_pts[ids == c], t) for c, t in zip(clusters, tracks) if t.moving]
        keep = ~np.isin(ids, moving_ids)
        self._static = keep
        return s_pts[keep], l_pts[keep], small[keep], moving

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        obs = np.asarray(obs, dtype=float)
        self._ego_speed = self.observed_speed(obs)
        plan = self.plan(obs[self._lidar], obs[self._path].reshape(self.H, 2))
        self.prev = plan
        return np.append(plan, self.speed_ratio) if self.with_speed else plan
