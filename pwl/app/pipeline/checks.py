"""What `pwl.run` checks before anything is written (`prepare`), beyond the schema of config.py.

- the output folder: a creatable, writable folder (names within the file system's limits), not
  locked by a live run (pwl.core.results.RunLock);
- the env: built once (track, map yaml, obstacle files, controller), reset once at the first eval
  seed (a random layout is drawn, a start pose clear of the obstacles found) and stepped once;
- every checkpoint the run will load (`agent.checkpoint` for eval, `agent.init` for ppo, the PPO
  checkpoint `train.ppo.resume` continues from, `train.bc.dataset`): readable, and recorded with
  this env's observation/action spec.
"""
from __future__ import annotations

import errno
import math
import os
from pathlib import Path

import numpy as np

from pwl.app.pipeline.config import ConfigError, Experiment, needs_checkpoint
from pwl.core import registry
from pwl.core.results import FolderLockedError, RunLock


def check_output(out_dir: Path) -> None:
    """ConfigError unless `out_dir` can be created and written; FolderLockedError if a run holds it."""
    out = Path(os.path.abspath(out_dir))
    if len(os.fsencode(out)) > 3800:  # PATH_MAX is 4096; files inside need room too
        raise ConfigError(f"output: the path is {len(os.fsencode(out))} bytes long; at most 3800")
    existing = out
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(f"output: {existing} is a file, not a folder")
    try:
        name_max = os.pathconf(existing, "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = 255
    for part in out.parts:
        if len(os.fsencode(part)) > name_max - 40:  # room for ".<name>.<pid>.<random>.tmp"
            raise ConfigError(f"output: folder name {part[:40]!r}... is {len(os.fsencode(part))} bytes; "
                              f"at most {name_max - 40}")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(f"output: cannot write into {existing} "
                          f"({os.strerror(errno.EACCES).lower()}; choose another output)")
    if existing == out:
        holder = RunLock.holder(out)
        if holder is not None:
            raise FolderLockedError(f"{out} is in use by {holder}; wait for it or choose another output")


def check_env(exp: Experiment, ctx) -> None:
    """Build, reset and step the env once; then check the checkpoints the run will load against it."""
    for stage in ("collect", "dagger"):  # a training stage's boxes behind walls: random layouts only
        share = exp.stage_params(stage).get("occluded_share", 0.0) if stage in exp.stages else 0.0
        if share > 0 and exp.obstacles.layout != "random":
            raise ConfigError(f"train.{stage}.occluded_share {share:g} needs obstacles.layout: random "
                              f"(layout is {exp.obstacles.layout!r})")
    if "ppo" in exp.stages:  # the training envs' own box count: a random layout's, valid as obstacles.count
        exp.with_obstacles_count(exp.stage_params("ppo").get("obstacles_count"))
    if "bc" in exp.stages and exp.stage_params("bc")["network"]["kind"] == "conv1d":
        if "ppo" in exp.stages[exp.stages.index("bc"):]:
            raise ConfigError("train.bc.network kind conv1d: stage ppo fine-tunes the MLP actor only "
                              "(stop before ppo, e.g. stages: [collect, bc, dagger, eval])")
        if not {"lidar", "lidar_history"} & set(exp.env.observation):
            raise ConfigError(f"train.bc.network kind conv1d needs lidar or lidar_history in env.observation "
                              f"(has {list(exp.env.observation)})")
    _check_heads(exp)
    env = ctx.make_env(exp)
    try:
        obs, _ = env.reset(seed=exp.eval_seed0)
        obs, reward, *_ = env.step(np.zeros(env.action_space.shape))
        if not (np.all(np.isfinite(obs)) and math.isfinite(reward)):
            raise ConfigError("the env gives non-finite observations or rewards with these settings")
        check_checkpoints(exp, env)
        check_planners(exp, env)
    finally:
        env.close()
    if exp.eval.obstacles is not None and "eval" in exp.stages:  # its layouts must be drawable as well
        env = ctx.make_env(exp.for_eval())
        try:
            env.reset(seed=exp.eval_seed0)
        finally:
            env.close()


def check_planners(exp: Experiment, env) -> None:
    """Build every planner the run will ask to plan (the eval agent when it needs no checkpoint, the collect
    and dagger experts with their expert_params) against the env, so that what they refuse (e.g. a lattice
    option the env's action cannot carry) is refused before any stage runs."""
    planners = []
    if "eval" in exp.stages and not needs_checkpoint(exp.agent.name):
        planners.append((exp.agent.name, exp.agent.params))
    for stage in ("collect", "dagger"):
        params = exp.stage_params(stage) if stage in exp.stages else {}
        if params.get("expert") is not None:
            planners.append((params["expert"], params.get("expert_params") or {}))
    for name, params in planners:
        registry.make("agent", name, obs_spec=env.obs_spec, action_dim=env.action_space.shape[0], **params)


def _check_heads(exp: Experiment) -> None:
    """train.bc.head candidates (agents/candidates.py): a lattice expert; dagger continues with the same head (ppo
    fine-tunes either head)."""
    if "bc" not in exp.stages:
        return
    head, later = exp.stage_params("bc")["head"]["kind"], exp.stages[exp.stages.index("bc"):]
    collect = exp.stage_params("collect")
    if head == "candidates" and "collect" in exp.stages and collect["expert"] != "lattice":
        raise ConfigError(f"train.bc.head kind candidates classifies the lattice's candidates: needs "
                          f"train.collect.expert lattice (has {collect['expert']})")
    if head == "candidates" and exp.env.action == "offsets_speed":  # a swerve's own speed is no speed level
        for stage in ("collect", "dagger"):
            if stage in exp.stages and (exp.stage_params(stage).get("expert_params") or {}).get(
                    "swerve_lat_accel_mps2") is not None:
                raise ConfigError(f"train.bc.head kind candidates with env.action offsets_speed: the classes are the "
                                  f"lattice's speed levels, and train.{stage}.expert_params swerve_lat_accel_mps2 "
                                  "labels each swerve with its own speed (unset it, or use the offsets head)")
    if "dagger" in later and exp.stage_params("dagger")["head"]["kind"] != head:
        raise ConfigError(f"train.dagger.head kind {exp.stage_params('dagger')['head']['kind']}: the bc policy it "
                          f"continues has head {head} (set train.dagger.head.kind: {head})")


def check_checkpoints(exp: Experiment, env) -> None:
    """Load every policy/dataset the stages will read and compare its spec with `env`'s."""
    produced: set[str] = set()
    source = None  # the stage that wrote the latest demonstrations so far
    classes = None  # the lattice params of the classifier the stages train so far (a candidates head), else None
    spec = env.obs_spec
    for stage in exp.stages:
        if stage in ("bc", "dagger") and exp.stage_params(stage)["weight"]["kind"] == "slow" \
                and spec.get("action", "offsets") != "offsets_speed":
            raise ConfigError(f"train.{stage}.weight kind slow weighs the labels that slow the car: needs env.action "
                              f"offsets_speed (has {spec.get('action', 'offsets')})")
        if stage == "eval" and "checkpoint" not in produced and exp.agent.checkpoint is not None \
                and needs_checkpoint(exp.agent.name):
            _load_policy(exp.agent.checkpoint, spec, "agent.checkpoint", exp.agent.allow_model_mismatch)
        if stage == "ppo" and exp.agent.init is not None:
            blob = _load_policy(exp.agent.init, spec, "agent.init", exp.agent.allow_model_mismatch)
            if "conv" in blob.get("arch", {}):
                raise ConfigError(f"agent.init: {exp.agent.init} is a conv1d actor (train.bc.network); stage ppo "
                                  "fine-tunes the MLP actor only")
            head = blob.get("arch", {}).get("head")
            classes = None if head is None else dict(head.get("lattice") or {})
        if stage == "ppo" and exp.stage_params("ppo").get("resume"):
            _check_ppo_resume(Path(exp.output_dir), spec)
        if stage == "bc":  # its own data set if given (it is the one used), else the latest of this run
            bc = exp.stage_params("bc")
            _check_demonstrations(exp, env, "stage bc", "train.bc.dataset", bc.get("dataset"),
                                  bc.get("target") == "expert", source)
            if bc.get("dataset") is not None and bc["weight"]["kind"] == "replan":
                _check_episode_steps(Path(bc["dataset"]))
            classes = exp.stage_params("collect")["expert_params"] if bc["head"]["kind"] == "candidates" else None
            if bc.get("dataset") is not None and classes is not None:
                _check_candidate_labels(Path(bc["dataset"]), spec, classes)
        if stage == "dagger":
            _check_demonstrations(exp, env, "stage dagger", None, None, True, source)
        if stage == "ppo" and exp.stage_params("ppo").get("bc_coef", 0) > 0:
            given = exp.stage_params("ppo").get("bc_dataset")
            _check_demonstrations(exp, env, "train.ppo.bc_coef > 0", "train.ppo.bc_dataset", given, True, source)
            if given is not None and classes is not None:  # a classifier's BC term trains on the labels' classes
                _check_candidate_labels(Path(given), spec, classes, "train.ppo.bc_dataset")
        temperature = exp.stage_params("ppo").get("temperature", 1.0) if stage == "ppo" else 1.0
        if temperature != 1.0 and classes is None:
            raise ConfigError(f"train.ppo.temperature {temperature:g} divides a "
                              "classifier's logits (train.bc.head kind candidates); this ppo stage fine-tunes offsets, "
                              "whose spread is train.ppo.log_std_init")
        if "dataset" in getattr(registry.get("stage", stage), "produces", ()):
            source = stage
        produced |= set(getattr(registry.get("stage", stage), "produces", ()))


def _check_demonstrations(exp: Experiment, env, who: str, key: str | None, given, expert: bool,
                          source: str | None) -> None:
    """The data set `who` will read: `given` (the file its `key` names), else the one stage `source`
    of this run writes; `expert`: it must hold expert offsets (labels of train.collect.expert)."""
    from agents.policy import CheckpointError

    if given is not None:
        _load_dataset(Path(given), exp, env, key, expert)
    elif source is None:
        also = f", or set {key}" if key else ""
        raise CheckpointError(f"{who} needs {'expert ' if expert else ''}demonstrations: run `collect`"
                              f"{' (with train.collect.expert)' if expert else ''} before it{also}")
    elif expert and source == "collect" and exp.stage_params("collect").get("expert") is None:
        raise CheckpointError(f"{who} needs expert offsets, but stage collect records none: set train.collect.expert "
                              "(e.g. lattice)")


def _check_candidate_labels(path: Path, spec: dict, lattice: dict, who: str = "train.bc.head candidates") -> None:
    """A classifier trained on a given data set (`who` reads it): every expert label is one of the lattice's
    candidates."""
    from agents.candidates import CandidateTable

    with np.load(path, allow_pickle=False) as z:
        CandidateTable(spec, lattice).labels(z["obs"], z["expert"], f"{who}: {path}")


def _check_episode_steps(path: Path) -> None:
    """train.bc.weight kind replan reads each sample's step in its episode (collect records it)."""
    import numpy as np

    from agents.policy import CheckpointError

    with np.load(path, allow_pickle=False) as z:
        if "episode_step" not in z.files:
            raise CheckpointError(f"train.bc.weight kind replan: {path} has no episode steps (episode_step; "
                                  "collected before this option): collect it again or use kind bend")


def _load_dataset(path: Path, exp: Experiment, env, key: str, expert: bool) -> None:
    from agents.bc import dataset_meta, load_dataset
    from agents.policy import CheckpointError

    try:
        data, _ = load_dataset(path, expect=dataset_meta(exp, env))
    except (OSError, ValueError, KeyError, EOFError) as e:
        if isinstance(e, CheckpointError):
            raise CheckpointError(f"{key}: {e}") from None
        raise CheckpointError(f"{key}: {path}: not a readable dataset ({e.__class__.__name__})") from None
    if expert and "expert" not in data:
        raise CheckpointError(f"{key}: {path} has no expert offsets (collect it with train.collect.expert)")


def _check_ppo_resume(out_dir: Path, spec: dict) -> None:
    """`train.ppo.resume`: the training checkpoint (if there is one yet) must load and fit this env."""
    from agents import ppo
    from agents.policy import CheckpointError

    path = out_dir / ppo.CHECKPOINT_NAME
    if not path.is_file():
        return
    try:
        ppo.agent_from_checkpoint(ppo.load_checkpoint(path), spec, str(path))
    except CheckpointError as e:
        raise CheckpointError(f"train.ppo.resume: {e}") from None


def _load_policy(path: Path, spec: dict, key: str, allow_model_mismatch: bool = False) -> dict:
    from agents.policy import CheckpointError, load_policy

    try:
        return load_policy(path, spec, allow_model_mismatch)[1]
    except CheckpointError as e:
        raise CheckpointError(f"{key}: {e}") from None
