"""The map lookups of pwl/raceline/mapbounds.py split over the cores (`split_rows`) give what one thread gives,
bit for bit: the bilinear distance, the exact distance to the wall squares, the body clearance, and a whole
raceline from skir's map."""
import numpy as np
import pytest

import pwl.raceline.mapbounds as mb
from pwl import raceline as rl
from pwl.core.paths import ASSETS
from pwl.core.track import load_map, read_centerline_csv

SKIR = ASSETS / "tracks" / "skir"


@pytest.fixture(scope="module")
def skir_free():
    return mb.FreeSpace(load_map(SKIR / "skir_map.yaml"), 0.2)


def _both(monkeypatch, fn):
    """fn() on one thread, then split in parts of a few rows over 3 threads."""
    monkeypatch.setattr(mb, "cores", lambda: 1)
    one = fn()
    monkeypatch.setattr(mb, "cores", lambda: 3)
    monkeypatch.setattr(mb, "_SPLIT", 10)
    return one, fn()


def test_distance_and_exact_split_equal_one_thread(monkeypatch, skir_free):
    rng = np.random.default_rng(0)
    lo, hi = np.array(skir_free.occ.extent[:2]), np.array(skir_free.occ.extent[2:])
    xy = rng.uniform(lo, hi, size=(5001, 2))
    one, split = _both(monkeypatch, lambda: skir_free.distance(xy))
    np.testing.assert_array_equal(one, split)
    one, split = _both(monkeypatch, lambda: skir_free.exact(xy))
    for a, b in zip(one, split):
        np.testing.assert_array_equal(a, b)


def test_body_clearance_split_equals_one_thread(monkeypatch, skir_free):
    wp = rl.optimize_raceline(read_centerline_csv(SKIR / "skir_centerline.csv")).waypoints
    xy, theta = wp[:, :2], wp[:, 3]
    one, split = _both(monkeypatch, lambda: mb.Footprint(skir_free, 0.12, 0.46, 0.155).clearance(xy, theta, 0.3))
    for a, b in zip(one, split):
        np.testing.assert_array_equal(a, b)


def test_a_raceline_from_the_map_split_equals_one_thread(monkeypatch):
    centre, occ = read_centerline_csv(SKIR / "skir_centerline.csv"), load_map(SKIR / "skir_map.yaml")
    one, split = _both(monkeypatch, lambda: rl.optimize_raceline(centre, occ).waypoints)
    np.testing.assert_array_equal(one, split)


def test_nested_splits_run_in_the_calling_thread(monkeypatch):
    monkeypatch.setattr(mb, "cores", lambda: 2)
    monkeypatch.setattr(mb, "_SPLIT", 2)
    rows = np.arange(10.0)
    inner = mb.split_rows(lambda a: np.concatenate([mb.split_rows(lambda b: b * 2.0, len(r), r) for r in [a]]),
                          len(rows), rows)
    np.testing.assert_array_equal(inner, rows * 2.0)
