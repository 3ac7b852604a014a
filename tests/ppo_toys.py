"""Toy envs and small experiments for the PPO tests (tests/test_ppo*.py)."""
from __future__ import annotations

import csv
import logging
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from agents.networks import Actor
from pwl.app.pipeline.config import validate

torch.set_num_threads(1)


TOY_SPEC = {"observation": ["toy"], "obs_dim": 2, "horizon": 1}


class ReachEnv(gym.Env):
    """Move a point towards a goal: obs [p, g], p += 0.2 a, reward -|p - g|, time limit 20 steps."""

    metadata = {"render_modes": []}

    def __init__(self, time_limit: int = 20):
        self.observation_space = gym.spaces.Box(-3.0, 3.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.obs_spec = dict(TOY_SPEC)
        self.time_limit = time_limit

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.p, self.g = self.np_random.uniform(-1.0, 1.0, 2)
        self.t = 0
        return np.array([self.p, self.g], np.float32), {}

    def step(self, action):
        self.p = float(np.clip(self.p + 0.2 * float(np.clip(action[0], -1, 1)), -2.0, 2.0))
        self.t += 1
        reward = -abs(self.p - self.g)
        truncated = self.t >= self.time_limit
        info = {"episode_stats": {"lap_completed": True, "collided": False}} if truncated else {}
        return np.array([self.p, self.g], np.float32), reward, False, truncated, info


def toy_fns(n: int) -> list:
    return [partial(ReachEnv) for _ in range(n)]


def toy_exp(tmp_path: Path, init: Path | None = None, **ppo_params):
    params = {"total_steps": 4096, "num_envs": 4, "num_steps": 128, "num_minibatches": 4, "update_epochs": 4,
              "hidden": 64, "layers": 2, "log_std_init": -0.5, "obs_norm_steps": 0, "progress_bar": False,
              "checkpoint_every": 2}
    params.update(ppo_params)
    agent = {"name": "ppo"} if init is None else {"name": "ppo", "init": str(init)}
    return validate({"name": "toy", "seed": 3, "stages": ["ppo"], "agent": agent, "train": {"ppo": params},
                     "output": str(tmp_path)})


def rows(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


@torch.no_grad()
def mean_return(actor: Actor, episodes: int = 40, seed: int = 999) -> float:
    env, total = ReachEnv(), 0.0
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done = False
        while not done:
            a = actor(torch.as_tensor(obs)[None])[0].numpy()
            obs, r, term, trunc, _ = env.step(a)
            total += r
            done = term or trunc
    return total / episodes


# train.csv's timing columns (they differ between otherwise identical runs)
TIMING = {"sps", "wall_time_s", "rollout_s", "env_s", "update_s"}


class Messages(logging.Handler):
    """The `pwl` logger's messages (it does not propagate to pytest's caplog)."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.text = ""

    def emit(self, record):
        self.text += record.getMessage() + "\n"
