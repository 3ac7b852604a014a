"""The `zero` agent: all offsets 0, so the controller tracks the raceline (the expert baseline)."""
from __future__ import annotations

import numpy as np

from pwl.core.interfaces import Agent
from pwl.core.registry import register


@register("agent", "zero")
class ZeroAgent(Agent):
    """Outputs zero offsets whatever it sees (and, with env.action: offsets_speed, the full speed)."""

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        out = np.zeros(self.action_dim)
        if self.obs_spec.get("action") == "offsets_speed":
            out[-1] = 1.0
        return out
