"""The `zero` agent: all offsets 0, so the controller tracks the raceline (the expert baseline)."""
from __future__ import annotations

import numpy as np

from pwl.core.interfaces import Agent
from pwl.core.registry import register


@register("agent", "zero")
class ZeroAgent(Agent):
    """Outputs zero offsets whatever it sees."""

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        return np.zeros(self.action_dim)
