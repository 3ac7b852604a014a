"""ROS map_server occupancy maps: the map yaml and image -> an `OccupancyMap`, and its walls as polygons.

The track loader (pwl/core/track.py) builds a `Track` from a map and a reference line; the map half
lives here.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pwl.core.errors import UserError
from pwl.core.results import read_yaml


class TrackError(UserError):
    """A track file is missing or malformed; the message names the file and the problem."""


@dataclass
class OccupancyMap:
    """A ROS map_server map: `occupied[row, col]` with row 0 at the bottom (world y up)."""

    occupied: np.ndarray
    resolution: float
    origin: tuple[float, float, float]
    path: Path | None = None
    unknown: np.ndarray | None = None  # cells neither free nor occupied (counted as free), same layout

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape  # (rows, cols)

    def pixel_to_world(self, cols: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Pixel coordinates (col, row from the bottom; pixel centres at +0.5) -> world (n, 2)."""
        ox, oy, yaw = self.origin
        u = np.asarray(cols, dtype=float) * self.resolution
        v = np.asarray(rows, dtype=float) * self.resolution
        c, s = np.cos(yaw), np.sin(yaw)
        return np.stack([ox + c * u - s * v, oy + s * u + c * v], axis=-1)

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """World (n, 2) -> continuous pixel coordinates (col, row from the bottom)."""
        ox, oy, yaw = self.origin
        d = np.asarray(xy, dtype=float) - (ox, oy)
        if yaw == 0.0:  # (1 dx + 0 dy, -0 dx + 1 dy): the same numbers (up to the sign of a zero)
            d /= self.resolution
            return d
        c, s = np.cos(yaw), np.sin(yaw)
        u = c * d[..., 0] + s * d[..., 1]
        v = -s * d[..., 0] + c * d[..., 1]
        return np.stack([u, v], axis=-1) / self.resolution

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """World bounding box (xmin, ymin, xmax, ymax) of the image."""
        rows, cols = self.shape
        corners = self.pixel_to_world(np.array([0, cols, 0, cols]), np.array([0, 0, rows, rows]))
        return (*corners.min(axis=0), *corners.max(axis=0))


MAP_MODES = ("trinary", "scale", "raw")  # ROS map_server's `mode` values; trinary is the default
DEFAULT_OCCUPIED_THRESH = 0.65  # map_server requires both; these are the values map_saver writes
DEFAULT_FREE_THRESH = 0.196
RAW_OCCUPIED = 100  # a raw map's occupied value (0 = free; every other value is unknown)


def load_map(yaml_path: str | Path) -> OccupancyMap:
    """Load a ROS map_server yaml + image (https://wiki.ros.org/map_server, "Value Interpretation").

    Keys: `image`, `resolution`, `origin` (required), `mode` (trinary | scale | raw, default
    trinary), `negate` (0/1 or a bool, default 0), `occupied_thresh` / `free_thresh` (numbers in
    [0, 1] with free_thresh < occupied_thresh; defaults 0.65 / 0.196). A pixel's value is the mean
    of its colour channels (alpha ignored); a 16-bit image (uint16) counts in 0..65535, whatever its
    values, an 8-bit one in 0..255 (full = 65535 or 255).

    - trinary and scale: p = (full - value) / full (value / full with negate); p > occupied_thresh
      is occupied, p < free_thresh free, the rest unknown (scale gives the unknown band graded
      probabilities, which a binary grid does not keep: the two modes give the same grid).
    - raw: the value is the occupancy itself, as map_server passes it through (255 - value with
      negate; a 16-bit value is first rounded to the 8-bit value it stands for, value / 257, and a
      colour mean truncated to an integer): 100 is occupied, 0 free, anything else (1..99 graded
      probabilities, 255 = -1 as int8, ...) unknown; the thresholds are checked but not used.

    `occupied` is binary: unknown counts as free. Refused (TrackError naming the yaml and the key):
    an unknown mode, a bad negate, non-numeric thresholds or thresholds outside [0, 1],
    free_thresh >= occupied_thresh, occupied_thresh 1.0 in trinary/scale mode (nothing can exceed
    it), and a map with no occupied cell at all (no walls: not a track map).
    """
    yaml_path = Path(yaml_path)
    if not yaml_path.is_file():
        raise TrackError(f"map file not found: {yaml_path}")
    meta = read_yaml(yaml_path, TrackError)
    if not isinstance(meta, dict):
        raise TrackError(f"{yaml_path}: expected a ROS map_server yaml mapping")
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise TrackError(f"{yaml_path}: missing key {key!r} (ROS map_server format)")
    resolution = _map_number(yaml_path, meta, "resolution")
    if not 0 < resolution <= 100:
        raise TrackError(f"{yaml_path}: resolution: must be in (0, 100] metres per pixel, got {meta['resolution']!r}")
    raw_origin = meta["origin"]
    if not isinstance(raw_origin, list) or len(raw_origin) not in (2, 3):
        raise TrackError(f"{yaml_path}: origin: expected [x, y, yaw], got {raw_origin!r}")
    origin = [_map_number(yaml_path, {"origin": v}, "origin") for v in raw_origin] + [0.0]
    mode = meta.get("mode", "trinary")
    if not isinstance(mode, str) or mode not in MAP_MODES:
        raise TrackError(f"{yaml_path}: mode: expected one of {', '.join(MAP_MODES)} (ROS map_server), got {mode!r}")
    negate = meta.get("negate", 0)
    if negate not in (0, 1) or isinstance(negate, float):
        raise TrackError(f"{yaml_path}: negate: expected 0 or 1, got {negate!r}")
    negate = int(negate)
    occupied_thresh, free_thresh = _map_thresholds(yaml_path, meta, mode)
    if not isinstance(meta["image"], str) or not meta["image"].strip():
        raise TrackError(f"{yaml_path}: image: expected a file name, got {meta['image']!r}")
    image_path = Path(meta["image"])
    if not image_path.is_absolute():
        image_path = yaml_path.parent / image_path
    if not image_path.is_file():
        raise TrackError(f"{yaml_path}: image: cannot read map image {image_path} (file not found)")
    _check_image_size(yaml_path, image_path)
    img = _read_image(image_path)
    if img is None or img.size == 0:
        raise TrackError(f"{yaml_path}: image: cannot read map image {image_path} (not an image)")
    if img.dtype not in (np.uint8, np.uint16):
        raise TrackError(f"{yaml_path}: image: {image_path.name} has {img.dtype} pixels; "
                         "a map image must be 8- or 16-bit (unsigned)")
    full = 65535.0 if img.dtype == np.uint16 else 255.0  # by the pixel type, never by the values
    if img.ndim == 3:  # colour or grey+alpha: ROS uses the mean of the colour channels
        img = img[..., :3].mean(axis=2) if img.shape[2] >= 3 else img[..., 0]
    if mode == "raw":
        img = img.astype(float)
        value = np.floor(img) if full == 255.0 else np.rint(img / 257.0)
        if negate:
            value = 255.0 - value
        occupied = value == RAW_OCCUPIED
        unknown = (value != 0) & ~occupied
        if not occupied.any():
            raise TrackError(f"{yaml_path}: no occupied cell: mode raw marks a cell occupied only where "
                             f"{image_path.name}{' negated' if negate else ''} has the value {RAW_OCCUPIED} "
                             "(0 = free, others unknown), and no pixel has it (is the map trinary?)")
    else:
        occupied, unknown = _classify(img, full, negate, occupied_thresh, free_thresh)
        if not occupied.any():
            raise TrackError(f"{yaml_path}: no occupied cell: no pixel of {image_path.name} is "
                             f"{'bright' if negate else 'dark'} enough for an occupancy probability above "
                             f"occupied_thresh {occupied_thresh:g} (negate {negate}); a track map needs walls")
    return OccupancyMap(occupied[::-1].copy(), resolution, (origin[0], origin[1], origin[2]), yaml_path,
                        unknown[::-1].copy())


def _classify(img: np.ndarray, full: float, negate: int, occupied_thresh: float, free_thresh: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """(occupied, unknown) in trinary/scale mode: p = (full - value) / full (value / full with negate),
    p > occupied_thresh occupied, p >= free_thresh otherwise unknown. Integer pixels (one channel) look the
    rule up in a table of every possible value (256 or 65,536), the same cells as evaluating it per pixel."""
    table = img.dtype in (np.uint8, np.uint16)
    values = np.arange(256 if img.dtype == np.uint8 else 65536, dtype=float) if table else img.astype(float)
    occ_prob = values / full if negate else (full - values) / full
    occupied = occ_prob > occupied_thresh
    unknown = ~occupied & (occ_prob >= free_thresh)
    return (occupied[img], unknown[img]) if table else (occupied, unknown)


def _map_thresholds(yaml_path: Path, meta: dict, mode: str) -> tuple[float, float]:
    """(occupied_thresh, free_thresh) of a map yaml, checked (see `load_map`)."""
    values = {}
    for key, default in (("occupied_thresh", DEFAULT_OCCUPIED_THRESH), ("free_thresh", DEFAULT_FREE_THRESH)):
        v = _map_number(yaml_path, meta, key) if key in meta else default
        if not 0.0 <= v <= 1.0:
            raise TrackError(f"{yaml_path}: {key}: must be in [0, 1], got {meta[key]!r}")
        values[key] = v
    occ, free = values["occupied_thresh"], values["free_thresh"]
    if free >= occ:
        given = {k: f"{values[k]:g}" + ("" if k in meta else " (the default)") for k in values}
        raise TrackError(f"{yaml_path}: free_thresh: must be below occupied_thresh, got free_thresh "
                         f"{given['free_thresh']} >= occupied_thresh {given['occupied_thresh']}")
    if occ >= 1.0 and mode != "raw":
        raise TrackError(f"{yaml_path}: occupied_thresh 1.0: no cell can be occupied (a cell is occupied "
                         "when its occupancy probability, at most 1, exceeds occupied_thresh)")
    return occ, free


MAX_MAP_CELLS = 64_000_000  # 8,000 x 8,000 cells: 400 m x 400 m at 5 cm; the float grids cost ~0.5 GB each


def _check_image_size(yaml_path: Path, image_path: Path) -> None:
    """TrackError for a map image above MAX_MAP_CELLS pixels, read from its header before decoding
    (a 20,000 x 20,000 px map would need gigabytes); an image whose header Pillow cannot read is
    left to the decoder's own checks."""
    import warnings

    from PIL import Image  # Pillow comes with matplotlib

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(image_path) as im:
                w, h = im.size
        size = f"{w} x {h} pixels"
    except Image.DecompressionBombError:  # Pillow's own limit, far above ours
        w, h, size = MAX_MAP_CELLS, 2, "hundreds of millions of pixels"
    except Exception:  # noqa: BLE001 (not an image Pillow knows: cv2.imread decides)
        return
    if w * h > MAX_MAP_CELLS:
        raise TrackError(f"{yaml_path}: image: {image_path.name} is {size}, more than the "
                         f"{MAX_MAP_CELLS:,} a map may have (crop it, or coarsen its resolution)")


def _read_image(path: Path) -> np.ndarray | None:
    """cv2.imread without OpenCV's own log lines (a damaged file is our one-line error, not theirs)."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    finally:
        cv2.utils.logging.setLogLevel(level)


def is_real(v) -> bool:
    """A finite int or float that is not a bool (YAML `true` is not a number here)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and bool(np.isfinite(v))


def _map_number(yaml_path: Path, meta: dict, key: str) -> float:
    """meta[key] as a finite float, else a TrackError naming the file and the key."""
    v = meta[key]
    if not is_real(v):
        raise TrackError(f"{yaml_path}: {key}: expected a finite number, got {v!r}")
    return float(v)


def wall_polygons(occ: OccupancyMap, tolerance_px: float = 1.0) -> list[np.ndarray]:
    """Closed wall polygons (world, (m, 2) each, not repeating the first vertex).

    OpenCV contours run through the centres of the boundary pixels; each polygon is simplified
    (Douglas-Peucker, `tolerance_px`) and then pushed half a pixel towards free space so that the
    walls lie on the pixel edges, where the occupied cells really end.
    """
    mask = occ.occupied.astype(np.uint8)
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    polygons = []
    for k, contour in enumerate(contours):
        is_hole = hierarchy[0][k][3] != -1
        pts = cv2.approxPolyDP(contour, tolerance_px, True)[:, 0, :].astype(float)
        if len(pts) < 3:  # a speck or a one-pixel line: its bounding box
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            pts = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
            is_hole = False
            if np.allclose(lo, hi):
                pts = pts + np.array([[-1e-3, -1e-3], [1e-3, -1e-3], [1e-3, 1e-3], [-1e-3, 1e-3]])
        pts = _offset_polygon(pts, 0.5 * (-1.0 if is_hole else 1.0))
        polygons.append(occ.pixel_to_world(pts[:, 0] + 0.5, pts[:, 1] + 0.5))
    return polygons


def _offset_polygon(pts: np.ndarray, distance: float) -> np.ndarray:
    """Move each vertex by `distance` along the outward miter (negative = inward); miter capped."""
    area2 = np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1])
    edge = np.roll(pts, -1, axis=0) - pts
    edge /= np.maximum(np.linalg.norm(edge, axis=1, keepdims=True), 1e-12)
    normal = np.stack([edge[:, 1], -edge[:, 0]], axis=1) * (1.0 if area2 > 0 else -1.0)
    n_in, n_out = np.roll(normal, 1, axis=0), normal  # normals of the edges into / out of a vertex
    miter = n_in + n_out
    denom = 1.0 + np.sum(n_in * n_out, axis=1, keepdims=True)
    miter = miter / np.maximum(denom, 0.25)  # cap spikes at sharp corners (length <= 2 |distance|)
    return pts + distance * miter
