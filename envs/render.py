"""Top-down OpenCV drawing of a planning step: walls, obstacles, waypoints, paths, car, lidar.

Colours follow the paper's figures: horizon path yellow, modified path red, lookahead point
cyan. Frames are drawn from plain dicts (see `PathPlanningEnv._snapshot`), so the same code
renders live and offline from `steps/*.csv`.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from pwl.core.track import Track
from envs.world import Lidar, box_corners
from pwl.core.interfaces import VehicleParams

# BGR
WALL = (60, 60, 60)
FREE = (250, 250, 250)
WAYPOINT = (170, 170, 170)
OBSTACLE = (40, 40, 160)
HORIZON = (0, 215, 255)  # yellow
MODIFIED = (0, 0, 230)  # red
LOOKAHEAD = (230, 230, 0)  # cyan
PREDICTED = (200, 0, 200)  # magenta
CAR = (160, 80, 20)
LIDAR = (90, 170, 90)
SHIFT = 2  # sub-pixel bits for cv2 drawing
SCALE = 1 << SHIFT


class Renderer:
    """Draws frames of one track at `ppm` pixels per metre, cropped to the raceline + `margin`."""

    def __init__(self, track: Track, lidar: Lidar | None = None, ppm: float = 30.0, margin: float = 1.5):
        self.track, self.lidar, self.ppm = track, lidar, float(ppm)
        pts = [track.waypoints[:, :2]]
        lo = np.min(np.vstack(pts), axis=0) - margin
        hi = np.max(np.vstack(pts), axis=0) + margin
        self.origin = np.array([lo[0], hi[1]])
        w, h = int(math.ceil((hi[0] - lo[0]) * ppm)), int(math.ceil((hi[1] - lo[1]) * ppm))
        self.size = (w + w % 2, h + h % 2)  # even sizes keep video codecs happy
        self.background = self._draw_background()

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        """World (k, 2) -> fixed-point pixel coordinates (k, 2) for cv2 with `shift=SHIFT`."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        u = (xy[:, 0] - self.origin[0]) * self.ppm
        v = (self.origin[1] - xy[:, 1]) * self.ppm
        return np.round(np.column_stack([u, v]) * SCALE).astype(np.int32)

    def _draw_background(self) -> np.ndarray:
        w, h = self.size
        img = np.full((h, w, 3), FREE, np.uint8)
        occ = self.track.occupancy
        if occ is not None:  # occupied cells, resampled into the view
            cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
            wx = self.origin[0] + cols / self.ppm
            wy = self.origin[1] - rows / self.ppm
            pix = occ.world_to_pixel(np.stack([wx, wy], axis=-1))
            c = np.floor(pix[..., 0]).astype(int)
            r = np.floor(pix[..., 1]).astype(int)
            inside = (c >= 0) & (r >= 0) & (c < occ.shape[1]) & (r < occ.shape[0])
            mask = np.zeros((h, w), bool)
            mask[inside] = occ.occupied[r[inside], c[inside]]
            img[mask] = (200, 200, 200)
        for poly in self.track.walls:
            cv2.polylines(img, [self.to_px(poly)], True, WALL, 2, cv2.LINE_AA, SHIFT)
        for p in self.to_px(self.track.waypoints[:, :2]):
            cv2.circle(img, tuple(int(v) for v in p), 1 * SCALE, WAYPOINT, -1, cv2.LINE_AA, SHIFT)
        return img

    def draw(self, frame: dict, obstacle_corners: np.ndarray, vehicle: VehicleParams = VehicleParams(),
             rgb: bool = True) -> np.ndarray:
        """One frame as an (h, w, 3) uint8 image (RGB unless `rgb=False`, then BGR for video)."""
        img = self.background.copy()
        for box in np.asarray(obstacle_corners).reshape(-1, 4, 2):
            cv2.fillPoly(img, [self.to_px(box)], OBSTACLE, cv2.LINE_AA, SHIFT)
        x, y, th = frame["x"], frame["y"], frame["theta"]
        if self.lidar is not None and "lidar" in frame:
            ranges = np.asarray(frame["lidar"], dtype=float)
            if len(ranges) == self.lidar.beams:
                local = self.lidar.points(ranges)
                c, s = math.cos(th), math.sin(th)
                hits = np.column_stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]])
                for p in self.to_px(hits[ranges < self.lidar.max_range]):
                    cv2.circle(img, tuple(int(v) for v in p), 2 * SCALE, LIDAR, -1, cv2.LINE_AA, SHIFT)
        for key, colour in (("horizon_path", HORIZON), ("modified_path", MODIFIED), ("predicted_path", PREDICTED)):
            if key in frame and len(frame[key]):
                pts = self.to_px(frame[key])
                cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA, SHIFT)
                for p in pts:
                    cv2.circle(img, tuple(int(v) for v in p), 3 * SCALE, colour, -1, cv2.LINE_AA, SHIFT)
        corners = box_corners(x, y, th, vehicle.length - vehicle.rear_overhang, vehicle.rear_overhang,
                              vehicle.width / 2)
        cv2.fillPoly(img, [self.to_px(corners)], CAR, cv2.LINE_AA, SHIFT)
        if "lookahead_point" in frame and len(frame["lookahead_point"]):
            p = self.to_px(frame["lookahead_point"])[0]
            cv2.drawMarker(img, (int(p[0]) // SCALE, int(p[1]) // SCALE), LOOKAHEAD, cv2.MARKER_TRIANGLE_UP, 14, 3)
        text = f"t {frame.get('t', 0.0):5.1f} s  v {frame.get('v', 0.0):4.2f} m/s"
        cv2.putText(img, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        return img[..., ::-1].copy() if rgb else img
