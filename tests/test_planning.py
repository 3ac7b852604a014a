"""Planning: closest point with wrap-around, horizon paths, frames, offsets (paper eq. 4)."""
import numpy as np
import pytest

from pwl.core.planning import (ReferencePath, car_to_world, lateral_offsets, left_normals, modified_path, world_to_car,
                          wrap_angle)


def circle(radius=5.0, n=400):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([radius * np.cos(t), radius * np.sin(t), np.full(n, 2.0), wrap_angle(t + np.pi / 2),
                            np.full(n, 1 / radius)])


def test_frame_round_trip_is_identity():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 2)) * 10
    for pose in rng.normal(size=(10, 3)) * [5, 5, 3]:
        np.testing.assert_allclose(car_to_world(world_to_car(pts, pose), pose), pts, atol=1e-12)
        np.testing.assert_allclose(world_to_car(car_to_world(pts, pose), pose), pts, atol=1e-12)


def test_world_to_car_closed_form():
    # car at (1, 2) facing +y: a point 3 m further along +y is 3 m ahead; a point at +x is to the right
    local = world_to_car(np.array([[1.0, 5.0], [2.0, 2.0]]), (1.0, 2.0, np.pi / 2))
    np.testing.assert_allclose(local, [[3.0, 0.0], [0.0, -1.0]], atol=1e-12)


def test_project_and_seam():
    ref = ReferencePath(circle())
    L = 2 * np.pi * 5.0
    assert ref.length == pytest.approx(L, rel=1e-3)
    # a point just before the seam (angle -> 2 pi) and just after it
    for ang, expect in ((-0.01, L - 0.05), (0.01, 0.05)):
        s, _, lat = ref.project((4.5 * np.cos(ang), 4.5 * np.sin(ang)))
        assert s == pytest.approx(expect, abs=2e-3)
        assert lat == pytest.approx(0.5, abs=2e-3)  # inside the CCW circle = left of travel
    L = ref.length
    assert ref.advance(L - 0.05, 0.05) == pytest.approx(0.1)
    assert ref.advance(0.05, L - 0.05) == pytest.approx(-0.1)


def test_closest_index_wraps_with_hint():
    ref = ReferencePath(circle(n=400))
    # hint near the end of the array, point just past index 0: the local window wraps
    assert ref.closest_index((5.0 * np.cos(0.02), 5.0 * np.sin(0.02)), hint=398) in (1, 2)


def test_horizon_evenly_spaced_with_ends_across_seam():
    ref = ReferencePath(circle())
    L = ref.length
    h = ref.horizon(L - 1.0, 2.0, 10, speed=2.0)
    assert h.shape == (10, 4)
    chord = np.hypot(*np.diff(h[:, :2], axis=0).T)
    np.testing.assert_allclose(chord, chord[0], rtol=1e-3)  # even by arc length
    assert ref.project(h[0, :2])[0] == pytest.approx(L - 1.0, abs=1e-3)
    assert ref.project(h[-1, :2])[0] == pytest.approx(1.0, abs=1e-3)
    np.testing.assert_allclose(h[:, 2], 2.0)
    # headings are tangent (CCW circle: position angle + pi/2)
    ang = np.arctan2(h[:, 1], h[:, 0])
    np.testing.assert_allclose(wrap_angle(h[:, 3] - ang - np.pi / 2), 0, atol=1e-3)


def test_offsets_move_along_left_normals():
    ref = ReferencePath(circle())
    h = ref.horizon(3.0, 2.0, 10)
    o = np.linspace(-0.5, 0.5, 10)
    m = modified_path(h, o)
    # on a CCW circle of radius 5 the left normal points to the centre: radius shrinks by o
    np.testing.assert_allclose(np.hypot(m[:, 0], m[:, 1]), 5.0 - o, atol=1e-3)
    np.testing.assert_allclose(np.einsum("ij,ij->i", m[:, :2] - h[:, :2], left_normals(h[:, 3])), o, atol=1e-12)
    # eq. 4 in the car frame: T_c^w(T_w^c t_h + o n_local) equals the world-frame result
    pose = (1.0, -2.0, 0.7)
    local = world_to_car(h, pose)
    n_local = world_to_car(h[:, :2] + left_normals(h[:, 3]), pose) - local
    np.testing.assert_allclose(car_to_world(local + o[:, None] * n_local, pose), m[:, :2], atol=1e-12)
    np.testing.assert_array_equal(modified_path(h, np.zeros(10)), h)


def test_lateral_offsets_inverts_modified_path():
    ref = ReferencePath(circle())
    h = ref.horizon(1.0, 4.0, 10)
    o = 0.3 * np.sin(np.linspace(0, 3, 10))
    m = modified_path(h, o)
    t = np.linspace(0, 1, 200)
    driven = np.column_stack([np.interp(t, np.linspace(0, 1, 10), m[:, 0]), np.interp(t, np.linspace(0, 1, 10), m[:, 1])])
    np.testing.assert_allclose(lateral_offsets(h, driven), o, atol=1e-3)
