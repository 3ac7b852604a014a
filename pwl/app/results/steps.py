"""Per-step records of an episode: one typed `steps/<episode>.npz` (replaces the flattened steps CSV).

Each key of the env's frames (`PathPlanningEnv._snapshot`: t, x, y, theta, v, steer, offsets,
horizon_path, modified_path, lidar, substeps, the controller's debug outputs such as lookahead_point,
predicted_path, reference_path, front_axle_target) plus reward, cte and collided becomes one array
whose first axis is the planning step. Keys whose shape varies from step to step (e.g. `substeps`,
shorter on the colliding step) are stored concatenated along their first axis as `<key>` with the
per-step lengths in `<key>__len`. `obstacles` (k, 2), `obstacle_size` (2,) and a JSON `meta` string
(episode, seed, dt, planner_hz, track, format) are stored alongside. No pickles: `np.load` reads it.

    records = load_steps("results/quickstart/steps/000.npz")
    records.frames[10]["modified_path"]   # (H, 2), as the env drew it
    records.table()                       # pandas DataFrame of the scalar columns
"""
from __future__ import annotations

import io
import json
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pwl.core.results import atomic_write_bytes, read_yaml

FORMAT = "pwl-steps-1"
RAGGED = "__len"
EXTRA = ("obstacles", "obstacle_size", "meta")
POSE = ("t", "x", "y", "theta")  # what every frame needs to be drawn


class StepRecorder:
    """Collects the frames of one episode in memory (a few kB per planning step) and writes the npz."""

    def __init__(self):
        self.frames: list[dict[str, Any]] = []

    def add(self, frame: dict[str, Any], reward: float, info: dict[str, Any]) -> dict[str, Any]:
        rec = {k: (np.asarray(v, dtype=float) if np.ndim(v) else v) for k, v in frame.items()}
        rec.update(reward=float(reward), cte=float(info.get("cte", np.nan)),
                   collided=bool(info.get("collided", False)))
        self.frames.append(rec)
        return rec

    def save(self, path: Path, obstacles: np.ndarray, obstacle_size, **meta) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = pack(self.frames)
        arrays["obstacles"] = np.asarray(obstacles, dtype=float).reshape(-1, 2)
        arrays["obstacle_size"] = np.asarray(obstacle_size, dtype=float).reshape(2)
        arrays["meta"] = np.array(json.dumps({"format": FORMAT, **meta}))
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        atomic_write_bytes(path, buf.getvalue())  # umask honoured, no temp file left on failure
        return path


def pack(frames: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """List of frame dicts -> arrays keyed by name (stacked, or ragged with `<key>__len`)."""
    keys: list[str] = []
    for f in frames:
        keys += [k for k in f if k not in keys]
    out: dict[str, np.ndarray] = {}
    for key in keys:
        if key in EXTRA or key.endswith(RAGGED):
            raise ValueError(f"frame key {key!r} is reserved in the steps file")
        values = [np.asarray(f[key]) if key in f else None for f in frames]
        shapes = {v.shape for v in values if v is not None}
        missing = any(v is None for v in values)
        if not missing and len(shapes) == 1:
            out[key] = np.stack(values)
            continue
        trailing = {s[1:] for s in shapes}
        if len(trailing) != 1 or () in shapes:
            raise ValueError(f"frame key {key!r} has incompatible shapes {sorted(shapes)}")
        tail = trailing.pop()
        dtype = np.result_type(*[v.dtype for v in values if v is not None])
        parts = [v if v is not None else np.zeros((0, *tail), dtype) for v in values]
        out[key] = np.concatenate(parts).astype(dtype)
        out[key + RAGGED] = np.array([len(p) for p in parts], dtype=np.int64)
    return out


def unpack(arrays: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    """Inverse of `pack`: one dict per planning step (scalars as Python numbers, ragged keys split;
    a ragged key with zero length at a step is absent from that step, as it was when recorded)."""
    cols = {k: v for k, v in arrays.items() if k not in EXTRA and not k.endswith(RAGGED)}
    n = max((len(arrays[k + RAGGED]) if k + RAGGED in arrays else len(v) for k, v in cols.items()), default=0)
    frames: list[dict[str, Any]] = [{} for _ in range(n)]
    for key, arr in cols.items():
        if key + RAGGED in arrays:
            lengths = arrays[key + RAGGED]
            for f, part, size in zip(frames, np.split(arr, np.cumsum(lengths)[:-1]), lengths):
                if size:
                    f[key] = part
        elif arr.ndim == 1:
            for f, v in zip(frames, arr.tolist()):
                f[key] = v
        else:
            for f, v in zip(frames, arr):
                f[key] = v
    return frames


@dataclass
class StepRecords:
    """A loaded steps file: per-step frames, the episode's obstacles, and metadata."""

    frames: list[dict[str, Any]]
    obstacles: np.ndarray
    obstacle_size: tuple[float, float]
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frames)

    def table(self):
        """The scalar columns (t, x, y, theta, v, steer, reward, cte, collided) as a DataFrame."""
        import pandas as pd

        return pd.DataFrame([{k: v for k, v in f.items() if np.ndim(v) == 0} for f in self.frames])


def load_steps(path: str | Path) -> StepRecords:
    """Read a `steps/<episode>.npz` written by `StepRecorder.save`; a damaged file (truncated, not an
    npz, arrays missing or of inconsistent lengths, bad `meta`) is a ValueError naming it, so the
    commands report it in one line."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (FileNotFoundError, PermissionError, IsADirectoryError):
        raise
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error, KeyError) as e:
        what = "0 bytes" if path.is_file() and path.stat().st_size == 0 else "not a readable .npz"
        raise ValueError(f"{path}: damaged ({what}: {e.__class__.__name__})") from None
    if not isinstance(arrays, dict):  # np.load of a plain .npy gives an array
        raise ValueError(f"{path}: damaged (a single array, not a steps .npz)")
    try:
        meta = json.loads(str(arrays["meta"])) if "meta" in arrays else {}
    except ValueError:
        raise ValueError(f"{path}: damaged (its meta entry is not JSON)") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: damaged (its meta entry is not a JSON object)")
    _check_arrays(path, arrays)
    size = np.asarray(arrays.get("obstacle_size", np.array([0.35, 0.35])), dtype=float).reshape(-1)
    obstacles = np.asarray(arrays.get("obstacles", np.zeros((0, 2))), dtype=float)
    if size.shape != (2,) or obstacles.size % 2:
        raise ValueError(f"{path}: damaged (obstacles or obstacle_size of the wrong shape)")
    return StepRecords(unpack(arrays), obstacles.reshape(-1, 2), (float(size[0]), float(size[1])), meta)


def _check_arrays(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """The pose keys present and finite, every array one entry per planning step (ragged keys: their
    lengths add up): otherwise frames would silently lack keys or be cut short."""
    for key in POSE:
        if key not in arrays:
            raise ValueError(f"{path}: damaged (no {key!r} array)")
    n = len(arrays["t"])
    for key, arr in arrays.items():
        if key in EXTRA or key.endswith(RAGGED):
            continue
        if key + RAGGED in arrays:
            lengths = arrays[key + RAGGED]
            ok = arr.ndim >= 1 and lengths.ndim == 1 and len(lengths) == n and lengths.min(initial=0) >= 0 \
                and int(lengths.sum()) == len(arr)
        else:
            ok = arr.ndim >= 1 and len(arr) == n
        if not ok:
            raise ValueError(f"{path}: damaged ({key!r} does not have one entry per planning step)")
    for key in POSE:
        if not np.issubdtype(arrays[key].dtype, np.number) or not np.isfinite(arrays[key]).all():
            raise ValueError(f"{path}: damaged (non-finite or non-numeric {key!r})")


@dataclass
class RunSetup:
    """What a results folder's config.yaml describes for drawing: its track(s), a world with its lidar, the car."""

    cfg: dict[str, Any]
    world: Any
    vehicle: Any
    tracks: dict[str, Any] = field(default_factory=dict)  # loaded on demand, by name

    @property
    def lidar(self):
        return self.world.lidar

    @property
    def track(self):
        """The run's track (the first one of a pool)."""
        return self.track_for(None)

    def track_for(self, name: str | None):
        """The track an episode ran on (`meta["track"]`; for a pool, the folder of that name)."""
        from pwl.core.track import Track, TrackError, expand_pool, load_track_folder

        tc = self.cfg["track"]
        if not tc.get("pool"):
            if "" not in self.tracks:
                self.tracks[""] = Track.load(map=tc.get("map"), raceline=tc.get("raceline_file") or tc.get("raceline"),
                                             centerline=tc.get("centerline"), name=tc.get("name"))
            return self.tracks[""]
        folders = expand_pool(tc["pool"])
        folder = folders[0] if name is None else next((f for f in folders if f.name == name), None)
        if folder is None:
            raise TrackError(f"track {name!r} is not in the run's track pool")
        if folder.name not in self.tracks:
            self.tracks[folder.name] = load_track_folder(folder)
        return self.tracks[folder.name]


def has_run_config(run_dir: str | Path) -> bool:
    """Whether `run_dir` is a results folder with a config: its own config.yaml, or an eval track set's
    folder (`<run>/eval_<name>`, `eval.tracks`) inside one."""
    return (Path(run_dir) / "config.yaml").is_file() or eval_set_of(run_dir) is not None


def eval_set_of(run_dir: str | Path) -> tuple[Path, str] | None:
    """(the run, the set's name) for a folder `<run>/eval_<name>` without a config.yaml of its own inside a run
    folder (whether the run's eval.tracks has `name` is read_run_config's check); None otherwise."""
    d = Path(run_dir)
    if (d / "config.yaml").is_file() or not d.name.startswith("eval_") or not (d.parent / "config.yaml").is_file():
        return None
    return d.parent, d.name[len("eval_"):]


def read_run_config(run_dir: str | Path) -> dict[str, Any]:
    """A results folder's config.yaml as a dict; invalid YAML, an empty file or anything but a mapping
    at the top is a ValueError naming the file (FileNotFoundError if there is none). An eval track set's
    folder (`eval_<name>`) reads its run's config with that set's track (and the eval's obstacles and
    opponents, if set), as its episodes ran."""
    found = eval_set_of(run_dir)
    if found is not None:
        cfg = read_run_config(found[0])
        ev = cfg.get("eval") if isinstance(cfg.get("eval"), dict) else {}
        sets = ev.get("tracks") if isinstance(ev.get("tracks"), dict) else {}
        if found[1] not in sets:
            raise ValueError(f"{run_dir}: {found[0] / 'config.yaml'} has no eval track set {found[1]!r}")
        return {**cfg, "track": sets[found[1]],
                **{k: ev[k] for k in ("obstacles", "opponents") if ev.get(k) is not None}}
    cfg_path = Path(run_dir) / "config.yaml"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{run_dir} has no config.yaml (not a pwl results folder)")
    cfg = read_yaml(cfg_path)
    if cfg is None:
        raise ValueError(f"{cfg_path}: empty (not a pwl run config)")
    if not isinstance(cfg, dict):
        raise ValueError(f"{cfg_path}: a {type(cfg).__name__} at the top, not a mapping (not a pwl run config)")
    return cfg


def open_run(run_dir: str | Path) -> RunSetup:
    """Track(s), lidar and vehicle of a results folder (from its config.yaml), for offline drawing."""
    import math

    from envs.world import World
    from pwl.core.interfaces import VehicleParams

    cfg = read_run_config(run_dir)
    try:
        env = cfg["env"]
        vehicle = VehicleParams.of(env.get("vehicle") or {})
        world = World([], vehicle, lidar_beams=env["lidar_beams"], lidar_fov=math.radians(env["lidar_fov_deg"]),
                      lidar_range=env["lidar_range"], lidar_offset=env["lidar_offset"])
        if not isinstance(cfg["track"], dict):
            raise TypeError("track is not a mapping")
    except (KeyError, TypeError, AttributeError, ValueError) as e:
        what = f"no {e} entry" if isinstance(e, KeyError) else str(e)
        raise ValueError(f"{Path(run_dir) / 'config.yaml'}: not a usable pwl run config ({what})") from None
    return RunSetup(cfg, world, vehicle)
