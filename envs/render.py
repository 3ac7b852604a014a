"""Top-down OpenCV drawing of a planning step: walls, obstacles, waypoints, paths, car, lidar.

Colours follow the paper's figures (horizon path yellow, modified path red, lookahead point cyan)
in the Okabe-Ito palette, which stays distinguishable with the common colour-vision deficiencies:
horizon yellow, modified path vermillion, boxes reddish purple with a dark outline (never the path's
colour), car blue, lookahead sky blue, lidar hits bluish green. Frames are drawn from plain dicts
(see `PathPlanningEnv._snapshot`), so the same code renders live and offline from `steps/*.npz`.
The time/speed line sits on a white plate; `collision_marker` rings the car where an episode ended in
a collision.

Two views. `full`: the whole track in one frame (scaled down to fit `max_frame` if needed).
`follow`: a `max_frame`-sized window at `ppm` that keeps the car's reference point (rear axle)
at the centre of the frame, **north-up** (world +y up, the map never rotates), with an overview
inset of the whole track (boxes, the driven trail, the car and the window, outlined in black) in the
corner of the frame where it hides the least of the track (kept there until another corner is
clearly emptier, so it does not flicker). The default (`view=None`) is `full` when the whole track fits `max_frame` at
`READABLE_PPM` px/m or more, else `follow`. Static layers (occupancy, walls, waypoints) are drawn
once per renderer and only cropped per frame.

The drawing; `pwl/app/media/render.py` is the same concept one level up: the `python -m pwl.render` command
that redraws a run folder's videos with it.
"""
from __future__ import annotations

import logging
import math

import cv2
import numpy as np

from pwl.core.track import Track
from envs.world import Lidar, box_corners
from pwl.core.interfaces import VehicleParams

# BGR; Okabe & Ito's colour-blind-safe palette for everything drawn per step
WALL = (60, 60, 60)
FREE = (250, 250, 250)
OCCUPIED = (200, 200, 200)
WAYPOINT = (170, 170, 170)
OBSTACLE = (167, 121, 204)  # reddish purple (outlined in OBSTACLE_EDGE)
OBSTACLE_EDGE = (60, 30, 80)
HORIZON = (66, 228, 240)  # yellow
MODIFIED = (0, 94, 213)  # vermillion
LOOKAHEAD = (233, 180, 86)  # sky blue
PREDICTED = (0, 0, 0)  # black: the MPC's predicted path
REFERENCE = (120, 120, 0)  # teal: the MPC's reference samples
TARGET = (0, 159, 230)  # orange: Stanley's front-axle target
CAR = (178, 114, 0)  # blue
LIDAR = (115, 158, 0)  # bluish green
TRAIL = (178, 114, 0)
WINDOW = (0, 0, 0)  # the follow window in the inset
TEXT_PLATE = (255, 255, 255)
OPPONENT = (0, 159, 230)  # orange, outlined in black: the other cars (envs/opponents.py)
INSET_SHARE = 0.22  # the inset's share of the frame's width and height, at most
SHIFT = 2  # sub-pixel bits for cv2 drawing
SCALE = 1 << SHIFT
MAX_STATIC_PIXELS = 120e6  # pixels of the static layer (3 bytes each)
READABLE_PPM = 15.0  # below this the car is a few pixels: the default view becomes `follow`
VIEWS = ("full", "follow")
PATHS = (("horizon_path", HORIZON), ("modified_path", MODIFIED), ("predicted_path", PREDICTED))


def _even(n: float) -> int:
    n = max(int(math.ceil(n)), 2)
    return n + n % 2  # even sizes keep video codecs (yuv420p) happy


class Renderer:
    """Draws frames of one track; see the module docstring for the views."""

    def __init__(self, track: Track, lidar: Lidar | None = None, ppm: float = 30.0, margin: float = 1.5,
                 view: str | None = None, max_frame: tuple[int, int] = (1280, 720)):
        if view is not None and view not in VIEWS:
            raise ValueError(f"view {view!r} not supported; allowed: {', '.join(VIEWS)}")
        self.track, self.lidar = track, lidar
        lo = track.waypoints[:, :2].min(axis=0) - margin
        hi = track.waypoints[:, :2].max(axis=0) + margin
        self.origin = np.array([lo[0], hi[1]])  # world position of pixel (0, 0)'s corner
        extent = hi - lo
        cap_w, cap_h = int(max_frame[0]) // 2 * 2, int(max_frame[1]) // 2 * 2
        fit = min((cap_w - 1) / extent[0], (cap_h - 1) / extent[1])
        self.view = view or ("full" if fit >= READABLE_PPM else "follow")
        self.ppm = float(ppm) if self.view == "follow" else min(float(ppm), fit)
        budget = math.sqrt(MAX_STATIC_PIXELS / (extent[0] * extent[1]))
        if self.ppm > budget:  # the static layer is held whole: keep it under ~0.4 GB
            logging.getLogger("pwl").warning(f"render: {extent[0]:.0f} x {extent[1]:.0f} m at {self.ppm:g} px/m "
                                             f"is too large a static layer; drawing at {budget:.1f} px/m")
            self.ppm = budget
        self.world_size = (_even(extent[0] * self.ppm), _even(extent[1] * self.ppm))
        self.size = self.world_size if self.view == "full" else (cap_w, cap_h)
        self.inset = self._make_inset() if self.view == "follow" else None
        size = self.world_size
        self.outside = OCCUPIED if track.occupancy is not None else FREE  # beyond the map: unknown
        if self.view == "follow":  # padded by half a frame: every crop around the track is one slice
            pad = np.array([cap_w // 2 + 2, cap_h // 2 + 2])
            self.origin = self.origin + np.array([-pad[0], pad[1]]) / self.ppm
            size = (size[0] + 2 * pad[0], size[1] + 2 * pad[1])
            self._blank = np.full((cap_h, cap_w, 3), self.outside, np.uint8)
        self.background = self._draw_static(size, self.ppm, self.origin, detail=True)

    # ------------------------------------------------------------------ static layers (drawn once)

    def _draw_static(self, size: tuple[int, int], ppm: float, origin: np.ndarray, detail: bool) -> np.ndarray:
        w, h = size
        occ = self.track.occupancy
        if occ is None:
            img = np.full((h, w, 3), FREE, np.uint8)
        else:  # occupied cells resampled into the view: one affine warp, nearest cell
            ox, oy, yaw = occ.origin
            c, s = math.cos(yaw), math.sin(yaw)
            k = 1.0 / (ppm * occ.resolution)
            # pixel (u, v) centre -> world (ox' + (u+.5)/ppm, oy' - (v+.5)/ppm) -> map cell (col, row from top)
            dx, dy = origin[0] - ox, origin[1] - oy
            a = np.array([[c * k, -s * k], [s * k, c * k]])
            b = np.array([(c * dx + s * dy) / occ.resolution, (-s * dx + c * dy) / occ.resolution])
            rows = occ.shape[0]
            m = np.zeros((2, 3))
            m[0, :2], m[0, 2] = a[0], b[0] + 0.5 * (a[0, 0] + a[0, 1]) - 0.5
            m[1, :2], m[1, 2] = a[1], rows - b[1] + 0.5 * (a[1, 0] + a[1, 1]) - 0.5
            grey = np.where(occ.occupied[::-1], OCCUPIED[0], FREE[0]).astype(np.uint8)  # both colours are grey
            grey = cv2.warpAffine(grey, m, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=OCCUPIED[0])
            img = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
            del grey
        for poly in self.track.walls:
            cv2.polylines(img, [self._px(poly, ppm, origin)], True, WALL, 2 if detail else 1,
                          cv2.LINE_AA, SHIFT)
        if detail:
            for p in self._px(self.track.waypoints[:, :2], ppm, origin):
                cv2.circle(img, (int(p[0]), int(p[1])), 1 * SCALE, WAYPOINT, -1, cv2.LINE_AA, SHIFT)
        else:
            cv2.polylines(img, [self._px(self.track.waypoints[:, :2], ppm, origin)], True, WAYPOINT, 1,
                          cv2.LINE_AA, SHIFT)
        return img

    def _make_inset(self) -> dict:
        w, h = self.size
        extent = np.array(self.world_size) / self.ppm
        ppm = min(INSET_SHARE * w / extent[0], INSET_SHARE * h / extent[1])
        size = (_even(extent[0] * ppm), _even(extent[1] * ppm))
        img = self._draw_static(size, ppm, self.origin, detail=False)
        cv2.rectangle(img, (0, 0), (size[0] - 1, size[1] - 1), WALL, 1)
        corners = {"bottom-right": (w - size[0] - 8, h - size[1] - 8), "bottom-left": (8, h - size[1] - 8),
                   "top-right": (w - size[0] - 8, 30), "top-left": (8, 30)}  # top: below the text line
        return {"image": img, "ppm": ppm, "origin": self.origin.copy(), "corners": corners, "at": "bottom-right"}

    def new_episode(self) -> None:
        """Forget where the inset was (each episode's video starts the same, live or re-rendered)."""
        if self.inset is not None:
            self.inset["at"] = "bottom-right"

    def _inset_corner(self, img: np.ndarray) -> tuple[int, int]:
        """Where the inset goes on this frame: the corner hiding the fewest drawn pixels (walls, paths,
        boxes; not the plain free or occupied background); it moves only when another corner hides
        less than half as much, so it stays put along a stretch of track."""
        ins = self.inset
        sh, sw = ins["image"].shape[:2]
        cost = {}
        for name, (u, v) in ins["corners"].items():
            region = img[v:v + sh:4, u:u + sw:4, 0]  # every 4th pixel: a fair count at a 16th of the cost
            cost[name] = int(np.count_nonzero((region != FREE[0]) & (region != OCCUPIED[0])))
        best = min(cost, key=lambda k: (cost[k], k != ins["at"]))
        if cost[best] < 0.5 * cost[ins["at"]]:
            ins["at"] = best
        return ins["corners"][ins["at"]]

    # ------------------------------------------------------------------ coordinates

    @staticmethod
    def _px(xy: np.ndarray, ppm: float, origin: np.ndarray, offset=(0, 0)) -> np.ndarray:
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        u = (xy[:, 0] - origin[0]) * ppm - offset[0]
        v = (origin[1] - xy[:, 1]) * ppm - offset[1]
        return np.round(np.column_stack([u, v]) * SCALE).astype(np.int32)

    def to_px(self, xy: np.ndarray, offset=(0, 0)) -> np.ndarray:
        """World (k, 2) -> fixed-point pixel coordinates (k, 2) of the static layer (minus the crop
        `offset` in whole pixels), for cv2 with `shift=SHIFT`."""
        return self._px(xy, self.ppm, self.origin, offset)

    def crop_offset(self, x: float, y: float) -> tuple[int, int]:
        """Top-left pixel of the follow window in the static layer: (x, y) lands on the frame centre."""
        w, h = self.size
        return (int(math.floor((x - self.origin[0]) * self.ppm)) - w // 2,
                int(math.floor((self.origin[1] - y) * self.ppm)) - h // 2)

    def _crop(self, off: tuple[int, int]) -> np.ndarray:
        w, h = self.size
        bh, bw = self.background.shape[:2]
        u0, v0 = off
        if u0 >= 0 and v0 >= 0 and u0 + w <= bw and v0 + h <= bh:
            return self.background[v0:v0 + h, u0:u0 + w].copy()
        img = self._blank.copy()  # the car is far outside the track's box
        su, sv = max(u0, 0), max(v0, 0)
        eu, ev = min(u0 + w, bw), min(v0 + h, bh)
        if eu > su and ev > sv:
            img[sv - v0:ev - v0, su - u0:eu - u0] = self.background[sv:ev, su:eu]
        return img

    # ------------------------------------------------------------------ per frame

    def draw(self, frame: dict, obstacle_corners: np.ndarray, vehicle: VehicleParams = VehicleParams(),
             rgb: bool = True, pose: tuple[float, float, float] | None = None,
             trail: np.ndarray | None = None, t: float | None = None, v: float | None = None,
             opponents: np.ndarray | None = None, opponent_trails: list | None = None) -> np.ndarray:
        """One frame as an (h, w, 3) uint8 image (RGB unless `rgb=False`, then BGR for video).

        The planning step's layers (paths, lidar, controller aims) come from `frame`; the car is drawn
        at `pose` (x, y, theta) if given (a substep between planning steps), else at the frame's pose.
        `trail` (k, 2): the driven positions so far, drawn in the follow view's inset. Opponent cars:
        `opponents` (k, 7) [x, y, theta, v, front, rear, half_width] (default: the frame's), their trails
        (a list of (n, 2)) in the inset.
        """
        x, y, th = pose if pose is not None else (frame["x"], frame["y"], frame["theta"])
        off = self.crop_offset(x, y) if self.view == "follow" else (0, 0)
        img = self._crop(off) if self.view == "follow" else self.background.copy()
        boxes = np.asarray(obstacle_corners, dtype=float).reshape(-1, 4, 2)
        fx, fy, fth = frame["x"], frame["y"], frame["theta"]
        if self.lidar is not None and "lidar" in frame:
            ranges = np.asarray(frame["lidar"], dtype=float)
            if len(ranges) == self.lidar.beams:  # hits where the scan was taken (the planning step's pose)
                local = self.lidar.points(ranges)
                c, s = math.cos(fth), math.sin(fth)
                hits = np.column_stack([fx + c * local[:, 0] - s * local[:, 1], fy + s * local[:, 0] + c * local[:, 1]])
                for p in self.to_px(hits[ranges < self.lidar.max_range], off):
                    cv2.circle(img, (int(p[0]), int(p[1])), 2 * SCALE, LIDAR, -1, cv2.LINE_AA, SHIFT)
        if "reference_path" in frame and len(frame["reference_path"]):
            for p in self.to_px(frame["reference_path"], off):
                cv2.circle(img, (int(p[0]), int(p[1])), 2 * SCALE, REFERENCE, 1, cv2.LINE_AA, SHIFT)
        for key, colour in PATHS:
            if key in frame and len(frame[key]):
                pts = self.to_px(frame[key], off)
                cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA, SHIFT)
                for p in pts:
                    cv2.circle(img, (int(p[0]), int(p[1])), 3 * SCALE, colour, -1, cv2.LINE_AA, SHIFT)
        for box in boxes:  # over the paths and lidar hits: a box is never hidden
            pts = self.to_px(box, off)
            cv2.fillPoly(img, [pts], OBSTACLE, cv2.LINE_AA, SHIFT)
            cv2.polylines(img, [pts], True, OBSTACLE_EDGE, 1, cv2.LINE_AA, SHIFT)
        opponents = frame.get("opponents") if opponents is None else opponents
        for ox, oy, oth, _, front, rear, half in (np.asarray(opponents, float).reshape(-1, 7) if opponents is not None
                                                   else ()):
            pts = self.to_px(box_corners(ox, oy, oth, front, rear, half), off)
            cv2.fillPoly(img, [pts], OPPONENT, cv2.LINE_AA, SHIFT)
            cv2.polylines(img, [pts], True, (0, 0, 0), 1, cv2.LINE_AA, SHIFT)
        corners = box_corners(x, y, th, vehicle.length - vehicle.rear_overhang, vehicle.rear_overhang,
                              vehicle.width / 2)
        cv2.fillPoly(img, [self.to_px(corners, off)], CAR, cv2.LINE_AA, SHIFT)
        for key, colour, marker in (("lookahead_point", LOOKAHEAD, cv2.MARKER_TRIANGLE_UP),
                                    ("front_axle_target", TARGET, cv2.MARKER_DIAMOND)):
            if key in frame and len(frame[key]):
                p = self.to_px(frame[key], off)[0]
                cv2.drawMarker(img, (int(p[0]) // SCALE, int(p[1]) // SCALE), colour, marker, 14, 3)
        t = frame.get("t", 0.0) if t is None else t
        v = frame.get("v", 0.0) if v is None else v
        label(img, f"t {t:5.1f} s  v {v:4.2f} m/s", (8, 20))
        if self.inset is not None:
            self._draw_inset(img, boxes, (x, y), trail, off, opponents, opponent_trails)
        return img[..., ::-1].copy() if rgb else img

    def collision_marker(self, img: np.ndarray, frame: dict, pose: tuple[float, float, float] | None = None,
                         rgb: bool = False) -> np.ndarray:
        """`img` (a frame drawn by `draw` at `pose`) with a ring around the car and a COLLISION label."""
        x, y, _ = pose if pose is not None else (frame["x"], frame["y"], frame["theta"])
        off = self.crop_offset(x, y) if self.view == "follow" else (0, 0)
        out = img[..., ::-1].copy() if rgb else img.copy()
        c = self.to_px(np.array([x, y]), off)[0]
        radius = max(int(0.6 * self.ppm), 12) * SCALE
        for colour, width in ((TEXT_PLATE, 6), ((0, 0, 0), 3)):
            cv2.circle(out, (int(c[0]), int(c[1])), radius, colour, width, cv2.LINE_AA, SHIFT)
        u, v = int(c[0]) // SCALE, int(c[1]) // SCALE
        label(out, "COLLISION", (max(8, min(u - 40, out.shape[1] - 110)), max(44, v - radius // SCALE - 10)),
              scale=0.7, thickness=2)
        return out[..., ::-1].copy() if rgb else out

    def _draw_inset(self, img: np.ndarray, boxes: np.ndarray, xy, trail: np.ndarray | None, off,
                    opponents=None, opponent_trails=None) -> None:
        ins = self.inset
        small = ins["image"].copy()
        ppm, origin = ins["ppm"], ins["origin"]
        for tr in opponent_trails or ():
            if len(tr) > 1:
                cv2.polylines(small, [self._px(np.asarray(tr, float), ppm, origin)], False, OPPONENT, 1, cv2.LINE_8, SHIFT)
        if opponents is not None and len(opponents):
            for c in self._px(np.asarray(opponents, float).reshape(-1, 7)[:, :2], ppm, origin):
                cv2.circle(small, (int(c[0]), int(c[1])), 3 * SCALE, OPPONENT, -1, cv2.LINE_AA, SHIFT)
        for c in self._px(boxes.mean(axis=1), ppm, origin) if len(boxes) else ():  # a dot: visible at any scale
            cv2.circle(small, (int(c[0]), int(c[1])), 2 * SCALE, OBSTACLE, -1, cv2.LINE_AA, SHIFT)
        if trail is not None and len(trail) > 1:
            cv2.polylines(small, [self._px(trail, ppm, origin)], False, TRAIL, 1, cv2.LINE_8, SHIFT)
        w, h = self.size  # the follow window, outlined
        corners = self.origin + np.array([[off[0], -off[1]], [off[0] + w, -(off[1] + h)]]) / self.ppm
        (u0, v0), (u1, v1) = self._px(corners, ppm, origin) // SCALE
        cv2.rectangle(small, (int(u0), int(v0)), (int(u1), int(v1)), WINDOW, 1)
        p = self._px(np.asarray(xy), ppm, origin)[0]
        cv2.circle(small, (int(p[0]), int(p[1])), 3 * SCALE, CAR, -1, cv2.LINE_AA, SHIFT)
        u, v = self._inset_corner(img)
        sh, sw = small.shape[:2]
        img[v:v + sh, u:u + sw] = small


def label(img: np.ndarray, text: str, at: tuple[int, int], scale: float = 0.5, thickness: int = 1) -> None:
    """`text` in black on a white plate (legible over walls and paths), its baseline's left end at `at`."""
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    u, v = at
    cv2.rectangle(img, (u - 4, v - h - 4), (u + w + 4, v + base + 2), TEXT_PLATE, -1)
    cv2.putText(img, text, (u, v), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thickness, cv2.LINE_AA)
