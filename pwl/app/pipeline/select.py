"""`train.ppo.select`: the PPO stage's policy chosen among its snapshots on validation episodes.

With `train.ppo.snapshot_every: N` the PPO stage keeps the actor every N planning steps and at the end
(`snapshots/policy_<global step>.pt`, agents/ppo.py). With `select: {episodes, seed}` each snapshot then drives
the same validation episodes (the eval section's env, seeds `seed` + k, deterministic actions): the one with the
most clean laps (ties: the shorter mean lap time of its clean laps, then the later snapshot) becomes policy.pt;
the last actor stays as snapshots/ and `selection.csv` lists every snapshot's figures (`chosen` marks the pick).
The validation seeds must be kept apart from the seeds a result is reported on (the default 3,000,000 + k is
the validation range of docs/nudging.md).
"""
from __future__ import annotations

import logging
import math
from pathlib import Path

from tqdm import tqdm

from agents.policy import CheckpointError
from agents.ppo import POLICY_NAME, SNAPSHOTS, SelectParams
from pwl.core.results import atomic_write_bytes, csv_text

log = logging.getLogger("pwl")
SELECTION_CSV = "selection.csv"
COLUMNS = ["snapshot", "global_step", "episodes", "laps", "collisions", "lap_time_s", "chosen"]


def snapshots(out_dir: Path) -> list[Path]:
    """The run's policy snapshots, oldest first."""
    return sorted((Path(out_dir) / SNAPSHOTS).glob("policy_*.pt"))


def score(rows: list[dict]) -> dict:
    """Clean laps, collisions and the mean lap time of the clean laps (nan without one) of validation episodes."""
    laps = [r["lap_time_s"] for r in rows if r["lap_completed"]]
    return {"episodes": len(rows), "laps": len(laps), "collisions": sum(bool(r["collided"]) for r in rows),
            "lap_time_s": sum(laps) / len(laps) if laps else math.nan}


def best(rows: list[dict]) -> int:
    """Index of the pick: most laps, then the shortest mean lap time, then the latest."""
    def key(i: int):
        r = rows[i]
        return r["laps"], -(r["lap_time_s"] if r["laps"] else math.inf), i
    return max(range(len(rows)), key=key)


def select_snapshot(exp, ctx, params: SelectParams) -> Path:
    """Validate every snapshot of the run, copy the best to policy.pt, write selection.csv; returns policy.pt."""
    from pwl.app.pipeline.evaluate import build_agent, run_episode

    out = Path(ctx.out_dir)
    found = snapshots(out)
    if not found:
        raise CheckpointError(f"train.ppo.select: no snapshots in {out / SNAPSHOTS} (train.ppo.snapshot_every)")
    ev = exp.for_eval()
    env = ctx.make_env(ev)
    rows = []
    for path in tqdm(found, desc=f"select {exp.name}", unit="snapshot", disable=None if ev.eval.progress_bar else True):
        agent = build_agent(ev, env, path)
        episodes = [run_episode(env, agent, params.seed + k)[0] for k in range(params.episodes)]
        rows.append({"snapshot": path.name, "global_step": int(path.stem.split("_")[1]), **score(episodes)})
    env.close()
    pick = best(rows)
    for i, r in enumerate(rows):
        r["chosen"] = i == pick
    atomic_write_bytes(out / POLICY_NAME, found[pick].read_bytes())
    # written last and whole: a stage interrupted before it is not complete
    atomic_write_bytes(out / SELECTION_CSV, csv_text(rows, COLUMNS).encode())
    r = rows[pick]
    log.info(f"select: {found[pick].name} ({r['laps']}/{r['episodes']} clean laps on validation seeds "
             f"{params.seed}+k, of {len(rows)} snapshots; the last: {rows[-1]['laps']}) -> {out / POLICY_NAME}")
    return out / POLICY_NAME
