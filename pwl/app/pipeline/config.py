"""Experiment files: one YAML -> a validated `Experiment`, or a one-line `ConfigError`.

Top level: name, seed, stages, track, obstacles, env, controller, agent, train, eval, output.
Paths are relative to the YAML's own folder unless absolute. `--set a.b=value` overrides are
parsed as YAML scalars. Everything is checked before any work starts: unknown keys, types,
registry names (controller, agent, stage) and missing files.

The same concept as `envs/config.py` one level up: that module validates the env-facing sections, this
one the whole file around them.
"""
from __future__ import annotations

import copy
import re
import unicodedata
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

import pydantic
import yaml

from envs.config import ControllerConfig, EnvConfig, ObstaclesConfig, PathEnvConfig, TrackConfig
from envs.config import OpponentsConfig
from pwl.app.pipeline.tracks import GenerateParams
from pwl.core import registry
from pwl.core.errors import ConfigError
from pwl.core.interfaces import StrictModel
from pwl.core.results import YamlTooLargeError, load_yaml, read_yaml
from pwl.core.track import TrackError, track_files


MAX_EPISODES = 1_000_000  # eval.episodes cap (an absurd count is a typo, not an experiment)
MAX_VARIANTS = 1000  # sweep size cap
SEED_LIMIT = 2**31  # the run seed and the training seeds derived from it stay below it
EVAL_SEED_LIMIT = 2**53  # every eval seed stays below it (exact as a float: a CSV column read as floats, JSON)
EVAL_STREAM = 1_000_000  # run seed s evaluates on EVAL_STREAM * (s + 1) + k by default (docs/design.md §4)
MAX_NAME = 120  # characters of `name` (it becomes a folder name, sweep labels are appended)


class ExperimentTrack(TrackConfig):
    """`raceline: optimize` computes a minimum-curvature raceline from the centerline (cached);
    `generate: {count, seed, ...}` is a pool of tracks made by `pwl.tracks` (cached, see docs/tracks.md)."""

    raceline: Optional[Union[Literal["optimize"], Path]] = TrackConfig.model_fields["raceline"].default
    generate: Optional[GenerateParams] = None

    def env_track(self, raceline: Path | None = None) -> dict:
        """The env's `track` section (`raceline` replaces `optimize`; a generated pool must be
        materialised into `pool` first, see pwl.app.pipeline.execute.prepare)."""
        track = self.model_dump()
        track.pop("generate")
        if track["raceline"] == "optimize":
            track["raceline"] = raceline
        return track


class AgentConfig(registry.RegisteredConfig):
    """`name` of a registered agent (+ `checkpoint` to evaluate, `init` to start training from;
    `allow_model_mismatch`: load a policy trained on another vehicle model, env.vehicle.model)."""

    kind = "agent"
    name: str = "zero"
    checkpoint: Optional[Path] = None
    init: Optional[Path] = None
    allow_model_mismatch: pydantic.StrictBool = False


FrameSide = Annotated[int, pydantic.Field(ge=64, le=8192)]


class EvalConfig(StrictModel):
    """Evaluation episodes and what they write."""

    episodes: int = pydantic.Field(5, ge=1, le=MAX_EPISODES)
    # the first episode's seed (episode k: seed + k); default: 1_000_000 * (experiment seed + 1), so
    # run seeds get disjoint episodes (while episodes <= 1_000_000) and never a training seed
    seed: Optional[int] = pydantic.Field(None, ge=0)
    deterministic: bool = True
    save_steps: bool = False
    video: bool = True
    video_episodes: int = pydantic.Field(1, ge=0, le=1000)
    frames: int = pydantic.Field(3, ge=0, le=1000)  # PNG snapshots of the first video episode
    ppm: float = pydantic.Field(30.0, gt=0, le=1000)  # render scale, pixels per metre (follow view; full view may shrink)
    # full: whole track (fit into max_frame); follow: car-centred, north-up window + overview inset;
    # null: full if the whole track fits max_frame at >= 15 px/m, else follow (envs/render.py)
    view: Optional[Literal["full", "follow"]] = None
    max_frame: tuple[FrameSide, FrameSide] = (1280, 720)  # frame size cap [width, height] in pixels
    fps: Optional[float] = pydantic.Field(30.0, gt=0, le=1000)  # video frame rate; null: one per planning step
    progress_bar: bool = True
    # More track sets to evaluate on, each into <output>/eval_<name>/ (e.g. unseen generated tracks).
    tracks: dict[str, ExperimentTrack] = {}
    # The obstacles of the eval episodes (every track set); default: the experiment's `obstacles`
    # (e.g. train with 6-9 random boxes, evaluate with 2).
    obstacles: Optional[ObstaclesConfig] = None
    # The opponents of the eval episodes; default: the experiment's `opponents`.
    opponents: Optional[OpponentsConfig] = None

    @pydantic.field_validator("tracks")
    @classmethod
    def _folder_names(cls, tracks: dict) -> dict:
        bad = [n for n in tracks if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", n)]
        if bad:  # the name is a folder, eval_<name>/
            raise ValueError(f"{bad[0]!r} is no usable name (letters, digits, _ . -; it names the folder eval_<name>)")
        return tracks


def needs_checkpoint(agent: str) -> bool:
    """Whether the registered agent `agent` plays a policy checkpoint (`agent.checkpoint`: bc, ppo)."""
    return getattr(registry.get("agent", agent), "needs_checkpoint", False)


class Experiment(StrictModel):
    """A whole experiment: what to simulate, which stages to run, where to write."""

    name: str
    seed: int = pydantic.Field(0, ge=0, lt=SEED_LIMIT - 2 * MAX_EPISODES)  # room for eval/BC seed offsets
    stages: list[str] = ["eval"]
    track: ExperimentTrack = pydantic.Field(default_factory=ExperimentTrack)
    obstacles: ObstaclesConfig = pydantic.Field(default_factory=ObstaclesConfig)
    env: EnvConfig = pydantic.Field(default_factory=EnvConfig)
    controller: ControllerConfig = pydantic.Field(default_factory=ControllerConfig)
    opponents: OpponentsConfig = pydantic.Field(default_factory=OpponentsConfig)
    agent: AgentConfig = pydantic.Field(default_factory=AgentConfig)
    train: dict[str, dict[str, Any]] = {}
    eval: EvalConfig = pydantic.Field(default_factory=EvalConfig)
    output: Optional[Path] = None

    @pydantic.field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        if not v or "/" in v or "\\" in v or v.startswith(".") or not v.isprintable():
            raise ValueError("name must be a plain folder name (no '/', not starting with '.', printable)")
        if len(v) > MAX_NAME:
            raise ValueError(f"name is {len(v)} characters long; at most {MAX_NAME}")
        return v

    @property
    def eval_seed0(self) -> int:
        """The first evaluation episode's seed: `eval.seed`, by default EVAL_STREAM * (seed + 1).

        Episode k uses eval_seed0 + k, so the default streams of two run seeds are disjoint (eval.episodes
        <= MAX_EPISODES = EVAL_STREAM), seed 0 keeps its episodes 1,000,000 + k, and no eval seed is a
        training seed of the run (docs/design.md §4)."""
        return self.eval.seed if self.eval.seed is not None else EVAL_STREAM * (self.seed + 1)

    @pydantic.model_validator(mode="after")
    def _eval_seeds(self):
        seed0 = self.eval_seed0
        if seed0 + self.eval.episodes > EVAL_SEED_LIMIT:
            raise ValueError(f"eval.seed: seeds {seed0}..{seed0 + self.eval.episodes - 1} must stay below 2**53")
        return self

    @pydantic.model_validator(mode="after")
    def _stages(self):
        if not self.stages:
            raise ValueError(f"stages: empty, nothing to run; list some of {', '.join(registry.names('stage'))}")
        twice = sorted({s for s in self.stages if self.stages.count(s) > 1})
        if twice:  # the second would only redo the first, into the same files
            raise ValueError(f"stages: {', '.join(twice)} listed twice")
        for stage in self.stages:
            registry.get("stage", stage)
        for stage, params in self.train.items():
            if stage not in registry.names("stage"):
                raise ValueError(f"train.{stage}: not a stage; allowed: {', '.join(registry.names('stage'))}")
            try:
                registry.validate_params("stage", stage, params)
            except registry.ParamsError as e:
                raise registry.ParamsError(".".join(p for p in ("train", stage, e.key) if p), e.message) from None
        return self

    @property
    def output_dir(self) -> Path:
        return self.output if self.output is not None else Path("results") / self.name

    def stage_params(self, stage: str) -> dict[str, Any]:
        """The validated `train.<stage>` section with defaults filled in."""
        return registry.validate_params("stage", stage, self.train.get(stage, {}))

    def for_eval(self) -> "Experiment":
        """The experiment as stage eval runs it: `eval.obstacles` and `eval.opponents`, if set, replace
        `obstacles` and `opponents`."""
        update = {k: getattr(self.eval, k) for k in ("obstacles", "opponents") if getattr(self.eval, k) is not None}
        return self.model_copy(update=update) if update else self

    def with_obstacles_count(self, count) -> "Experiment":
        """The experiment whose random layouts draw `count` boxes (a training stage's `obstacles_count`, validated
        as obstacles.count; None: the experiment itself)."""
        if count is None:
            return self
        if self.obstacles.layout != "random":
            raise ConfigError(f"train.ppo.obstacles_count needs obstacles.layout: random (layout is "
                              f"{self.obstacles.layout!r})")
        try:
            obstacles = ObstaclesConfig.model_validate({**self.obstacles.model_dump(), "count": count})
        except pydantic.ValidationError as e:
            first = e.errors()[0]
            raise ConfigError(f"train.ppo.obstacles_count {count!r}: {first['msg']}") from None
        return self.model_copy(update={"obstacles": obstacles})

    def with_occluded_share(self, share: float) -> "Experiment":
        """The experiment whose random layouts put a box behind a wall in `share` of them (a training stage's
        `occluded_share`: obstacles.occluded_share for that stage only; 0: the experiment itself)."""
        if share <= 0:
            return self
        return self.model_copy(update={"obstacles": self.obstacles.model_copy(update={"occluded_share": float(share)})})

    def env_config(self, raceline: Path | None = None) -> PathEnvConfig:
        """The env-facing sections (`raceline` replaces `optimize` once it is computed)."""
        return PathEnvConfig(track=self.track.env_track(raceline), obstacles=self.obstacles, env=self.env,
                             controller=self.controller.model_dump(), opponents=self.opponents)


# Keys holding paths, resolved against the YAML's folder.
PATH_KEYS = [("track", "map"), ("track", "raceline"), ("track", "centerline"), ("obstacles", "file"),
             ("opponents", "line_file"), ("eval", "opponents", "line_file"),
             ("agent", "checkpoint"), ("agent", "init"), ("output",), ("eval", "obstacles", "file")]


def apply_override(data: dict, assignment: str) -> None:
    """Apply `a.b.c=value` (value parsed as a YAML scalar) to nested dicts in place."""
    if "=" not in assignment:
        raise ConfigError(f"--set expects dotted.key=value, got {assignment!r}")
    key, raw = assignment.split("=", 1)
    parts = key.strip().split(".")
    if not all(parts):
        raise ConfigError(f"--set: bad key {key!r}")
    try:
        value = load_yaml(raw) if raw.strip() else None
    except YamlTooLargeError as e:
        raise ConfigError(f"--set {key}: refused: {e}") from None
    except yaml.YAMLError:
        value = raw
    node = data
    for p in parts[:-1]:
        if node.get(p) is None:
            node[p] = {}
        if not isinstance(node[p], dict):
            raise ConfigError(f"--set {key}: {p!r} is not a section")
        node = node[p]
    node[parts[-1]] = value


def _expand(v: str) -> Path:
    """`v` with a leading ~ or ~user expanded (ConfigError, not RuntimeError, for an unknown user)."""
    try:
        return Path(v).expanduser()
    except RuntimeError:
        raise ConfigError(f"{v}: cannot expand '~' (no such user or no home directory)") from None


def _resolve_entry(v: str, base: Path) -> str:
    """A pool entry (a folder or a glob) against `base`, unless absolute after expanding ~."""
    p = _expand(v)
    return str(p if p.is_absolute() else base / v)


def _resolve_track(track: Any, base: Path) -> Any:
    """A track section's paths against `base`: map/raceline/centerline and pool entries (globs too)."""
    if isinstance(track, (str, list)):
        track = {"pool": track if isinstance(track, list) else [track]}
    if not isinstance(track, dict):
        return track
    if "folder" in track:  # {folder: DIR, raceline: FILE}: the folder's map with one's own line
        track = _from_folder(dict(track), base)
    for key in ("map", "raceline", "centerline"):
        v = track.get(key)
        if isinstance(v, str) and v != "optimize":
            p = _expand(v)
            track[key] = str(p if p.is_absolute() else (base / p).resolve())
    if isinstance(track.get("pool"), list):
        track["pool"] = [_resolve_entry(v, base) if isinstance(v, str) else v for v in track["pool"]]
    return track


def _from_folder(track: dict, base: Path) -> dict:
    """`track: {folder: DIR, raceline: FILE}` as the map, line and name it stands for: the folder's map,
    the given raceline (or centerline), else the folder's own line (pwl.core.track `track_files`)."""
    folder = track.pop("folder")
    if not isinstance(folder, str):
        raise ConfigError(f"track.folder: expected a track folder path, got {folder!r}")
    if "pool" in track or "map" in track:
        raise ConfigError("track.folder gives the map: drop track.map / track.pool")
    path = _expand(folder)
    path = path if path.is_absolute() else base / path
    try:
        files = track_files(path)
    except TrackError as e:
        raise ConfigError(f"track.folder: {e}") from None
    track["map"] = str(files["map"]) if files["map"] is not None else None
    if track.get("raceline") is None and track.get("centerline") is None:
        track["raceline"] = str(files["raceline"]) if files["raceline"] else None
        track["centerline"] = str(files["centerline"]) if not files["raceline"] and files["centerline"] else None
    track.setdefault("name", path.resolve().name)
    return track


def _resolve_paths(data: dict, base: Path) -> None:
    if "track" in data:
        data["track"] = _resolve_track(data["track"], base)
    if isinstance(data.get("eval"), dict) and isinstance(data["eval"].get("tracks"), dict):
        data["eval"]["tracks"] = {k: _resolve_track(v, base) for k, v in data["eval"]["tracks"].items()}
    for keys in PATH_KEYS[3:]:
        node = data
        for k in keys[:-1]:
            node = node.get(k) if isinstance(node, dict) else None
            if not isinstance(node, dict):
                break
        else:
            v = node.get(keys[-1]) if isinstance(node, dict) else None
            if isinstance(v, str) and v != "optimize":
                p = _expand(v)
                node[keys[-1]] = str(p if p.is_absolute() else (base / p).resolve())


def load_experiment(path: str | Path, overrides: list[str] | None = None) -> Experiment:
    """Read, override, resolve and validate an experiment file (ConfigError on any problem)."""
    exps = load_experiments(path, overrides)
    if len(exps) != 1:
        raise ConfigError(f"{path}: has a sweep of {len(exps)} variants; use load_experiments")
    return exps[0]


def load_experiments(path: str | Path, overrides: list[str] | None = None) -> list[Experiment]:
    """Like `load_experiment`, expanding an optional top-level `sweep:` into one experiment per variant.

    `sweep: {controller.name: [pure_pursuit, mpc]}` runs the file once per value (the Cartesian
    product over several keys), each into `<output>/<value>[_<value>...]`, all validated first.
    """
    data, path = _read(path, overrides)
    sweep = data.pop("sweep", None)
    if sweep is None:
        return [validate(data, source=str(path))]
    if not isinstance(sweep, dict) or not sweep or not all(isinstance(v, list) and v for v in sweep.values()):
        raise ConfigError(f"{path}: sweep must map dotted keys to non-empty lists of values")
    import itertools
    import math
    import re

    fixed = [k for k in sweep if k in ("name", "output")]
    if fixed:  # each variant's name and folder are the file's + the variant's label
        raise ConfigError(f"{path}: sweep: {fixed[0]} cannot be swept (each variant writes to <output>/<values>); "
                          f"sweep the settings and give one {fixed[0]}")
    n_variants = math.prod(len(v) for v in sweep.values())
    if n_variants > MAX_VARIANTS:
        raise ConfigError(f"{path}: sweep has {n_variants} variants; at most {MAX_VARIANTS}")
    for key in ("name", "output"):
        if data.get(key) is not None and not isinstance(data[key], str):
            raise ConfigError(f"{path}: {key}: expected a string, got {data[key]!r}")
    base_out = Path(data.get("output") or Path("results") / data["name"])
    exps = []
    for combo in itertools.product(*sweep.values()):
        variant = copy.deepcopy(data)
        for key, value in zip(sweep, combo):
            apply_override(variant, f"{key}={yaml.safe_dump(value, default_flow_style=True).strip()}")
        # A value becomes part of a folder name: keep it to safe characters.
        label = re.sub(r"[^\w.+-]", "_", "_".join(str(v) for v in combo)).lstrip(".") or "_"
        variant["output"] = str(base_out / label)
        variant["name"] = f"{data['name']}-{label}"
        exps.append(validate(variant, source=f"{path} (sweep {label})"))
    return exps


def _read(path: str | Path, overrides: list[str] | None) -> tuple[dict, Path]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"experiment file not found: {path}")
    data = read_yaml(path, ConfigError)
    if data is None:
        raise ConfigError(f"{path}: the file is empty (an experiment needs at least one section, e.g. eval)")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of sections")
    data = copy.deepcopy(data)
    data.setdefault("name", path.stem)
    # A results folder's config.yaml runs again as it is: what the runner added is set aside.
    data.pop("pwl_version", None)
    if isinstance(data.get("track"), dict):
        data["track"].pop("raceline_file", None)
    _resolve_paths(data, path.parent.resolve())
    # --set values were typed in a shell: their paths are relative to the working directory.
    given: dict = {}
    for assignment in overrides or []:
        apply_override(given, assignment)
    _resolve_paths(given, Path.cwd())
    _drop_excluded_track_keys(data.get("track"), given.get("track"))
    _merge(data, given)
    return data, path


SINGLE_TRACK_KEYS, POOL_KEYS = ("map", "raceline", "centerline"), ("pool", "generate", "weights")


def _drop_excluded_track_keys(file_track: Any, given: Any) -> None:
    """A pool given on the command line replaces the file's single track and a map its pool (they
    exclude each other); a key of the same kind (`--set track.generate.seed=1`) merges into the file's."""
    if not isinstance(file_track, dict) or not isinstance(given, dict):
        return
    if given.get("pool") is not None or given.get("generate") is not None:
        dropped = SINGLE_TRACK_KEYS
    elif given.get("map") is not None or given.get("raceline") is not None:
        dropped = POOL_KEYS
    else:
        return
    for k in dropped:
        file_track.pop(k, None)


def _merge(into: dict, new: dict) -> None:
    """Deep-merge `new` into `into` (sections merged, values replaced; an empty section, e.g.
    `--set eval.tracks={}`, replaces the file's)."""
    for k, v in new.items():
        if isinstance(v, dict) and v and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = v


def validate(data: dict, source: str = "config") -> Experiment:
    try:
        exp = Experiment(**data)
    except pydantic.ValidationError as e:
        raise ConfigError(f"{source}: {registry.describe_validation_error(e, Experiment)}") from None
    except ValueError as e:  # registry errors raised outside pydantic's wrapping
        raise ConfigError(f"{source}: {e}") from None
    _check_files(exp, source)
    return exp


def _control_character(text: str) -> str | None:
    """The first control character of `text` (a newline, tab, escape ...), shown escaped, or None."""
    for c in text:
        if unicodedata.category(c) == "Cc":
            return repr(c)
    return None


def _check_paths(exp: Experiment, source: str) -> None:
    """No path with a control character: `output: "a\\nb"` would make a folder whose name no
    listing shows as it is, and a terminal escape in a file name rewrites what the user reads."""
    paths = [(".".join(keys), _get_path(exp, keys)) for keys in PATH_KEYS] + \
        [("track.pool", p) for p in (exp.track.pool or [])]
    for key, p in paths:
        bad = None if p is None else _control_character(str(p))
        if bad is not None:
            raise ConfigError(f"{source}: {key}: a path may not contain control characters (found {bad})")


def _get_path(exp: Experiment, keys: tuple[str, ...]):
    node = exp
    for k in keys:
        node = getattr(node, k, None)
        if node is None:
            return None
    return node


MAX_RECORDED_STEPS = 100_000  # planning steps of one recorded episode: ~7 kB each in memory (~0.7 GB)


def _check_recording(exp: Experiment, source: str) -> None:
    """A recorded episode (steps/*.npz, videos) is held in memory until it ends: its time limit bounds it."""
    ev, env = exp.eval, exp.env
    records = "eval" in exp.stages and (ev.save_steps or (ev.video and ev.video_episodes > 0))
    if records and env.time_limit_s is not None and env.time_limit_s * env.planner_hz > MAX_RECORDED_STEPS:
        raise ConfigError(f"{source}: env.time_limit_s: {env.time_limit_s:g} s is {env.time_limit_s * env.planner_hz:,.0f} "
                          f"planning steps, and eval records each episode's steps in memory (at most "
                          f"{MAX_RECORDED_STEPS:,}): lower it, or set eval.save_steps and eval.video to false")


def _check_files(exp: Experiment, source: str) -> None:
    _check_paths(exp, source)
    _check_recording(exp, source)
    for key, track in [("track", exp.track), *((f"eval.tracks.{k}", t) for k, t in exp.eval.tracks.items())]:
        if track.centerline is not None and track.raceline not in (None, "optimize"):
            raise ConfigError(f"{source}: {key}: both raceline and centerline are given, and the car drives the "
                              "raceline (the centerline would be ignored): drop one, or set raceline: optimize "
                              "to compute the raceline from the centerline")
    produced = set()  # stages that write a checkpoint earlier in this run
    checks = [("track.map", exp.track.map), ("track.centerline", exp.track.centerline),
              ("obstacles.file", exp.obstacles.file),
              ("eval.obstacles.file", exp.eval.obstacles.file if exp.eval.obstacles is not None else None)]
    if exp.track.raceline != "optimize":
        checks.append(("track.raceline", exp.track.raceline))
    elif exp.track.centerline is None and exp.track.map is None:
        raise ConfigError(f"{source}: track.raceline: 'optimize' needs track.centerline or track.map")
    for stage in exp.stages:
        produced |= set(registry.get("stage", stage).produces)  # a Stage: RunContext field -> file
    needs = needs_checkpoint(exp.agent.name)
    if exp.agent.checkpoint is not None and not needs:  # it would be ignored (zero) or fail late (lattice)
        loaders = [n for n in registry.names("agent") if needs_checkpoint(n)]
        raise ConfigError(f"{source}: agent.checkpoint: agent {exp.agent.name!r} loads no checkpoint (only "
                          f"{', '.join(loaders)} do); remove it or change agent.name")
    if exp.agent.init is not None and "ppo" not in exp.stages:
        raise ConfigError(f"{source}: agent.init: only stage ppo starts from it, and stages are "
                          f"[{', '.join(exp.stages)}]; for eval use agent.checkpoint")
    if "checkpoint" not in produced:
        checks.append(("agent.checkpoint", exp.agent.checkpoint))
        checks.append(("agent.init", exp.agent.init))
        if needs and exp.agent.checkpoint is None and "eval" in exp.stages:
            raise ConfigError(f"{source}: agent.checkpoint: agent {exp.agent.name!r} needs a policy.pt "
                              "(or a training stage before eval)")
    for key, p in checks:
        if p is not None and not Path(p).is_file():
            raise ConfigError(f"{source}: {key}: file not found: {p}")
    for key, obstacles in (("obstacles", exp.obstacles), ("eval.obstacles", exp.eval.obstacles)):
        if obstacles is not None and obstacles.layout not in ("none", "random") and obstacles.file is None \
                and exp.track.map is None:
            raise ConfigError(f"{source}: {key}.layout {obstacles.layout!r} needs {key}.file")
