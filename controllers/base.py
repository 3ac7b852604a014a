"""The base of the geometric controllers (Pure Pursuit, Stanley, LQR): the path as a `Polyline`."""
from __future__ import annotations

import numpy as np

from pwl.core.geometry import Polyline
from pwl.core.interfaces import Controller


class PolylineController(Controller):
    """The path as a plain-float `Polyline`, rebuilt once per planning step (pwl/core/geometry.py)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._line: Polyline | None = None

    def reset(self) -> None:
        super().reset()
        self._line = None

    def set_path(self, path: np.ndarray) -> None:
        super().set_path(path)
        self._line = Polyline(self.path) if len(self.path) else None
