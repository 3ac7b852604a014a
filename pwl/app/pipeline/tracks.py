"""`python -m pwl.tracks generate OUT --count N --seed S [--length ..] [--width ..]`: random tracks.

Each track is a seeded random closed loop in the formats pwl reads, one folder per track:
`<name>_map.yaml` + `<name>_map.png` (ROS map_server, 0.05 m/px), `<name>_centerline.csv`
(`x_m,y_m,w_tr_right_m,w_tr_left_m`), `<name>_raceline.csv` (minimum curvature, `pwl.raceline`)
and `meta.json`. The loop is a polar curve with 2-5 random harmonics (corner mix), stretched
along one axis (straights) and rotated, scaled to a random length; widths vary slowly and
differently on each side around a random total width. Directions alternate cw / ccw and the
raceline's psi convention alternates north / x in pairs, so any 4 consecutive tracks hold every
combination. A draw is kept only when its corners are wide enough (`min_radius`), no two parts
of the loop come closer than their widths plus a wall, the track check passes (footprint +
margin off the walls along the raceline) and zero-offset Pure Pursuit laps it without a
collision; otherwise the next draw of the same generator is taken. Track i of seed S is the
same whatever N is (its generator is seeded by (S, i)).

`python -m pwl.tracks check FOLDER...` runs the load-time track checks on track folders.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import numpy as np
import pydantic

from pwl.core.cli import Parser
from pwl.core.log import setup_logging
from pwl.core.interfaces import StrictModel
from pwl.core.track import TrackError, load_track_folder, track_files, write_raceline_csv

log = logging.getLogger("pwl")
GENERATOR_VERSION = "tracks-1"
# Sane ranges (checked before any work): a lap of 20-1000 m (the F1-like circuits are 250-550 m; a
# 1000 m loop's map is already up to ~70 M pixels at 0.05 m), up to 10 m wide, 30 polygon corners
# (more and the corner-spacing redraw loop practically never ends), 1 cm - 1 m pixels, and at most
# MAX_MAP_PIXELS per map image (rasterising costs ~60 bytes per pixel).
LENGTH_RANGE = (20.0, 1000.0)  # m
MAX_WIDTH = 10.0  # m
MAX_CORNERS = 30
MAX_MAP_PIXELS = 40_000_000


class GenerateParams(StrictModel):
    """`track: {generate: {...}}` and the CLI's options."""

    count: int = pydantic.Field(10, ge=1, le=500)
    seed: int = 0
    length: tuple[float, float] = (50.0, 120.0)  # m, lap length drawn uniformly
    width: tuple[float, float] = (2.0, 2.4)      # m, total track width drawn uniformly
    min_radius: float = pydantic.Field(3.0, gt=0)  # m, tightest centerline corner
    corners: tuple[int, int] = (5, 10)  # corners of the polygon-style loops, drawn uniformly (many: F1-like)
    resolution: float = pydantic.Field(0.05, ge=0.01, le=1.0)  # m per map pixel
    # the raceline's clearance from the track edges (pwl.raceline --margin; None: its default, 0.05 m): racing
    # at speed needs room for the tracking error of a dynamic car (docs/design.md §4a)
    raceline_margin: Optional[float] = pydantic.Field(None, ge=0.0, le=1.0)

    @pydantic.field_validator("length", "width", "corners", mode="before")
    @classmethod
    def _range(cls, v):
        if isinstance(v, (int, float)):
            v = (v, v)
        if isinstance(v, str):
            v = tuple(float(x) for x in v.split(","))
            v = v * 2 if len(v) == 1 else v
        return v

    @pydantic.model_validator(mode="after")
    def _ordered(self):
        for name in ("length", "width", "corners"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name} must be a range lo,hi with 0 < lo <= hi, got {lo},{hi}")
        if not LENGTH_RANGE[0] <= self.length[0] <= self.length[1] <= LENGTH_RANGE[1]:
            raise ValueError(f"length {self.length[0]:g},{self.length[1]:g} m: a lap must be within "
                             f"{LENGTH_RANGE[0]:g}..{LENGTH_RANGE[1]:g} m")
        if self.corners[0] < 3:
            raise ValueError(f"corners {self.corners[0]}: a loop needs at least 3")
        if self.corners[1] > MAX_CORNERS:
            raise ValueError(f"corners {self.corners[1]}: at most {MAX_CORNERS}")
        if self.width[0] < 1.0:
            raise ValueError(f"width {self.width[0]} m leaves no room for a 0.31 m car and a margin")
        if self.width[1] > MAX_WIDTH:
            raise ValueError(f"width {self.width[1]:g} m: at most {MAX_WIDTH:g} m")
        if self.length[0] < 8 * np.pi * self.min_radius / 4:
            raise ValueError(f"length {self.length[0]} m is too short for corners of radius {self.min_radius} m")
        return self


# --------------------------------------------------------------------------- geometry


def _loop(rng: np.random.Generator, length: float, corners: tuple[int, int] = (5, 10), n: int = 4000) -> np.ndarray:
    """A random simple closed curve (n, 2), counter-clockwise, `length` m long: half the draws
    flowing (harmonics), half corners and straights (a B-spline on a random star polygon)."""
    xy = _harmonic_loop(rng, n) if rng.random() < 0.4 else _polygon_loop(rng, n, corners)
    phi = rng.uniform(0, 2 * np.pi)
    xy = xy @ np.array([[np.cos(phi), np.sin(phi)], [-np.sin(phi), np.cos(phi)]])
    return xy * length / np.sum(np.hypot(*(np.roll(xy, -1, axis=0) - xy).T))


def _polygon_loop(rng: np.random.Generator, n: int, corners: tuple[int, int] = (5, 10)) -> np.ndarray:
    """Periodic cubic B-spline on a star polygon of `corners` (5-10) corners; some edges get two extra
    collinear control points, which makes them straights (sharper corners at their ends)."""
    from scipy.interpolate import BSpline

    k = int(rng.integers(corners[0], corners[1] + 1))
    angles = np.sort(rng.uniform(0, 2 * np.pi, k))
    while np.min(np.diff(np.append(angles, angles[0] + 2 * np.pi))) < 0.5 * np.pi / k:
        angles = np.sort(rng.uniform(0, 2 * np.pi, k))
    radii = rng.uniform(0.35, 1.0, k)
    corners = np.column_stack([radii * np.cos(angles), radii * np.sin(angles)]) * (rng.uniform(1.0, 1.6), 1.0)
    ctrl = []
    for i in range(k):
        a, b = corners[i], corners[(i + 1) % k]
        ctrl.append(a)
        if rng.random() < 0.5:
            ctrl += [a + (b - a) / 3, a + 2 * (b - a) / 3]
    ctrl = np.array(ctrl)
    m = len(ctrl)
    padded = np.vstack([ctrl, ctrl[:3]])
    spline = BSpline(np.arange(-3, m + 4, dtype=float), padded, 3)
    return spline(np.linspace(0.0, m, n, endpoint=False))


def _harmonic_loop(rng: np.random.Generator, n: int) -> np.ndarray:
    """Polar curve r = 1 + sum a_k cos(k t + phi_k) (k in 2..7), stretched along x."""
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    r = np.ones(n)
    ks = rng.choice(np.arange(2, 8), size=int(rng.integers(2, 6)), replace=False)
    amps = rng.uniform(0.2, 1.0, len(ks)) / ks ** 0.7
    amps *= rng.uniform(0.3, 0.7) / amps.sum()  # r stays within 1 +- 0.7: a star-shaped, simple loop
    for k, a in zip(ks, amps):
        r += a * np.cos(k * t + rng.uniform(0, 2 * np.pi))
    return np.column_stack([r * np.cos(t), r * np.sin(t)]) * (rng.uniform(1.0, 1.8), 1.0)


def _resample(xy: np.ndarray, spacing: float) -> np.ndarray:
    closed = np.vstack([xy, xy[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(closed, axis=0).T))])
    m = int(round(s[-1] / spacing))
    u = np.linspace(0.0, s[-1], m, endpoint=False)
    return np.column_stack([np.interp(u, s, closed[:, 0]), np.interp(u, s, closed[:, 1])])


def _curvature(xy: np.ndarray) -> np.ndarray:
    d1 = (np.roll(xy, -1, axis=0) - np.roll(xy, 1, axis=0)) / 2
    d2 = np.roll(xy, -1, axis=0) - 2 * xy + np.roll(xy, 1, axis=0)
    return (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(np.hypot(*d1.T) ** 3, 1e-12)


def _parts_apart(xy: np.ndarray, widths: np.ndarray, spacing: float, wall: float = 0.4) -> bool:
    """No two points further apart along the loop than nearby come closer than their widths + a wall."""
    from scipy.spatial import cKDTree

    reach = float(widths.sum(axis=1).max()) + wall
    n = len(xy)
    pairs = cKDTree(xy).query_pairs(reach, output_type="ndarray")
    if len(pairs) == 0:
        return True
    gap = np.abs(pairs[:, 0] - pairs[:, 1])
    arc = np.minimum(gap, n - gap) * spacing
    return not np.any(arc > 2.0 * reach)


def random_centerline(rng: np.random.Generator, p: GenerateParams, spacing: float = 0.2,
                      attempts: int = 500) -> np.ndarray:
    """Centerline (n, 4) `[x, y, w_right, w_left]`, counter-clockwise, from the generator `rng`."""
    for _ in range(attempts):
        length = rng.uniform(*p.length)
        xy = _resample(_loop(rng, length, p.corners, n=max(4000, int(length / 0.05))), spacing)
        if np.max(np.abs(_curvature(xy))) * p.min_radius > 1.0:
            continue
        s = np.arange(len(xy)) * spacing
        total = rng.uniform(*p.width)
        swing = min(0.1, 0.5 * (p.width[1] - p.width[0]))
        w_left = 0.5 * total + swing * 0.5 * np.sin(2 * np.pi * rng.integers(1, 4) * s / length + rng.uniform(0, 6.3))
        w_right = 0.5 * total + swing * 0.5 * np.cos(2 * np.pi * rng.integers(1, 4) * s / length + rng.uniform(0, 6.3))
        widths = np.column_stack([w_right, w_left])
        if _parts_apart(xy, widths, spacing):
            return np.column_stack([xy, widths])
    raise TrackError(f"no track with corners >= {p.min_radius} m found in {attempts} draws; "
                     "widen the length range or lower min_radius")


def occupancy_image(centerline: np.ndarray, resolution: float, pad: float = 1.0) -> tuple[np.ndarray, tuple]:
    """ROS map image (row 0 at the top; 254 free, 0 wall) and origin (x, y) of a centerline track.

    A pixel is free when its centre lies within the widths of the nearest point of the densified
    centerline, measured along that point's normal."""
    from scipy.spatial import cKDTree

    fine = 8
    closed = np.vstack([centerline, centerline[:1]])
    u = np.arange(len(centerline) * fine) / fine
    dense = np.column_stack([np.interp(u, np.arange(len(closed)), closed[:, j]) for j in range(4)])
    tangent = np.roll(dense[:, :2], -1, axis=0) - np.roll(dense[:, :2], 1, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    left = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    lo = np.floor((dense[:, :2].min(axis=0) - dense[:, 2:].max() - pad) / resolution) * resolution
    hi = dense[:, :2].max(axis=0) + dense[:, 2:].max() + pad
    cols, rows = np.ceil((hi - lo) / resolution).astype(int)
    if rows * cols > MAX_MAP_PIXELS:
        raise TrackError(f"the map would be {cols} x {rows} pixels (at most {MAX_MAP_PIXELS:,}); "
                         "a shorter length or a coarser resolution")
    cc, rr = np.meshgrid(np.arange(cols), np.arange(rows))
    centres = lo + (np.column_stack([cc.ravel(), rr.ravel()]) + 0.5) * resolution
    dist, j = cKDTree(dense[:, :2]).query(centres, distance_upper_bound=dense[:, 2:].max() * 1.5 + resolution)
    j = np.minimum(j, len(dense) - 1)
    lateral = np.einsum("ij,ij->i", centres - dense[j, :2], left[j])
    free = np.isfinite(dist) & (lateral <= dense[j, 3]) & (-lateral <= dense[j, 2])
    img = np.where(free.reshape(rows, cols), 254, 0).astype(np.uint8)[::-1]
    return img, (float(lo[0]), float(lo[1]))


# --------------------------------------------------------------------------- one track on disk


def write_track(folder: Path, name: str, centerline: np.ndarray, resolution: float, psi_convention: str,
                margin: float | None = None) -> dict:
    """Map, centerline, raceline (pwl.raceline) and meta.json of one track into `folder`."""
    import cv2

    from pwl.raceline import optimize_raceline

    folder.mkdir(parents=True, exist_ok=True)
    np.savetxt(folder / f"{name}_centerline.csv", centerline, fmt="%.4f", delimiter=",",
               header="x_m,y_m,w_tr_right_m,w_tr_left_m", comments="# ")
    img, origin = occupancy_image(centerline, resolution)
    cv2.imwrite(str(folder / f"{name}_map.png"), img)
    (folder / f"{name}_map.yaml").write_text(
        f"image: {name}_map.png\nmode: trinary\nresolution: {resolution}\n"
        f"origin: [{origin[0]:.3f}, {origin[1]:.3f}, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.25\n")
    result = optimize_raceline(centerline) if margin is None else optimize_raceline(centerline, margin=margin)
    write_raceline_csv(folder / f"{name}_raceline.csv", result.waypoints, accel=result.accel,
                       psi_convention=psi_convention,
                       comment=f"minimum-curvature raceline (pwl.raceline) of {name}_centerline.csv")
    return {"name": name, "length_m": float(result.length), "cost_centerline": float(result.cost_centerline),
            "cost_raceline": float(result.cost_raceline), "lap_time_s": float(result.lap_time)}


def pure_pursuit_lap(folder: Path) -> dict:
    """Zero-offset Pure Pursuit from s = 0 on the folder's track: lap, collision, mean CTE."""
    from envs.path_env import PathPlanningEnv

    env = PathPlanningEnv({"track": {"pool": [str(folder)]}, "env": {"random_start": False,
                                                                      "observation": ["horizon_path"]}})
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape)
    done = False
    while not done:
        _, _, term, trunc, info = env.step(zero)
        done = term or trunc
    st = info["episode_stats"]
    return {"pp_lap": bool(st["lap_completed"]), "pp_collided": bool(st["collided"]),
            "pp_mean_cte_m": float(st["mean_cte_m"])}


def generate_one(out: Path, seed: int, index: int, p: GenerateParams, tries: int = 20) -> Path:
    """Track `index` of `seed` into `out/<name>`: redrawn until it passes the check and PP laps it."""
    from pwl.raceline.from_map import reverse_centerline

    rng = np.random.default_rng([seed, index])
    flip = int(np.random.default_rng(seed).integers(2))  # per seed: the pattern starts cw or ccw
    direction = ("ccw", "cw")[(index + flip) % 2]
    psi = ("north", "x")[(index // 2 + flip) % 2]
    name = f"gen{seed}_{index:03d}"
    folder = out / name
    last = "?"
    for attempt in range(tries):
        centerline = random_centerline(rng, p)
        centerline = np.roll(centerline, -int(rng.integers(len(centerline))), axis=0)
        if direction == "cw":  # reverse the order: right and left swap
            centerline = reverse_centerline(centerline)
        if folder.exists():
            shutil.rmtree(folder)
        try:
            meta = write_track(folder, name, centerline, p.resolution, psi, p.raceline_margin)
            lap = pure_pursuit_lap(folder)  # loads the track: the track check runs here
        except (TrackError, ValueError) as e:
            last = str(e).splitlines()[0]
            continue
        if lap["pp_lap"]:
            meta.update(lap, seed=seed, index=index, attempts=attempt + 1, direction=direction,
                        psi_convention=psi, width_m=float(np.mean(centerline[:, 2] + centerline[:, 3])),
                        generator=GENERATOR_VERSION)
            (folder / "meta.json").write_text(json.dumps(meta, indent=2))
            return folder
        last = "zero-offset Pure Pursuit did not lap it"
    raise TrackError(f"track {name}: no valid draw in {tries} tries (last: {last})")


def generate(out: str | Path, p: GenerateParams, shown_as: Path | None = None) -> list[Path]:
    """Tracks 0..count-1 of `p` into `out` (written in place: see `generate_folder`), each logged as
    in `shown_as` (where they will be moved to) or `out`."""
    out = Path(out)
    folders = []
    for i in range(p.count):
        folders.append(generate_one(out, p.seed, i, p))
        log.info(f"tracks: {Path(shown_as or out) / folders[-1].name}")
    return folders


@contextmanager
def staging(folder: Path):
    """A new temporary folder inside `folder` (made, with its missing parents, if need be), removed
    when the block ends; when it fails, also the folders this made (those still empty): a failed
    command leaves nothing behind. Its name starts with a dot (`*` globs of pools skip it)."""
    made, up = [], Path(folder)
    while not up.exists():
        made.append(up)
        up = up.parent
    Path(folder).mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tracks.", suffix=".tmp", dir=folder))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for d in made:  # deepest first
            try:
                d.rmdir()
            except OSError:
                break
        raise
    shutil.rmtree(tmp, ignore_errors=True)


def generate_folder(out: str | Path, p: GenerateParams, plot: Path | None = None) -> list[Path]:
    """`generate` for the command line: every track (and the `plot`) is made in a temporary folder in
    `out` and moved into place only when all of them are done, so a failure writes nothing."""
    out = Path(out)
    with staging(out) as tmp:
        made = generate(tmp, p, shown_as=out)
        if plot is not None:
            plot_tracks(made[:12], tmp / f"plot{plot.suffix}")
            shutil.move(tmp / f"plot{plot.suffix}", plot)
        folders = []
        for folder in made:
            folders.append(out / folder.name)
            if folders[-1].exists():
                shutil.rmtree(folders[-1])
            os.replace(folder, folders[-1])
    return folders


def generated_pool(params: dict | GenerateParams, cache_dir: str | Path) -> list[Path]:
    """The folders of a `generate:` pool, generated once into a cache keyed by the parameters (absolute
    paths: a results folder's config.yaml, which lists them, runs again from anywhere). Generated in a
    temporary folder: a failure leaves nothing in the cache (nor the cache folders it made)."""
    p = params if isinstance(params, GenerateParams) else GenerateParams(**params)
    fields = p.model_dump(mode="json", exclude={"raceline_margin"} if p.raceline_margin is None else None)
    key = hashlib.sha256((json.dumps(fields, sort_keys=True) + GENERATOR_VERSION).encode())  # (keys as before)
    root = Path(cache_dir).resolve() / f"gen{p.seed}_{p.count}_{key.hexdigest()[:12]}"
    if not (root / "done").is_file():
        with staging(root.parent) as tmp:
            pool = tmp / root.name
            generate(pool, p)
            (pool / "done").write_text("ok\n")
            with _cache_lock(root):  # another run may have generated the same pool meanwhile: keep theirs
                if not (root / "done").is_file():
                    shutil.rmtree(root, ignore_errors=True)  # an incomplete one (a run killed mid-move)
                    os.replace(pool, root)
    return sorted(f for f in root.iterdir() if f.is_dir())


@contextmanager
def _cache_lock(root: Path):
    """An exclusive lock of the cache entry `root` across processes (a `.lock` file beside it; POSIX flock,
    none where fcntl is missing): runs that generate the same pool at once never replace a pool in use."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover (not POSIX)
        yield
        return
    with open(root.parent / f".{root.name}.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def materialise_pools(exp, cache_dir: str | Path = Path("results") / ".cache" / "tracks") -> None:
    """Add the folders of every `generate:` of an experiment (track, eval.tracks) to its `pool`
    (`{pool: [skir], generate: {...}}` trains on skir and the generated tracks; idempotent), and
    load and check every eval track set once (TrackError on a bad one)."""
    from envs.path_env import PathPlanningEnv

    specs = [exp.track, *exp.eval.tracks.values()]
    for spec in specs:
        if spec.generate is not None:  # pool + generate: the pool's folders, then the generated ones
            have = [Path(p) for p in spec.pool or []]
            spec.pool = have + [g for g in generated_pool(spec.generate, cache_dir) if g not in have]
    ev = exp.for_eval()  # with eval.obstacles: the track sets are evaluated with them
    for name in exp.eval.tracks:
        env = PathPlanningEnv(eval_env_config(ev, name))
        try:
            env.reset(seed=exp.eval_seed0)  # a random layout must fit, a start pose be clear
        finally:
            env.close()


def eval_env_config(exp, name: str, raceline: Path | None = None):
    """The env config of `exp` with its track replaced by the eval track set `name`."""
    from envs.config import TrackConfig

    return exp.env_config(raceline).model_copy(update={"track": TrackConfig(**exp.eval.tracks[name].env_track())})


# --------------------------------------------------------------------------- plot and CLI


def plot_tracks(folders: list[Path], path: str | Path, columns: int = 4) -> None:
    """A grid of track maps with their racelines and start arrows (small PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = int(np.ceil(len(folders) / columns))
    fig, axes = plt.subplots(rows, columns, figsize=(2.6 * columns, 2.6 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, folder in zip(axes.ravel(), folders):
        track = load_track_folder(folder)
        x0, y0, x1, y1 = track.occupancy.extent
        ax.imshow(~track.occupancy.occupied, origin="lower", extent=(x0, x1, y0, y1), cmap="gray", vmin=-0.3)
        wp = np.vstack([track.waypoints, track.waypoints[:1]])
        ax.plot(wp[:, 0], wp[:, 1], lw=0.9, color="tab:red")
        ax.annotate("", xy=wp[8, :2], xytext=wp[0, :2], arrowprops=dict(arrowstyle="->", color="tab:blue", lw=1.5))
        meta = json.loads((folder / "meta.json").read_text()) if (folder / "meta.json").is_file() else {}
        ax.set_title(f"{track.name}: {track.length:.0f} m, {meta.get('width_m', float('nan')):.2f} m, "
                     f"{meta.get('direction', '')}", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=60)
    plt.close(fig)


def check_folders(folders: list[str], raceline: str | None = None) -> int:
    """The track checks of each folder: the good ones on stdout (naming the line checked), the bad ones
    in one line on stderr. `raceline`: check this line on the folder's map instead of its own."""
    from envs.obstacles import check_layouts, load_layouts
    from envs.path_env import PathPlanningEnv

    if raceline is not None and len(folders) != 1:
        print("pwl.tracks: error: --raceline checks one line on one folder's map; give one folder", file=sys.stderr)
        return 2
    bad = []
    for folder in folders:
        try:
            files = track_files(folder)
            line = Path(raceline) if raceline is not None else files["raceline"] or files["centerline"]
            if raceline is not None:
                if not line.is_file():
                    raise TrackError(f"--raceline: file not found: {line}")
                track = {"map": str(files["map"]) if files["map"] else None, "raceline": str(line),
                         "name": Path(folder).name}
            else:
                track = {"pool": [folder]}
            env = PathPlanningEnv({"track": track, "env": {"observation": ["horizon_path"]}})
            prof = env._checkers[0].along(env.track.waypoints) if env._checkers[0] is not None else None
            clear = f"footprint clearance >= {prof.clearance.min():.3f} m" if prof is not None else "no map"
            boxes = ""
            if (Path(folder) / "obstacles.yaml").is_file():  # the layouts an experiment would load
                layouts, size = load_layouts(Path(folder) / "obstacles.yaml")
                check_layouts(layouts, size, env._checkers[0], Path(folder) / "obstacles.yaml", env.track.name)
                boxes = f", {len(layouts)} obstacle layouts"
            print(f"{folder}: ok (line {line}, {env.track.length:.1f} m, {clear}{boxes})")
        except (TrackError, ValueError, OSError) as e:
            bad.append(f"{folder}: {' '.join(str(e).split())}")
    if bad:
        print(f"pwl.tracks: error: {len(bad)} of {len(folders)} track folders failed: {'; '.join(bad)}",
              file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m pwl.tracks", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser("generate", help="seeded random closed tracks (map, centerline, raceline)")
    gen.add_argument("out", type=Path, help="folder to write one sub-folder per track into")
    gen.add_argument("--count", type=int, default=10)
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--length", default="50,120", help="lap length range lo,hi in m (default 50,120)")
    gen.add_argument("--width", default="2.0,2.4", help="track width range lo,hi in m (default 2.0,2.4)")
    gen.add_argument("--min-radius", type=float, default=3.0, help="tightest corner radius, m")
    gen.add_argument("--corners", default="5,10", help="corner count range lo,hi of the polygon-style loops "
                     "(default 5,10; e.g. 15,30 with --length 250,550 for F1-like circuits)")
    gen.add_argument("--raceline-margin", type=float, help="the raceline's clearance from the track edges, m "
                     "(default: pwl.raceline's 0.05; more for racing at speed)")
    gen.add_argument("--plot", type=Path, help="image (PNG) with a grid of the generated tracks")
    chk = sub.add_parser("check", help="run the load-time track checks on track folders")
    chk.add_argument("folders", nargs="+")
    chk.add_argument("--raceline", help="check this raceline CSV on the folder's map instead of the folder's own line")
    args = parser.parse_args(argv)
    from pwl.core.outputs import check_output_file

    setup_logging()
    if args.command == "check":
        return check_folders(args.folders, args.raceline)
    try:  # the options and the plot's file name first: a bad one is refused before any work
        p = GenerateParams(count=args.count, seed=args.seed, length=args.length, width=args.width,
                           min_radius=args.min_radius, corners=args.corners, raceline_margin=args.raceline_margin)
        if args.out.exists() and not args.out.is_dir():
            raise ValueError(f"{args.out} exists and is not a folder")
        plot = check_output_file(args.plot, "--plot", image=True,  # into OUT, which this makes
                                 create_parents=args.plot.parent.resolve() == args.out.resolve()) if args.plot else None
        generate_folder(args.out, p, plot)
    except pydantic.ValidationError as e:
        err = e.errors()[0]
        where = ".".join(str(k) for k in err["loc"]) or "options"
        print(f"pwl.tracks: error: {where}: {err['msg'].removeprefix('Value error, ')}", file=sys.stderr)
        return 2
    except (TrackError, ValueError, OSError) as e:
        print(f"pwl.tracks: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
