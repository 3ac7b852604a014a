"""PPO's per-update log: `train.csv` always, TensorBoard scalars under CleanRL's names if asked.

`train.ppo.log: [csv, tensorboard]` also writes `<run>/tensorboard/events.*` (the optional extra
`pip install -e ".[tensorboard]"`; imported only when asked), so `tensorboard --logdir results/`
shows every run live. On resume the event file is purged from the resumed step on, as train.csv
is rewritten from the checkpoint's rows.
"""
from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from typing import Any, Iterable

from pwl.core.results import CsvLog

LOG_BACKENDS = ("csv", "tensorboard")
TENSORBOARD_DIR = "tensorboard"

# train.csv column -> CleanRL's TensorBoard tag (ppo_continuous_action.py); pwl's extras after.
TENSORBOARD_TAGS = {
    "episodic_return": "charts/episodic_return", "episodic_length": "charts/episodic_length",
    "learning_rate": "charts/learning_rate", "sps": "charts/SPS",
    "value_loss": "losses/value_loss", "policy_loss": "losses/policy_loss", "entropy": "losses/entropy",
    "approx_kl": "losses/approx_kl", "clipfrac": "losses/clipfrac", "bc_loss": "losses/bc_loss",
    "explained_variance": "losses/explained_variance",
    "lap_rate": "charts/lap_rate", "collision_rate": "charts/collision_rate", "lap_time_s": "charts/lap_time_s",
    "mean_abs_offset_m": "charts/mean_abs_offset_m", "log_std": "charts/log_std", "episodes": "charts/episodes",
    "rollout_s": "time/rollout_s", "env_s": "time/env_s", "update_s": "time/update_s",
}


def check_backends(backends: Iterable[str]) -> list[str]:
    """Validate `train.ppo.log` (ValueError: one line, becomes the config error)."""
    backends = list(backends)
    unknown = [b for b in backends if b not in LOG_BACKENDS]
    if unknown:
        raise ValueError(f"unknown log backend {unknown[0]!r}; allowed: {', '.join(LOG_BACKENDS)}")
    if "csv" not in backends:
        raise ValueError("must include csv (train.csv is the run's record; add tensorboard for live logs)")
    if "tensorboard" in backends and importlib.util.find_spec("tensorboard") is None:
        raise ValueError("tensorboard is not installed (pip install -e \".[tensorboard]\")")
    return list(dict.fromkeys(backends))


class TrainLog:
    """One row per update to train.csv (and TensorBoard); `rows` are rewritten first (resume)."""

    def __init__(self, csv_path: Path, columns: list[str], backends: Iterable[str] = ("csv",),
                 rows: list[dict[str, Any]] = ()):
        self.csv = CsvLog(csv_path, columns)
        for row in rows:
            self.csv.write(row)
        self.tb = None
        if "tensorboard" in backends:
            from torch.utils.tensorboard import SummaryWriter

            purge = int(rows[-1]["global_step"]) + 1 if rows else None
            self.tb = SummaryWriter(str(Path(csv_path).parent / TENSORBOARD_DIR), purge_step=purge)

    def write(self, row: dict[str, Any]) -> None:
        self.csv.write(row)
        if self.tb is not None:
            step = int(row["global_step"])
            for key, tag in TENSORBOARD_TAGS.items():
                value = row.get(key)
                if value is not None and not (isinstance(value, float) and math.isnan(value)):
                    self.tb.add_scalar(tag, float(value), step)
            self.tb.flush()

    def close(self) -> None:
        self.csv.close()
        if self.tb is not None:
            self.tb.close()
