"""Failure analysis of an evaluated run: why its collided episodes collided (needs eval.save_steps: true).

    python -m pwl.failures results/nudge_random [--teacher lattice] [-o OUT] [--threshold 0.1] [--all]

For every collided episode of `RUN/steps/*.npz` (pwl/app/results/steps.py):

- **where**: the crash pose (the last substep of the colliding planning step: the pose the env found
  touching), its arc length `s` along the raceline and (x, y);
- **what was hit**: a box or a wall, and which side of the car touched it (front, left, right, rear):
  the parts of the box edges and wall segments (the track's walls, from config.yaml) inside the car's
  footprint at that pose, with the car edge nearest to their centre;
- **the teacher on the same observations**: each planning step's observation is rebuilt from the record
  (lidar, car-frame horizon path, pose, previous offsets: the floats the policy saw, bit for bit) and
  the teacher (`--teacher`, default the lattice planner) plans on the episode's observations in order,
  with its own plan memory, as DAgger's labels are made;
- **when they diverged**: the start of the last run of planning steps before the crash in which
  max |student - teacher| offset exceeds `--threshold` (gaps of up to GAP_STEPS steps allowed), and
  the first such step of the episode;
- **a snapshot strip** around it: `--frames` views (envs/render.py, follow view) from the divergence to
  the crash, student plan red, teacher plan green; and the per-step offsets of both as CSV.

Failure kinds (`kind`), from the plans at the struck box over the approach to it (the planning steps
that had the box within their horizon path):

- `wrong_side`: student and teacher pass the box on opposite sides (a plan's side: where its centre
  line passes the box, at the last step it passes beside it, else at its widest; none if it never
  moves SIDE_M off the box's centre line);
- `late_reaction`: the same side, but the student's plan clears the box (its centre line passes the
  box's lateral extent plus half the car's width) at least LATE_STEPS planning steps after the
  teacher's does, or never does, and the car runs into the box with its front;
- `clip_corner`: the same side, the car touching the box with a flank or its plan clearing it in
  time: less lateral margin than the teacher's;
- `wall_far_side`: a wall contact beside or within PASSED_M behind a box, on the side the car passed it;
- `opponent`: a contact with an opponent car (`opponents:`; the step records keep where each one was);
- `other`: anything else (a wall contact with no box near, a box the teacher cannot be compared on).

Columns of failures.csv beyond the above: `teacher_margin_m` / `student_margin_m`, the largest planned
clearance of each plan at the box on the teacher's side over the approach (negative: never clear);
`teacher_clears_step` / `student_clears_step` and their difference `clears_lag_steps`;
`max_offset_diff_m` over the last divergence, `mean_offset_diff_m` over the episode up to the crash;
`teacher_clear_until_step`, the last step at which the teacher, planning from the student's state,
still found a plan clear of everything it sees (its reported clearance >= 0; lattice only).

Output in OUT (default RUN/failures): failures.csv (one row per collided episode), failures.md (counts
by kind, by object and side, the episodes; with `--all` also the imitation error over every planning
step of every episode, where the teacher's plan bends and where it does not), `epNNN_strip.png` and
`epNNN_offsets.csv` per collided episode. Bad input (not a run folder, no steps saved, an incomplete run, an unusable teacher): exit 2,
one line, nothing written.
"""
from __future__ import annotations

import csv
import io
import math
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from pwl.app.results.crashes import (GAP_STEPS, LATE_STEPS, Stations, box_extent, box_pass, classify, contact, divergence,
                             signed_ahead)
from pwl.app.pipeline.errors import error_types, report
from pwl.app.results.steps import has_run_config, load_steps, open_run
from pwl.core.cli import Parser
from pwl.core.outputs import check_output_file, write_outputs
from pwl.core.results import PARTIAL_HELP, check_complete

KINDS = ("late_reaction", "wrong_side", "clip_corner", "wall_far_side", "opponent", "other")
THRESHOLD_M = 0.1  # max |student - teacher| offset above which the plans differ
BEND_M = 0.1  # --all: a teacher's plan whose largest |offset| reaches this bends (else: keeps to the raceline)
PASSED_M = 3.0  # a wall contact up to this far (rear axle past the box centre, along the raceline) is "after it"
OUT_PATTERNS = ("ep*_strip.png", "ep*_offsets.csv")
COLUMNS = ["episode", "seed", "track", "steps", "crash_step", "t_s", "s_m", "x_m", "y_m", "hit", "box", "side",
           "also_touching", "kind", "diverged_step", "diverged_s_m", "steps_diverged_before_crash",
           "first_diverged_step", "max_offset_diff_m", "mean_offset_diff_m", "offset_diff_at_crash_m", "box_s_m",
           "box_lateral_m",
           "teacher_side", "student_side", "teacher_clears_step", "student_clears_step", "clears_lag_steps",
           "teacher_margin_m", "student_margin_m", "teacher_clearance_at_crash_m", "teacher_clear_until_step",
           "car_lateral_m"]


# --------------------------------------------------------------------------- observations and the teacher


def obs_spec_of(cfg: dict[str, Any]) -> dict[str, Any]:
    """The env's `obs_spec` from a run's config.yaml (its env section validated, defaults filled)."""
    from envs.config import EnvConfig
    from envs.path_env import obs_spec_of as spec

    return spec(EnvConfig(**cfg["env"]))


def record_observation(frames: list[dict[str, Any]], k: int, obs_spec: dict[str, Any]) -> np.ndarray:
    """Planning step `k`'s observation rebuilt from the record: what the env's `Observation` gave the agent
    (the frame is the step's decision state: its pose, scan and horizon path before the car moved)."""
    observation = None
    for observation in _record_observations(frames[: k + 1], obs_spec, k):
        pass
    return observation


def record_observations(frames: list[dict[str, Any]], obs_spec: dict[str, Any]):
    """`record_observation` of every step in order (the moving_objects tracks run once over the episode)."""
    return _record_observations(frames, obs_spec, 0)


def _record_observations(frames: list[dict[str, Any]], obs_spec: dict[str, Any], first: int):
    """The rebuilt observations of steps `first`.. of `frames` (the tracks of moving_objects run from step 0)."""
    from pwl.core.perception import ObjectFeatures
    from pwl.core.planning import world_to_car

    names = obs_spec["observation"]
    feats = ObjectFeatures.of_spec(obs_spec) if "moving_objects" in names else None
    for k, f in enumerate(frames):
        if feats is None and k < first:
            continue
        local = world_to_car(np.asarray(f["horizon_path"], dtype=float), (f["x"], f["y"], f["theta"]))
        # moving_objects from the float32 values the policy saw, as the env computes it
        objects = feats(np.asarray(_scan(f, obs_spec), np.float32), local.astype(np.float32),
                        float(np.float32(f["v"]))) if feats is not None else None
        if k >= first:
            yield _observation(frames, k, obs_spec, local, objects)


def _scan(frame: dict[str, Any], obs_spec: dict[str, Any]) -> np.ndarray:
    """The policy's scan of a frame (the records keep the sensed scan; the policy's lidar_filter applied)."""
    from pwl.core.scans import fill_dropouts

    ranges = np.asarray(frame["lidar"], dtype=float)
    if obs_spec.get("lidar_filter", "none") == "fill_dropouts":
        return fill_dropouts(ranges, float(obs_spec["lidar_range"]))
    return ranges


def _observation(frames: list[dict[str, Any]], k: int, obs_spec: dict[str, Any], local: np.ndarray,
                 objects: np.ndarray | None) -> np.ndarray:
    """Step k's observation from its frame, its car-frame horizon path and its moving_objects value."""
    f, h = frames[k], int(obs_spec["horizon"])
    parts = []
    for name in obs_spec["observation"]:
        if name == "lidar":
            parts.append(_scan(f, obs_spec))
        elif name == "horizon_path":
            parts.append(local.ravel())
        elif name == "pose":
            parts.append(np.array([f["x"], f["y"]], dtype=float))
        elif name == "prev_offsets":
            parts.append(np.asarray(frames[k - 1]["offsets"], dtype=float) if k > 0 else np.zeros(h))
        elif name == "lidar_history":  # newest first; before the episode's first scan: the first scan
            parts.extend(_scan(frames[max(k - j, 0)], obs_spec) for j in range(int(obs_spec["lidar_history"])))
        elif name == "ego_speed":  # the car's speed at the decision (the frame's v)
            parts.append(np.array([f["v"]], dtype=float))
        elif name == "moving_objects":  # the tracks run from the episode's first frame
            parts.append(objects)
        else:
            raise ValueError(f"observation component {name!r} cannot be rebuilt from a steps record")
    return np.concatenate(parts, dtype=np.float32)


def make_teacher(name: str, cfg: dict[str, Any], obs_spec: dict[str, Any]):
    """The teacher agent: a registered agent that plans without a checkpoint; its params are the run's
    own for it (the run's agent section when the run evaluated that planner, else train.dagger.expert_params,
    else train.collect.expert_params) when the run used it."""
    from pwl.core import registry

    factory = registry.get("agent", name)
    if getattr(factory, "needs_checkpoint", False):
        raise ValueError(f"--teacher {name}: plays a checkpoint; give a planner (e.g. lattice)")
    params: dict[str, Any] = {}
    agent = cfg.get("agent") or {}
    train = cfg.get("train") or {}
    if isinstance(agent, dict) and agent.get("name") == name:  # the run's own planner: its params as evaluated
        params = {k: v for k, v in agent.items() if k not in ("name", "checkpoint", "init", "allow_model_mismatch")}
    else:
        for stage in ("dagger", "collect"):
            section = train.get(stage) if isinstance(train, dict) else None
            if isinstance(section, dict) and section.get("expert") == name:
                params = dict(section.get("expert_params") or {})
                break
    speed_entry = obs_spec.get("action") == "offsets_speed"  # + the speed ratio (compared: the offsets only)
    return registry.make("agent", name, obs_spec=obs_spec, action_dim=int(obs_spec["horizon"]) + speed_entry,
                         **params)


def teacher_plans(frames: list[dict[str, Any]], teacher, obs_spec: dict[str, Any]) -> tuple[np.ndarray, list]:
    """The teacher's offsets (n, H) on the episode's observations in order (clipped to ±max_offset, as the
    env would apply them) and its reported clearance per step (None where it reports none)."""
    teacher.reset()
    m, h = float(obs_spec["max_offset"]), int(obs_spec["horizon"])
    plans, clear = [], []
    for observation in record_observations(frames, obs_spec):
        plan = np.asarray(teacher.act(observation, deterministic=True), dtype=float)[:h]
        plans.append(np.clip(plan, -m, m))
        last = getattr(teacher, "last", None)
        clear.append(last.get("clearance") if isinstance(last, dict) else None)
    return np.array(plans).reshape(len(frames), -1), clear


# --------------------------------------------------------------------------- one episode


def crash_pose(frame: dict[str, Any]) -> tuple[float, float, float]:
    sub = frame.get("substeps")
    if sub is not None and len(sub):
        return float(sub[-1][0]), float(sub[-1][1]), float(sub[-1][2])
    return float(frame["x"]), float(frame["y"]), float(frame["theta"])


def crash_opponents(frame: dict[str, Any]) -> np.ndarray | None:
    """The opponent cars at the crash (k, 6): x, y, theta after the step's last substep, front, rear, half
    width (None in an episode without opponents)."""
    opp = frame.get("opponents")
    if opp is None or not len(opp):
        return None
    opp = np.asarray(opp, dtype=float).reshape(-1, 7)
    sub = frame.get("opponent_substeps")
    pose = np.asarray(sub, dtype=float)[-1, :, :3] if sub is not None and len(sub) else opp[:, :3]
    return np.column_stack([pose, opp[:, 4:7]])


def crash_step(records) -> int | None:
    return next((k for k, f in enumerate(records.frames) if f.get("collided")), None)


def student_offsets(records) -> np.ndarray:
    frames = records.frames
    for key in ("offsets", "horizon_path", "lidar"):
        if key not in frames[0]:
            raise ValueError(f"episode {records.meta.get('episode')}: the steps record has no {key!r} "
                             "(written by an older version?)")
    return np.array([np.asarray(f["offsets"], dtype=float) for f in frames])


def analyse_episode(records, track, vehicle, obs_spec, teacher, threshold: float = THRESHOLD_M,
                    late_steps: int = LATE_STEPS, plans=None) -> dict[str, Any] | None:
    """The failure row of a collided episode (None if it did not collide) and what its strip needs
    (`plans`: the teacher's `teacher_plans` on it, if already made)."""
    from pwl.core.planning import ReferencePath

    frames = records.frames
    crash = crash_step(records)
    if crash is None:
        return None
    student = student_offsets(records)
    teacher_o, teacher_clear = plans if plans is not None else teacher_plans(frames, teacher, obs_spec)
    diff = np.abs(student - teacher_o).max(axis=1)
    onset, first = divergence(diff, crash, threshold, GAP_STEPS)
    ref = ReferencePath(track.waypoints)
    stations = Stations(ref, frames)
    pose = crash_pose(frames[crash])
    s_car, _, l_car = ref.project(pose[:2])
    hit = contact(pose, vehicle, records.obstacles, records.obstacle_size, track.walls, crash_opponents(frames[crash]))
    need_car = vehicle.width / 2
    passing: dict[str, Any] = {}
    box_s = box_l = None
    if hit["hit"] == "box":
        box_s, _, box_l = ref.project(records.obstacles[hit["box"]])
        need = box_extent(ref, box_s, records.obstacle_size) + need_car
        passing = box_pass(stations, crash, box_s, box_l, need, student, teacher_o)
    elif len(records.obstacles):  # a wall: beside or just after a box, on the side the car passed it?
        near = []
        for i, b in enumerate(records.obstacles):
            sb, _, lb = ref.project(b)
            behind = signed_ahead(ref, sb, s_car)  # how far the rear axle is past the box centre
            if -(vehicle.length + 0.5) <= behind <= PASSED_M:
                near.append((abs(behind), i, sb, lb))
        if near:
            _, i, box_s, box_l = min(near)
            _, _, l_contact = ref.project(hit["point"])
            passed = 1 if l_car >= box_l else -1
            passing = {"far_side": (l_contact - box_l) * passed > 0 and (l_contact - l_car) * passed > 0,
                       "student_side": passed}
    kind = classify(hit, passing, late_steps)
    name = {1: "left", -1: "right"}
    row = {"episode": records.meta.get("episode"), "seed": records.meta.get("seed"), "track": records.meta.get("track"),
           "steps": len(frames), "crash_step": crash, "t_s": float(frames[crash]["t"]), "s_m": s_car,
           "x_m": pose[0], "y_m": pose[1], "hit": hit["hit"], "box": hit["box"], "side": hit["side"],
           "also_touching": hit["also"], "kind": kind, "diverged_step": onset,
           "diverged_s_m": float(stations.s0[onset]) if onset is not None else None,
           "steps_diverged_before_crash": crash - onset if onset is not None else None,
           "first_diverged_step": first,
           "max_offset_diff_m": float(diff[onset if onset is not None else crash:crash + 1].max()),
           "mean_offset_diff_m": float(diff[:crash + 1].mean()), "offset_diff_at_crash_m": float(diff[crash]), "box_s_m": box_s, "box_lateral_m": box_l,
           "teacher_side": name.get(passing.get("teacher_side")), "student_side": name.get(passing.get("student_side")),
           "teacher_clears_step": passing.get("teacher_clears_step"),
           "student_clears_step": passing.get("student_clears_step"),
           "clears_lag_steps": None if passing.get("student_clears_step") is None
           or passing.get("teacher_clears_step") is None
           else passing["student_clears_step"] - passing["teacher_clears_step"],
           "teacher_margin_m": passing.get("teacher_margin_m"), "student_margin_m": passing.get("student_margin_m"),
           "teacher_clearance_at_crash_m": teacher_clear[crash],
           "teacher_clear_until_step": next((k for k in range(crash, -1, -1) if teacher_clear[k] is not None
                                             and teacher_clear[k] >= 0), None)
           if any(c is not None for c in teacher_clear) else None, "car_lateral_m": l_car}
    return {"row": row, "student": student, "teacher": teacher_o, "diff": diff, "stations": stations,
            "hit": hit, "crash": crash, "onset": onset}


# --------------------------------------------------------------------------- outputs


def _normals(path: np.ndarray) -> np.ndarray:
    """Left unit normals of a polyline (H, 2), from its own geometry (for drawing)."""
    t = np.gradient(path, axis=0)
    t /= np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-12)[:, None]
    return np.column_stack([-t[:, 1], t[:, 0]])


def strip_steps(crash: int, onset: int | None, count: int) -> list[int]:
    """`count` planning steps from the divergence (or 10 steps before the crash) to the crash."""
    start = onset if onset is not None else max(crash - 10, 0)
    return sorted(set(np.linspace(start, crash, max(count, 1)).round().astype(int).tolist()))


def draw_strip(renderer, records, vehicle, result: dict[str, Any], count: int) -> bytes:
    """PNG of a few planning steps from the divergence to the crash (student red, teacher green)."""
    import cv2

    from envs.render import SCALE, SHIFT
    from envs.world import box_polygons

    frames, crash = records.frames, result["crash"]
    corners = box_polygons(records.obstacles, records.obstacle_size)
    trail = np.array([(f["x"], f["y"]) for f in frames])
    panels = []
    for k in strip_steps(crash, result["onset"], count):
        f = frames[k]
        pose = crash_pose(f) if k == crash else None  # the crash step drawn at the touching pose
        img = renderer.draw(f, corners, vehicle, rgb=False, pose=pose, trail=trail[:k + 1])
        hp = np.asarray(f["horizon_path"], dtype=float)
        path = hp + result["teacher"][k][:, None] * _normals(hp)
        off = renderer.crop_offset(*(pose[:2] if pose is not None else (f["x"], f["y"]))) \
            if renderer.view == "follow" else (0, 0)
        pts = renderer.to_px(path, off)
        cv2.polylines(img, [pts], False, (0, 160, 0), 2, cv2.LINE_AA, SHIFT)
        for p in pts:
            cv2.circle(img, (int(p[0]), int(p[1])), 3 * SCALE, (0, 160, 0), -1, cv2.LINE_AA, SHIFT)
        label = f"step {k}: max |student - teacher| {result['diff'][k]:.2f} m"
        if k == crash:
            label = f"step {k}: hit {result['hit']['hit']} ({result['hit']['side']})"
        elif k == result["onset"]:
            label += " (diverged)"
        cv2.putText(img, label, (8, 42), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, "red: student, green: teacher, yellow: horizon", (8, img.shape[0] - 10),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(img)
    sep = np.full((panels[0].shape[0], 4, 3), 255, np.uint8)
    strip = np.hstack([p for img in panels for p in (img, sep)][:-1])
    ok, buf = cv2.imencode(".png", strip)
    if not ok:  # pragma: no cover
        raise ValueError("could not encode the strip PNG")
    return buf.tobytes()


def _fmt(v, exact: bool = False) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (float, np.floating)):
        return "" if not math.isfinite(v) else (repr(float(v)) if exact else f"{float(v):.6g}")
    return str(v)


def to_csv(rows: list[dict[str, Any]], columns: list[str], exact: bool = False) -> str:
    """CSV text; floats to 6 significant digits, or (`exact`) as the shortest repr that reads back the same."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_fmt(r.get(c), exact) for c in columns])
    return buf.getvalue()


def offsets_csv(result: dict[str, Any], frames: list[dict[str, Any]]) -> str:
    """Per planning step up to the crash: student and teacher offsets and their largest difference."""
    h = result["student"].shape[1]
    cols = ["step", "t_s", "s_m", "max_abs_diff_m"] + [f"student_{j}" for j in range(h)] + \
        [f"teacher_{j}" for j in range(h)]
    rows = []
    for k in range(result["crash"] + 1):
        r = {"step": k, "t_s": float(frames[k]["t"]), "s_m": float(result["stations"].s0[k]),
             "max_abs_diff_m": float(result["diff"][k])}
        r.update({f"student_{j}": float(result["student"][k, j]) for j in range(h)})
        r.update({f"teacher_{j}": float(result["teacher"][k, j]) for j in range(h)})
        rows.append(r)
    return to_csv(rows, cols, exact=True)


def _median(values) -> str:
    v = [float(x) for x in values if x is not None]
    return f"{np.median(v):.2f}" if v else "-"


def _lead(row: dict[str, Any]) -> int | None:
    """Planning steps before the crash at which the teacher, from the student's state, still planned clear."""
    k = row.get("teacher_clear_until_step")
    return None if k is None else row["crash_step"] - k


def summary_markdown(run: Path, rows: list[dict[str, Any]], episodes: int, teacher: str, threshold: float) -> str:
    """failures.md: counts by kind, by object and side, and one line per collided episode."""
    n = len(rows)
    lines = [f"# Failures of {run}", "",
             f"{n} of {episodes} episodes collided (teacher: {teacher}; plans differ where max |student - "
             f"teacher| offset > {threshold:g} m).", ""]
    lines += ["| kind | episodes | share | median steps diverged before the crash | median max offset diff in it (m) "
              "| median steps the teacher still had a clear plan before the crash |", "|---|---|---|---|---|---|"]
    by_kind = Counter(r["kind"] for r in rows)
    for kind in KINDS:
        sel = [r for r in rows if r["kind"] == kind]
        share = f"{100 * len(sel) / n:.0f} %" if n else "-"
        lines.append(f"| {kind} | {by_kind.get(kind, 0)} | {share} | "
                     f"{_median(r['steps_diverged_before_crash'] for r in sel)} | "
                     f"{_median(r['max_offset_diff_m'] for r in sel)} | "
                     f"{_median(_lead(r) for r in sel)} |")
    lines += ["", "| hit | side | episodes |", "|---|---|---|"]
    for (hit, side), count in sorted(Counter((r["hit"], r["side"]) for r in rows).items()):
        lines.append(f"| {hit} | {side} | {count} |")
    never = sum(1 for r in rows if r["diverged_step"] is None)
    lines += ["", f"Plans agreeing up to the crash (the teacher would have driven the same): {never} of {n}.",
              "", "| episode | seed | s (m) | hit | side | kind | diverged at step (crash) | teacher / student side "
              "| teacher / student margin (m) | strip |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        sides = f"{r['teacher_side'] or '-'} / {r['student_side'] or '-'}"
        margins = "-" if r["teacher_margin_m"] is None else f"{r['teacher_margin_m']:.2f} / {r['student_margin_m']:.2f}"
        div = "-" if r["diverged_step"] is None else str(r["diverged_step"])
        lines.append(f"| {r['episode']} | {r['seed']} | {r['s_m']:.1f} | {r['hit']}"
                     f"{'' if r['box'] is None else ' ' + str(r['box'])} | {r['side']} | {r['kind']} | "
                     f"{div} ({r['crash_step']}) | {sides} | {margins} | [png](ep{int(r['episode']):03d}_strip.png) |")
    return "\n".join(lines) + "\n"


def steps_files(run: Path) -> list[Path]:
    files = sorted((run / "steps").glob("*.npz")) if (run / "steps").is_dir() else []
    if not files:
        raise ValueError(f"{run}: no per-step records in {run / 'steps'} (evaluate with eval.save_steps: true)")
    return files


def analyse_run(run: Path, out: Path, teacher_name: str = "lattice", threshold: float = THRESHOLD_M,
                frames: int = 4, late_steps: int = LATE_STEPS, all_episodes: bool = False
                ) -> tuple[dict[Path, Any], list[dict[str, Any]]]:
    """Every output file {path: content} of the analysis of `run` into `out`, and the rows (nothing written);
    `all_episodes`: the teacher plans on every episode, and failures.md gets the imitation error table."""
    from envs.render import Renderer

    files = steps_files(run)
    setup = open_run(run)
    obs_spec = obs_spec_of(setup.cfg)
    teacher = make_teacher(teacher_name, setup.cfg, obs_spec)
    renderers: dict[str, Any] = {}
    outputs: dict[Path, Any] = {}
    rows = []
    imitation: list[tuple[bool, np.ndarray, np.ndarray]] = []  # (collided, max |diff|, max |teacher|) per step
    for path in files:
        records = load_steps(path)
        track = setup.track_for(records.meta.get("track"))
        collided = crash_step(records) is not None
        plans = None
        if all_episodes:
            plans = teacher_plans(records.frames, teacher, obs_spec)
            imitation.append((collided, np.abs(student_offsets(records) - plans[0]).max(axis=1),
                              np.abs(plans[0]).max(axis=1)))
        if not collided:
            continue
        result = analyse_episode(records, track, setup.vehicle, obs_spec, teacher, threshold, late_steps, plans)
        row = result["row"]
        if row["episode"] is None:
            row["episode"] = int(path.stem) if path.stem.isdigit() else len(rows)
        rows.append(row)
        if track.name not in renderers:
            renderers[track.name] = Renderer(track, setup.lidar, ppm=60.0, view="follow", max_frame=(480, 480))
        stem = f"ep{int(row['episode']):03d}"
        outputs[out / f"{stem}_strip.png"] = draw_strip(renderers[track.name], records, setup.vehicle, result, frames)
        outputs[out / f"{stem}_offsets.csv"] = offsets_csv(result, records.frames)
    outputs[out / "failures.csv"] = to_csv(rows, COLUMNS)
    text = summary_markdown(run, rows, len(files), teacher_name, threshold)
    if all_episodes:
        text += imitation_markdown(imitation, threshold)
    outputs[out / "failures.md"] = text
    return outputs, rows


def imitation_markdown(steps: list[tuple[bool, np.ndarray, np.ndarray]], threshold: float) -> str:
    """`--all`: max |student - teacher| offset over every planning step, by the episode's outcome and by
    whether the teacher's plan bends (max |teacher offset| >= BEND_M) or keeps to the raceline."""
    lines = ["", "## Imitation error over every planning step", "",
             f"max over the horizon of |student - teacher| offset per planning step; the teacher's plan "
             f"bends where its largest |offset| >= {BEND_M:g} m.", "",
             "| episodes | teacher's plan | steps | mean (m) | 95th percentile (m) | steps > threshold |",
             "|---|---|---|---|---|---|"]
    for label, want in (("clean", False), ("collided", True)):
        diff = [d for c, d, _ in steps if c == want]
        bend = [b for c, _, b in steps if c == want]
        if not diff:
            continue
        d, b = np.concatenate(diff), np.concatenate(bend)
        for name, sel in (("straight", b < BEND_M), ("bends", b >= BEND_M), ("any", np.ones(len(d), bool))):
            if sel.any():
                lines.append(f"| {label} ({len(diff)}) | {name} | {int(sel.sum())} | {d[sel].mean():.3f} | "
                             f"{np.percentile(d[sel], 95):.3f} | {100 * (d[sel] > threshold).mean():.1f} % |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m pwl.failures", description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="an evaluated run folder whose eval saved steps (eval.save_steps: true)")
    parser.add_argument("--teacher", default="lattice", help="the planner to compare with (a registered agent "
                        "without a checkpoint; default lattice)")
    parser.add_argument("-o", "--out", type=Path, default=None, help="output folder (default RUN/failures)")
    parser.add_argument("--threshold", type=float, default=THRESHOLD_M,
                        help="max |student - teacher| offset (m) above which the plans differ (default 0.1)")
    parser.add_argument("--late-steps", type=int, default=LATE_STEPS,
                        help="planning steps after the teacher's plan clears the box that make the student's late")
    parser.add_argument("--frames", type=int, default=4, help="views per snapshot strip (default 4)")
    parser.add_argument("--all", action="store_true", help="run the teacher on every episode, not only the "
                        "collided ones, and add the imitation error over all planning steps to failures.md")
    parser.add_argument("--partial", action="store_true", help=PARTIAL_HELP)
    parser.add_argument("--debug", action="store_true", help="show the traceback of an input error")
    args = parser.parse_args(argv)
    out = args.out if args.out is not None else args.run / "failures"
    try:
        if not (math.isfinite(args.threshold) and args.threshold > 0):
            raise ValueError(f"--threshold {args.threshold}: give a distance > 0 in metres")
        if not 1 <= args.frames <= 20:
            raise ValueError(f"--frames {args.frames}: give 1 to 20")
        if args.late_steps < 1:
            raise ValueError(f"--late-steps {args.late_steps}: give 1 or more")
        if not args.run.is_dir():
            raise ValueError(f"{args.run}: not a folder (give an evaluated run folder)")
        if not has_run_config(args.run):
            raise ValueError(f"{args.run} has no config.yaml (not a pwl results folder)")
        if not args.partial:
            check_complete(args.run)
        steps_files(args.run)
        if out.exists() and not out.is_dir():
            raise ValueError(f"-o {out}: is a file; give a folder")
        check_output_file(out / "failures.csv", "-o", create_parents=True)
        outputs, rows = analyse_run(args.run, out, args.teacher, args.threshold, args.frames, args.late_steps,
                                    args.all)
        stale = [p for pattern in OUT_PATTERNS for p in (out.glob(pattern) if out.is_dir() else ()) if p not in outputs]
        write_outputs(outputs)
        for p in stale:  # strips of episodes an earlier analysis of this folder named
            p.unlink(missing_ok=True)
    except (*error_types(), KeyError, ValueError) as e:  # bad input: one line, exit 2 (pwl/app/pipeline/errors.py)
        if args.debug:
            raise
        return report(e)
    counts = Counter(r["kind"] for r in rows)
    kinds = ", ".join(f"{k} {counts[k]}" for k in KINDS if counts[k])
    print(f"{len(rows)} collided episodes{': ' + kinds if kinds else ''} -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
