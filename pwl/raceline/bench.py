"""`bench_raceline` (for `python -m pwl.bench`) and the synthetic test track it runs on."""
from __future__ import annotations

import numpy as np

from pwl.raceline.geometry import chords
from pwl.raceline.optimizer import optimize_raceline


def synthetic_centerline(length: float = 300.0, width: float = 3.0, n: int = 3000) -> np.ndarray:
    """A smooth wavy closed track (polar curve with 3rd, 5th and 7th harmonics), constant width."""
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    r = 1.0 + 0.25 * np.cos(3 * t) + 0.1 * np.sin(5 * t + 0.5) + 0.05 * np.cos(7 * t)
    xy = np.column_stack([r * np.cos(t), r * np.sin(t)])
    xy *= length / np.sum(chords(xy))
    return np.column_stack([xy, np.full(n, 0.5 * width), np.full(n, 0.5 * width)])


def bench_raceline(length: float = 300.0, **options) -> dict:
    """Runtime of `optimize_raceline` on a synthetic `length` m track (0.2 m nodes by default),
    as flat `raceline_*` entries for `python -m pwl.bench`."""
    result = optimize_raceline(synthetic_centerline(length), **options)
    tag = f"raceline_{length:.0f}m"
    return {f"{tag}_s": float(result.runtime), f"{tag}_nodes": len(result.alpha),
            f"{tag}_qps": int(result.iterations),
            f"{tag}_cost_ratio": float(result.cost_raceline / result.cost_centerline)}

