"""The pymunk world: walls and box obstacles as static shapes, the car as a kinematic box, a lidar.

The car's pose is set from the bicycle model every substep; a collision is the car shape
overlapping a wall or an obstacle (a pymunk shape query), never a lidar shortcut, and between two
substep poses the footprint's sweep is tested too wherever the two footprints alone could leave a
gap (`drive_car`: no tunnelling through boxes or thin walls at any dt and speed). Each env owns
its own World (no scan simulator shared between instances).
"""
from __future__ import annotations

import math
import os

import numpy as np
import pymunk

from envs.clearance import WallDistance, box_clearance_along, clearance_at
from envs.free_space import WallField, clear_substeps
from pwl.core.interfaces import VehicleParams

from envs.lidar import CAT_CAR, CAT_OPPONENT, CAT_WORLD, CAR_FILTER, LIDAR_FILTER, WORLD_FILTER, Lidar  # noqa: F401

try:  # the C library behind pymunk's queries (see Lidar.scan); the public API is the fallback
    from pymunk._chipmunk import ffi as _ffi, lib as _cp
except ImportError:  # pragma: no cover
    _ffi = _cp = None

_NO_SHAPE = _ffi.new("cpShapeFilter *", {"group": 0, "categories": 0xFFFFFFFF, "mask": 0})[0] if _ffi else None


def reindex_moved(space: pymunk.Space, body: pymunk.Body, shapes: list) -> None:
    """Chipmunk's `cpSpaceReindexShapesForBody` for a body just moved, then a query of the cells its shapes
    left. The spatial hash (`World._use_spatial_hash`) leaves a moved shape's old entries in their cells until a
    query walks them, and every insertion walks the entries of its cells: a body that moves where nothing
    queries (an opponent far from the ego, a crossing box between the ego's laps) made each reindex slower,
    step after step (13 us after 10,000 planning steps, 112 us after 80,000). The query (a filter no shape
    passes: it reports nothing) drops them; the index answers every query as before."""
    if _cp is None:  # pragma: no cover
        space.reindex_shapes_for_body(body)
        return
    old = [_cp.cpShapeGetBB(shape._shape) for shape in shapes]
    _cp.cpSpaceReindexShapesForBody(space._space, body._body)
    for bb in old:
        _cp.cpSpaceBBQuery(space._space, bb, _NO_SHAPE, _cp.ext_cpSpaceBBQueryFunc, _ffi.NULL)


# The footprints at two consecutive substep poses cover the footprint's sweep between them except for
# slivers at the corners while the car turns (and a gap once it moves more than half its length). A
# substep whose slivers could reach SWEEP_TOLERANCE (m) into the sweep has its sweep tested as well
# (`World.drive_car`): a contact reaching deeper is never missed. The default 2 m/s at dt 0.01 s leaves
# at most 8 mm at full lock, so it tests the end poses alone, as before.
SWEEP_TOLERANCE = 0.01
SWEEP_PIECE_TURN = 0.02  # rad: a tested sweep is cut into pieces turning at most this much each
SWEEP_RESOLUTION = 1e-3  # m: the first contact of a sweep is located to this (body point travel)


def box_corners(x: float, y: float, theta: float, front: float, rear: float, half_width: float) -> np.ndarray:
    """Corners (4, 2) of a box around (x, y) heading theta, `front`/`rear` along the heading."""
    c, s = math.cos(theta), math.sin(theta)
    local = np.array([[front, half_width], [-rear, half_width], [-rear, -half_width], [front, -half_width]])
    return np.column_stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]])


def box_polygons(centres: np.ndarray, size) -> np.ndarray:
    """Corners (k, 4, 2), counter-clockwise, of axis-aligned boxes of `size` (w, h) at `centres` (k, 2)."""
    hx, hy = float(size[0]) / 2, float(size[1]) / 2
    d = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return np.asarray(centres, dtype=float).reshape(-1, 1, 2) + d[None]


class _SolidGrid:
    """Point lookups in an occupancy grid (pwl.core.track.OccupancyMap): occupied or off the map."""

    def __init__(self, occ):
        self.rows, self.cols = occ.occupied.shape
        self.cells = np.ascontiguousarray(occ.occupied, dtype=np.uint8).tobytes()  # row-major, fast indexing
        self.ox, self.oy, yaw = occ.origin
        self.c, self.s, self.inv_res = math.cos(yaw), math.sin(yaw), 1.0 / occ.resolution

    def occupied(self, x: float, y: float) -> bool:
        dx, dy = x - self.ox, y - self.oy
        col = int((self.c * dx + self.s * dy) * self.inv_res + 1e6) - 1_000_000  # floor, also below 0
        row = int((self.c * dy - self.s * dx) * self.inv_res + 1e6) - 1_000_000
        if 0 <= row < self.rows and 0 <= col < self.cols:
            return self.cells[row * self.cols + col] != 0
        return True


class _BoxPose:
    """A moving box's body pose for the compiled lidar (`World.move_obstacles` sets its position only)."""

    def __init__(self, world: "World", index: int):
        self.world, self.index = world, index

    @property
    def lidar_pose(self) -> tuple[float, float, float]:
        x, y = self.world._obstacle_xy[self.index]
        return x, y, 0.0


class World:
    """pymunk Space holding the track walls, box obstacles and the car.

    Opponent cars (envs/opponents.py) are kinematic bodies in this space too; a far one's body may lag its
    pose between steps (`Opponent.stale`): query the space yourself only after `env.opponents.sync_index()`."""

    def __init__(self, walls: list[np.ndarray], vehicle: VehicleParams = VehicleParams(),
                 lidar_beams: int = 108, lidar_fov: float = math.radians(270.0),
                 lidar_range: float = 30.0, lidar_offset: float = 0.0, occupancy=None):
        self.vehicle = vehicle
        self._solid = _SolidGrid(occupancy) if occupancy is not None else None
        self.space = pymunk.Space()
        self.walls = [np.asarray(w, dtype=float) for w in walls]
        wall_shapes = []
        for poly in self.walls:
            for a, b in zip(poly, np.roll(poly, -1, axis=0)):
                seg = pymunk.Segment(self.space.static_body, tuple(a), tuple(b), 0.0)
                seg.filter = WORLD_FILTER
                wall_shapes.append(seg)
        self.space.add(*wall_shapes)
        self._use_spatial_hash()
        self.obstacle_shapes: list[pymunk.Poly] = []
        self._box_bodies: list[pymunk.Body] = []  # moving boxes' kinematic bodies (set_obstacles(moving=True))
        self.obstacles = np.zeros((0, 2))
        self._obstacle_xy: list[tuple[float, float]] = []
        self._obstacle_arr = np.empty((0, 2))  # the same centres as an array (the compiled clearances)

        # The body frame is the rear axle: the box spans [-rear_overhang, length - rear_overhang].
        p = vehicle
        self._front, self._rear, self._half_w = p.length - p.rear_overhang, p.rear_overhang, p.width / 2
        self._half_len = 0.5 * (self._front + self._rear)  # about the body centre, `_mid` ahead of the axle
        self._mid = self._half_len - self._rear
        self._car_radius = math.hypot(self._half_len, self._half_w)
        self._set_box_size((0.35, 0.35))
        self.car_body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        verts = box_corners(0.0, 0.0, 0.0, self._front, self._rear, self._half_w)
        self.car_shape = pymunk.Poly(self.car_body, [tuple(v) for v in verts])
        self.car_shape.filter = CAR_FILTER
        self.space.add(self.car_body, self.car_shape)
        self._pose = (0.0, 0.0, 0.0)
        self._cbody = self.car_body._body
        if _cp is not None:
            self._cspace, self._ccar, self._touching = self.space._space, self.car_shape._shape, []
            self._touch_handle = _ffi.new_handle((self.space, self._touching))
        self._init_sweep()
        self._occupancy = occupancy
        self._wall_distance = None  # WallDistance, built on first use (`min_wall_clearance`)
        self._wall_field = None  # WallField, built on first use (`clear_substeps`)
        self.lidar = Lidar(self.space, lidar_beams, lidar_fov, lidar_range, lidar_offset)
        self._wall_count = len(wall_shapes)
        self._lidar_movers: list = []  # (shape, owner) of `add_lidar_mover`
        if _cp is not None and os.environ.get("PWL_JIT", "1") != "0":  # compiled scans of the static scene
            from envs.lidar_kernel import StaticScene

            self.lidar.use_scene(StaticScene(wall_shapes), self._wall_count + 1)

    def _init_sweep(self) -> None:
        """The shape `_sweep_hits` queries (a hull of two footprints, rounded) and `drive_car`'s thresholds."""
        self._sweep_body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)  # at the origin, never in the space
        self.sweep_shape = pymunk.Poly(self._sweep_body, [tuple(v) for v in box_corners(
            0.0, 0.0, 0.0, self._front, self._rear, self._half_w)])
        self.sweep_shape.filter = CAR_FILTER
        if _cp is not None:
            self._csweep = self.sweep_shape._shape
            self._sweep_verts = _ffi.new("cpVect[8]")
            self._identity = _ffi.new("cpTransform *", {"a": 1.0, "b": 0.0, "c": 0.0, "d": 1.0,
                                                         "tx": 0.0, "ty": 0.0})[0]
        self._reach = max(self._front, self._rear)  # farthest footprint point along the heading
        self._body_radius = math.hypot(self._reach, self._half_w)  # ... and from the rear axle
        # `drive_car` computes the gap bound only past these: a substep moving at most half the car's length
        # and turning by less than `_turn_free` leaves slivers below SWEEP_TOLERANCE (bisection on the bound)
        # (lateral: the kinematic model's rear axle moves along its mean heading; d * turn is a wide margin)
        self._move_free2 = self._half_len ** 2
        self._slow2 = 0.025 ** 2  # up to 2.5 m/s at dt 0.01 s: a wider turn bound
        self._side_slip = False
        self.side_slip = False

    @property
    def side_slip(self) -> bool:
        """Whether the rear axle may move off its heading (a dynamic model's slip angle): then `drive_car`
        takes every substep's sideways part into its gap bound; the kinematic model's axle never slips, and
        its substeps short of the thresholds are decided by two comparisons."""
        return self._side_slip

    @side_slip.setter
    def side_slip(self, value: bool) -> None:
        self._side_slip = bool(value)
        # turn thresholds of 0: the first comparison never passes, the bound is computed from the substep
        self._turn_free = 0.0 if value else self._free_turn(self._half_len)
        self._turn_free_slow = 0.0 if value else self._free_turn(min(0.025, self._half_len))

    def _free_turn(self, d: float) -> float:
        """The largest turn below which a substep of up to `d` m leaves slivers under SWEEP_TOLERANCE."""
        lo, hi = 0.0, math.pi
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.sweep_gap_bound(d, mid, d * mid) < SWEEP_TOLERANCE else (lo, mid)
        return lo

    def sweep_gap_bound(self, d: float, turn: float, lateral: float) -> float:
        """How far a contact can reach into the footprint's sweep and still miss both end footprints, for a
        substep moving the rear axle by `d` (m), `lateral` of it across the mean heading, and turning by
        `turn` (rad), pose interpolated linearly (docs/design.md §3).

        The outer front corner swings out by about reach * turn while the body moves on by d + width/2 * turn;
        a point of the sweep lies outside both footprints by at most what those two allow at once,
        d' L / (d' + L). Times 1.1: checked against the exact gap (densely sampled sweeps) for 0 < d <= 0.45 m
        and turns up to 0.5 rad, it is tight within 0.2 % at its worst (tests/test_tunnelling.py). Only for
        d up to half the car's length: beyond, the two footprints no longer overlap along the path."""
        side = self._reach * abs(turn) + abs(lateral)
        along = d + self._half_w * abs(turn)
        return 1.1 * along * side / (along + side) if along + side > 0.0 else 0.0

    def _use_spatial_hash(self, cell: float = 1.0) -> None:
        """Chipmunk's spatial hash (1 m cells) for the queries instead of its default bounding-box tree:
        the same hits, and a 108-beam scan 1.3-1.9x faster (the more wall segments, the more;
        docs/design.md §7). The table has a bucket per cell of the walls' bounding box (1,000 to 200,000)."""
        pts = [w for w in self.walls if len(w)]
        span = np.ptp(np.concatenate(pts), axis=0) if pts else np.zeros(2)
        cells = int((span[0] / cell + 1) * (span[1] / cell + 1))
        self.space.use_spatial_hash(cell, min(max(cells, 1000), 200_000))

    # ---------------------------------------------------------------- obstacles

    def set_obstacles(self, centres: np.ndarray, size=(0.35, 0.35), moving: bool = False) -> None:
        """Replace the box obstacles by axis-aligned boxes of `size` at `centres` (k, 2).

        The same layout again (a fixed layout every reset) keeps its shapes; replaced shapes are
        removed from the space, detached from the static body and dropped from pymunk's list of
        removed shapes: either would otherwise keep every shape ever made (+46 MiB over 10,000 resets).
        `moving`: each box on a kinematic body of its own, moved by `move_obstacles` (envs/moving_boxes.py).
        """
        centres = np.asarray(centres, dtype=float).reshape(-1, 2)
        size = (float(size[0]), float(size[1]))
        if size == self.obstacle_size and np.array_equal(centres, self.obstacles) and \
                len(self.obstacle_shapes) == len(centres) and moving == bool(self._box_bodies):
            return
        if self.obstacle_shapes:
            self.space.remove(*self.obstacle_shapes, *self._box_bodies)
            for shape in self.obstacle_shapes:
                shape.body = None
            # pymunk keeps removed shapes alive until the next Space.step (for its callbacks);
            # this space is only queried, never stepped, so that list would grow forever.
            removed = getattr(self.space, "_removed_shapes", None)
            if isinstance(removed, dict):
                removed.clear()
        self.obstacles = centres
        self._obstacle_xy = [tuple(map(float, c)) for c in self.obstacles]
        self._obstacle_arr = np.array(self._obstacle_xy, dtype=float).reshape(-1, 2)
        self._set_box_size(size)
        hx, hy = self._box_half
        self.obstacle_shapes = []
        self._box_bodies = []
        for cx, cy in self.obstacles:
            if moving:
                body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
                body.position = (float(cx), float(cy))
                box = pymunk.Poly(body, [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)])
                self._box_bodies.append(body)
            else:
                box = pymunk.Poly(self.space.static_body,
                                  [(cx - hx, cy - hy), (cx + hx, cy - hy), (cx + hx, cy + hy), (cx - hx, cy + hy)])
            box.filter = WORLD_FILTER
            self.obstacle_shapes.append(box)
        if self.obstacle_shapes:
            self.space.add(*self._box_bodies, *self.obstacle_shapes)
        self._sync_scene()

    def add_lidar_mover(self, shape: pymunk.Poly, owner) -> None:
        """A box on a kinematic body in the space that the lidar sees (an opponent's car, envs/opponents.py):
        `owner.lidar_pose` is the pose its body was given, (x, y, angle)."""
        self._lidar_movers.append((shape, owner))
        self._sync_scene()

    def _sync_scene(self) -> None:
        """The compiled lidar's scene (`Lidar.use_scene`): static boxes, then the movers: the cars added, then
        moving boxes (`_BoxPose`)."""
        scene = self.lidar.scene
        if scene is None:
            return
        moving = bool(self._box_bodies)
        scene.set_boxes([] if moving else self.obstacle_shapes)
        movers = self._lidar_movers + ([(shape, _BoxPose(self, i)) for i, shape in enumerate(self.obstacle_shapes)]
                                       if moving else [])
        scene.set_movers([shape for shape, _ in movers])
        shapes = self._wall_count + len(self.obstacle_shapes) + len(self._lidar_movers) + 1
        self.lidar.use_scene(scene, shapes, [owner for _, owner in movers])

    def move_obstacles(self, centres: np.ndarray) -> None:
        """Move the boxes of `set_obstacles(..., moving=True)` to `centres` (k, 2): bodies, spatial index, the
        positions the clearances are computed from."""
        self.obstacles = centres = np.asarray(centres, dtype=float).reshape(-1, 2)
        self._obstacle_xy = xy = [(float(x), float(y)) for x, y in centres]
        self._obstacle_arr = np.array(xy, dtype=float).reshape(-1, 2)
        for body, shape, p in zip(self._box_bodies, self.obstacle_shapes, xy):
            if _cp is not None:
                _cp.cpBodySetPosition(body._body, p)
            else:  # pragma: no cover
                body.position = p
            reindex_moved(self.space, body, [shape])

    def _set_box_size(self, size) -> None:
        self.obstacle_size = (float(size[0]), float(size[1]))
        self._box_half = (0.5 * self.obstacle_size[0], 0.5 * self.obstacle_size[1])
        self._box_radius = math.hypot(*self._box_half)
        # min_clearance_along's gate about the rear axle (1e-9: rounding of the distances compared)
        self._gate_pad = abs(self._mid) + self._car_radius + self._box_radius + 1e-9

    def obstacle_corners(self) -> np.ndarray:
        """Corners (k, 4, 2) of the obstacle boxes (`box_polygons`)."""
        return box_polygons(self.obstacles, self.obstacle_size)

    # ---------------------------------------------------------------- car

    def set_car_pose(self, x: float, y: float, theta: float) -> None:
        if _cp is not None:  # what Body.position/angle's setters call, without their wrappers (2x faster)
            _cp.cpBodySetPosition(self._cbody, (x, y))
            _cp.cpBodySetAngle(self._cbody, theta)
        else:  # pragma: no cover
            self.car_body.position = (x, y)
            self.car_body.angle = theta
        self._pose = (x, y, theta)  # plain floats for the per-substep clearance

    def move_car(self, x: float, y: float, theta: float) -> bool:
        """`set_car_pose` then `car_touches` (the footprint at the new pose only)."""
        self.set_car_pose(x, y, theta)
        return self.car_touches()

    @property
    def pose(self) -> tuple[float, float, float]:
        """The car body's pose (x, y, theta)."""
        return self._pose

    def drive_car(self, x: float, y: float, theta: float) -> bool:
        """The env's substep: the car moves from its pose to (x, y, theta); True if it touches a wall or box.

        The footprint at the new pose is queried (`move_car`); when the substep moves or turns so much that
        the two footprints could leave a gap of SWEEP_TOLERANCE in the sweep between them (`sweep_gap_bound`),
        the sweep is queried as well (`_sweep_contact`). A contact found in the sweep leaves the car at it
        (`pose`, located to SWEEP_RESOLUTION), not beyond. At the default 2 m/s and dt 0.01 s no substep
        gets past the first comparison (the end pose alone, as `move_car`)."""
        px, py, pth = self._pose
        self._pose = (x, y, theta)
        if _cp is not None:  # set_car_pose and car_touches, inlined
            _cp.cpBodySetPosition(self._cbody, (x, y))
            _cp.cpBodySetAngle(self._cbody, theta)
            _cp.cpSpaceShapeQuery(self._cspace, self._ccar, _cp.ext_cpSpaceShapeQueryFunc, self._touch_handle)
            touching = bool(self._touching)
            if touching:
                self._touching.clear()
        else:  # pragma: no cover
            self.car_body.position = (x, y)
            self.car_body.angle = theta
            touching = self.car_touches()
        dx, dy, turn = x - px, y - py, theta - pth
        d2 = dx * dx + dy * dy
        free = self._turn_free_slow if d2 <= self._slow2 else self._turn_free
        if -free < turn < free and d2 <= self._move_free2:
            return touching
        turn = math.pi - (math.pi - turn) % (2.0 * math.pi)  # the shorter way round
        d = math.hypot(dx, dy)
        if d * d <= self._move_free2:
            mean = pth + 0.5 * turn
            lateral = -dx * math.sin(mean) + dy * math.cos(mean)
            if self.sweep_gap_bound(d, turn, lateral) < SWEEP_TOLERANCE:
                return touching
        t = self._sweep_contact(px, py, pth, dx, dy, turn, d)
        if t is None:
            return touching
        self.set_car_pose(px + t * dx, py + t * dy, math.pi - (math.pi - (pth + t * turn)) % (2.0 * math.pi))
        return True

    def clear_substeps(self, rows: np.ndarray, n: int, out: np.ndarray, margin: np.ndarray | None = None) -> int:
        """Which of the substep poses rows[:n, :3], driven from the car's pose in turn, certainly touch no wall
        and no static box (envs/free_space.py): out[k] (bool), and how many; margin[k]: how far past the
        footprint at rows[k] `drive_car`'s queries of that substep reach. Where no other car is within that
        (envs/opponents.py `Opponents.clear_of`), `drive_car` would find nothing: `pass_through` stands in for
        it. Static boxes only (moving boxes are not in the bound)."""
        if margin is None:
            margin = np.empty(n)
        if self._wall_field is None:
            self._wall_field = WallField(self.walls)
        f = self._wall_field
        px, py, pth = self._pose
        return clear_substeps(rows, n, px, py, pth, f.cm, f.ox, f.oy, 1.0 / f.h, self._obstacle_arr,
                              self._box_radius, self._front, self._rear, self._half_w, self._body_radius, out,
                              margin)

    def pass_through(self, x: float, y: float, theta: float) -> None:
        """`drive_car` to a pose `clear_substeps` found clear: the pose recorded, the body left where it was
        (`set_car_pose` moves it before the next query)."""
        self._pose = (x, y, theta)

    def _sweep_contact(self, px: float, py: float, pth: float, dx: float, dy: float, turn: float,
                       d: float) -> float | None:
        """The first t in (0, 1] where the footprint, at (px + t dx, py + t dy, pth + t turn), meets a wall or
        box (within SWEEP_RESOLUTION of body travel), or None if its whole sweep is clear.

        The sweep is cut into pieces turning at most SWEEP_PIECE_TURN. A piece is clear if the convex hull of
        its two end footprints, rounded by the most any body point strays from its chord, touches nothing: the
        hull holds every chord between the ends, a point's path on the way is within (d + r turn) turn / 8 of
        its chord (r: its distance from the rear axle; the sagitta of the arc it follows, also when the pose
        follows the circle of constant curvature instead of the straight interpolation). A piece that
        touches is halved until the contact is located; a hull touched only where no half's hull reaches is
        no contact."""
        n = max(1, math.ceil(abs(turn) / SWEEP_PIECE_TURN))
        travel = d + self._body_radius * abs(turn)  # the farthest any body point moves (a bound)
        for j in range(n):
            t0, t1 = j / n, (j + 1) / n
            if self._sweep_hits(px, py, pth, dx, dy, turn, d, t0, t1):
                t = self._first_contact(px, py, pth, dx, dy, turn, d, t0, t1, travel)
                if t is not None:
                    return t
        return None

    def _first_contact(self, px, py, pth, dx, dy, turn, d, t0, t1, travel) -> float | None:
        """Bisection of a piece [t0, t1] whose hull touched: the end of the first piece shorter than
        SWEEP_RESOLUTION (of body travel) that still touches, or None."""
        if (t1 - t0) * travel <= SWEEP_RESOLUTION:
            return t1
        tm = 0.5 * (t0 + t1)
        for a, b in ((t0, tm), (tm, t1)):
            if self._sweep_hits(px, py, pth, dx, dy, turn, d, a, b):
                t = self._first_contact(px, py, pth, dx, dy, turn, d, a, b, travel)
                if t is not None:
                    return t
        return None

    def _sweep_hits(self, px, py, pth, dx, dy, turn, d, t0, t1) -> bool:
        """Whether the rounded hull of the footprints at t0 and t1 touches a wall or box (shape query)."""
        f, r, w = self._front, self._rear, self._half_w
        pts = []
        for t in (t0, t1):
            x, y, th = px + t * dx, py + t * dy, pth + t * turn
            c, s = math.cos(th), math.sin(th)
            pts += [(x + c * f - s * w, y + s * f + c * w), (x - c * r - s * w, y - s * r + c * w),
                    (x - c * r + s * w, y - s * r - c * w), (x + c * f + s * w, y + s * f - c * w)]
        step = (t1 - t0) * abs(turn)
        radius = (t1 - t0) * (d + self._body_radius * abs(turn)) * step / 8.0 + 1e-9
        if _cp is None:  # pragma: no cover
            self.sweep_shape.unsafe_set_vertices(pts, pymunk.Transform.identity())
            self.sweep_shape.unsafe_set_radius(radius)
            return bool(self.space.shape_query(self.sweep_shape))
        verts = self._sweep_verts
        for i, (x, y) in enumerate(pts):
            verts[i].x, verts[i].y = x, y
        _cp.cpPolyShapeSetVerts(self._csweep, 8, verts, self._identity)  # their convex hull
        _cp.cpPolyShapeSetRadius(self._csweep, radius)
        _cp.cpSpaceShapeQuery(self._cspace, self._csweep, _cp.ext_cpSpaceShapeQueryFunc, self._touch_handle)
        if self._touching:
            self._touching.clear()
            return True
        return False

    def car_collides(self) -> bool:
        """True if the car footprint overlaps a wall or an obstacle (at the body's current pose).

        Walls are zero-width segments, so a car wholly inside a wall crosses none of them: with an
        occupancy grid, a rear axle on an occupied cell (or off the map) is a collision too."""
        return self.car_touches() or self.car_in_solid()

    def car_touches(self) -> bool:
        """True if the car's outline crosses a wall segment or overlaps a box (pymunk shape query).

        The env calls this every substep and `car_in_solid` once per planning step: a moving car
        cannot get inside a wall without crossing its outline first (it moves < 0.2 m a substep)."""
        if _cp is not None:  # Space.shape_query's own C call with one handle made once (its callback
            # appends the overlaps to self._touching: sensors count too, as in shape_query)
            _cp.cpSpaceShapeQuery(self._cspace, self._ccar, _cp.ext_cpSpaceShapeQueryFunc, self._touch_handle)
            if self._touching:
                self._touching.clear()
                return True
            return False
        return bool(self.space.shape_query(self.car_shape))  # pragma: no cover

    def car_in_solid(self, x: float | None = None, y: float | None = None) -> bool:
        """True if the rear axle (at the car's pose, or at (x, y)) lies on an occupied cell of the occupancy grid
        or off the map."""
        if x is None:
            x, y = self._pose[0], self._pose[1]
        return self._solid is not None and self._solid.occupied(x, y)

    def min_wall_clearance(self, poses) -> float:
        """The smallest distance (m) from the car footprint to an occupied cell of the track's map over the
        poses (n, 3) [x, y, theta] (`WallDistance`); nan without a map, 0 if the footprint touches a cell."""
        if self._occupancy is None:
            return math.nan
        if self._wall_distance is None:
            self._wall_distance = WallDistance(self._occupancy, self.vehicle)
        return self._wall_distance.min_clearance(poses)

    def obstacle_clearance(self, near: float = 1.5, below: float = math.inf) -> float:
        """Smallest distance from the car footprint to any obstacle box (inf if none is near).

        Exact for two boxes that do not overlap (0 if they touch or overlap; `envs.clearance.clearance_at`).
        A box whose bounding circle stays farther than min(`near`, `below`) from the car's is skipped, so a
        caller that keeps a running minimum passes it as `below` and pays only for boxes that could lower it.
        """
        x, y, th = self._pose
        (hx, hy) = self._box_half
        return clearance_at(x, y, th, near, below, self._obstacle_arr, self._half_len, self._half_w, self._mid,
                            hx, hy, self._car_radius, self._box_radius)

    def min_clearance_along(self, poses, lowest: float, near: float = 1.5) -> float:
        """`lowest` lowered by `obstacle_clearance(near, below=running minimum)` at each (x, y, theta)
        of `poses` in order: bit for bit what calling it after every substep gives.

        A pose whose rear axle is farther than min(near, running minimum) + `_gate_pad` from every box
        centre is not visited: its body centre is then farther than that minimum + both bounding radii
        from every box (the centre is |a - rear| from the axle), where obstacle_clearance skips every
        box and returns inf (`envs.clearance.box_clearance_along`). Collisions never depend on this
        (pymunk shape queries, `car_touches`)."""
        if not self._obstacle_xy:
            return lowest
        poses = np.asarray(poses, dtype=float).reshape(-1, 3)
        (hx, hy) = self._box_half
        return box_clearance_along(poses, len(poses), self._obstacle_arr, lowest, near, self._gate_pad,
                                   self._half_len, self._half_w, self._mid, hx, hy, self._car_radius,
                                   self._box_radius)
