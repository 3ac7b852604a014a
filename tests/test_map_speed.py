"""The shortcuts that keep `pwl.raceline` fast give the numbers of the plain computations they replace:
the map's pixel classification by table (pwl/core/maps.py), the yaw-0 pixel transform, and the body
clearance that skips poses far from every wall (pwl/raceline/mapbounds.py `Footprint._approximate`)."""
from __future__ import annotations

import numpy as np
import pytest

from pwl.core import maps
from pwl.core.maps import OccupancyMap
from pwl.raceline.bench import circuit_centerline, rasterise_track
from pwl.raceline.mapbounds import Footprint, FreeSpace


@pytest.mark.parametrize("dtype, full", [(np.uint8, 255.0), (np.uint16, 65535.0)])
@pytest.mark.parametrize("negate", [0, 1])
@pytest.mark.parametrize("occ, free", [(0.65, 0.196), (0.5, 0.49), (0.99, 0.0)])
def test_the_table_is_the_per_pixel_rule(dtype, full, negate, occ, free):
    rng = np.random.default_rng(1)
    img = rng.integers(0, int(full) + 1, (64, 48)).astype(dtype)
    img[0, :] = np.arange(48)  # the low values and the top ones, where the thresholds bite
    img[1, :] = int(full) - np.arange(48)
    p = img.astype(float) / full if negate else (full - img.astype(float)) / full
    want_occ, want_unknown = p > occ, ~(p > occ) & (p >= free)
    got_occ, got_unknown = maps._classify(img, full, negate, occ, free)
    np.testing.assert_array_equal(got_occ, want_occ)
    np.testing.assert_array_equal(got_unknown, want_unknown)


def test_world_to_pixel_at_yaw_zero_is_the_rotation_by_zero():
    m = OccupancyMap(np.zeros((10, 10), bool), 0.05, (-3.2, 1.7, 0.0))
    xy = np.random.default_rng(2).uniform(-20, 20, (1000, 2))
    d = xy - (-3.2, 1.7)
    u, v = 1.0 * d[:, 0] + 0.0 * d[:, 1], -0.0 * d[:, 0] + 1.0 * d[:, 1]
    np.testing.assert_array_equal(m.world_to_pixel(xy), np.stack([u, v], axis=-1) / 0.05)


def every_pose(fp: Footprint, xy, theta) -> np.ndarray:
    """The transform's smallest value over the outline at every pose (what `_approximate` shortcuts)."""
    return fp.free.distance(fp._place(fp.outline, xy, theta)).min(axis=1)


@pytest.mark.parametrize("half_free", [0.6, 0.95, 1.6])
def test_the_body_clearance_skips_only_what_nobody_reads(half_free):
    """Poses along a circuit (and shifted towards each wall): the poses below `near`, their exact clearance,
    and the smallest clearance and where it is, equal those of evaluating every pose."""
    c = circuit_centerline(length=120.0, wiggles=9, width=2 * half_free, spacing=0.2)
    free = FreeSpace(rasterise_track(c[:, :2], half_free), 0.0)
    xy = c[:, :2]
    heading = np.arctan2(np.roll(xy[:, 1], -1) - xy[:, 1], np.roll(xy[:, 0], -1) - xy[:, 0])
    normal = np.column_stack([-np.sin(heading), np.cos(heading)])
    rng = np.random.default_rng(3)
    poses = xy + rng.uniform(-0.9, 0.9, (len(xy), 1)) * half_free * normal
    theta = heading + rng.normal(0.0, 0.2, len(xy))
    fp = Footprint(free, 0.1249, 0.4551, 0.155, spacing=0.02)
    for near in (0.1, 0.3):
        full = every_pose(fp, poses, theta)
        fast, _ = fp._approximate(poses, theta, near)
        close = full < near
        np.testing.assert_array_equal(fast < near, close)
        np.testing.assert_array_equal(fast[close], full[close])
        assert fast.min() == full.min() and np.argmin(fast) == np.argmin(full)
        assert (fast[~close] >= near).all()
