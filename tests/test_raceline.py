"""Minimum-curvature raceline (pwl.raceline): geometry, QP, speed profile, tracks, CLI.

The tracks and the independent checks (scipy splines, the raw centerline polyline, the map's distance
transform, closed forms) are in tests/raceline_tracks.py.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pwl.core.track import (TrackError, load_map, load_waypoints, read_centerline_csv,  # noqa: E402
                        read_raceline_csv)
from pwl import raceline as rl  # noqa: E402

from raceline_tracks import (HELDOUT, SKIR, assert_closed_and_c2, body_clearance, centerline_clearance,  # noqa: E402
                             circle, curvature_integral, draw_track_map, make_heldout_track, map_clearance,
                             ring_map, rounded_rectangle)


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def skir_centerline():
    return read_centerline_csv(SKIR / "skir_centerline.csv")


@pytest.fixture(scope="module")
def skir_map():
    return load_map(SKIR / "skir_map.yaml")


@pytest.fixture(scope="module")
def shipped():
    wp, meta = load_waypoints(SKIR / "skir_raceline.csv")
    return wp


@pytest.fixture(scope="module")
def skir_default(tmp_path_factory, skir_centerline):
    result = rl.optimize_raceline(skir_centerline)
    path = tmp_path_factory.mktemp("skir") / "skir_raceline.csv"
    rl.write_raceline(path, result, "skir_centerline.csv")
    return result, path


# --------------------------------------------------------------------------- building blocks


def test_closed_spline_matches_scipy():
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0, 2 * np.pi, 40))
    pts = np.column_stack([(3 + np.cos(3 * t)) * np.cos(t), (3 + np.cos(3 * t)) * np.sin(t)])
    g = rl.node_geometry(pts)
    knots = np.concatenate([[0.0], np.cumsum(g.h)])
    ref = CubicSpline(knots, np.vstack([pts, pts[:1]]), bc_type="periodic")
    np.testing.assert_allclose(g.M, ref(knots[:-1], 2), atol=1e-9)
    np.testing.assert_allclose(g.D, ref(knots[:-1], 1), atol=1e-9)


def test_gauss_newton_jacobian_matches_finite_differences(skir_centerline):
    corridor = rl.build_corridor(skir_centerline, 0.205)
    ref = rl.make_reference(corridor, 0.2, 1.0)
    n = len(ref.pts)
    alpha = 0.3 * np.sin(np.arange(n) / 7.0)
    g = rl.node_geometry(ref.line(alpha))
    Phi, A, J_a, J_m = rl.residual_jacobians(g, ref.normals)
    dM = [-np.linalg.solve(A.toarray(), Phi[c].toarray()) for c in (0, 1)]  # M as alpha moves
    J = J_a.toarray() + J_m[0] @ dM[0] + J_m[1] @ dM[1]

    def rho(a):
        geo = rl.node_geometry(ref.line(a))
        return np.sqrt(geo.ds) * geo.kappa

    direction = np.random.default_rng(1).normal(size=n)
    fd = (rho(alpha + 1e-6 * direction) - rho(alpha - 1e-6 * direction)) / 2e-6
    assert np.max(np.abs(fd - J @ direction)) < 1e-5 * np.max(np.abs(fd))


def small_qp():
    """A linearised QP on an ellipse (~150 nodes) whose bounds bite."""
    corridor = rl.build_corridor(circle(4.0, 1.0, 300) * [1, 0.7, 1, 1], 0.2)
    ref = rl.make_reference(corridor, 0.2, 1.0)
    alpha0 = 0.1 * np.sin(np.arange(len(ref.pts)) / 5.0)
    return rl.linearized_qp(ref.pts, ref.normals, alpha0, ref.lo, ref.hi, 1e-4)


def test_qp_solvers_agree_with_an_independent_bounded_least_squares():
    # Independent: eliminate M through the spline rows (dense solve), then minimise
    # |rho0 + J x|^2 + lam sum ds (alpha - alpha_k)^2 over the box with scipy's BVLS.
    from scipy.optimize import lsq_linear

    qp, g, x0 = small_qp()
    n = qp.n
    E = qp.E.toarray()
    Ea, Em = E[:, :n], E[:, n:]
    T = np.vstack([np.eye(n), -np.linalg.solve(Em, Ea)])       # x = T alpha + t
    t = np.concatenate([np.zeros(n), np.linalg.solve(Em, qp.e)])
    # Q = 2 (J'J + P), c = 2 J' rho0 - 2 P x_k: recover the least-squares form from Q and c.
    Qr, cr = T.T @ qp.Q.toarray() @ T, T.T @ (qp.Q.toarray() @ t + qp.c)
    L = np.linalg.cholesky(0.5 * Qr + 1e-14 * np.eye(n)).T      # 0.5 alpha'Qr alpha = |L alpha|^2
    b = -np.linalg.solve(L.T, 0.5 * cr)
    exact = lsq_linear(L, b, bounds=(qp.lo, qp.hi), method="bvls", tol=1e-14).x
    at_bound = np.isclose(exact, qp.lo, atol=1e-6) | np.isclose(exact, qp.hi, atol=1e-6)
    assert at_bound.sum() > 5 and (~at_bound).sum() > 5  # the bounds bite, not everywhere
    for name in ("piqp", "clarabel"):
        np.testing.assert_allclose(rl.SOLVERS[name](qp, x0), exact, atol=1e-5, err_msg=name)
    np.testing.assert_allclose(rl.solve_osqp(qp, x0), exact, atol=5e-4)  # ADMM: slow to converge


def test_solver_option_gives_the_same_line():
    track = rounded_rectangle(8.0, 4.0, 1.5, 0.8, step=0.1)
    lines = {s: rl.optimize_raceline(track, qp_solver=s).waypoints[:, :2] for s in ("piqp", "clarabel")}
    np.testing.assert_allclose(lines["piqp"], lines["clarabel"], atol=1e-4)
    with pytest.raises(ValueError, match="qp_solver"):
        rl.optimize_raceline(track, qp_solver="ipm")


def test_speed_profile_closed_forms():
    # Constant curvature: v = min(v_max, sqrt(a_lat / kappa)) everywhere, no acceleration.
    v, a, lap = rl.speed_profile(np.full(300, 0.5), 0.1, v_max=8.0, a_lat_max=6.0)
    np.testing.assert_allclose(v, np.sqrt(12.0))
    np.testing.assert_allclose(a, 0.0, atol=1e-9)
    assert lap == pytest.approx(30.0 / np.sqrt(12.0))
    # A long straight between two tight bends: accelerate at a_long, brake at a_brake, v_max.
    kappa = np.zeros(1000)
    kappa[:10] = kappa[500:510] = 2.0
    v, a, _ = rl.speed_profile(kappa, 0.1, v_max=8.0, a_lat_max=6.0, a_long_max=4.0, a_brake_max=6.0)
    assert v.max() == pytest.approx(8.0)
    assert a.max() <= 4.0 + 1e-9 and a.min() >= -6.0 - 1e-9
    assert a.max() > 3.9 and a.min() < -5.9               # the limits are used
    assert np.all(v <= np.sqrt(6.0 / np.maximum(kappa, 1e-9)) + 1e-9)
    # Closed: the acceleration out of the last point reaches the first one.
    assert v[0] ** 2 == pytest.approx(v[-1] ** 2 + 2 * a[-1] * 0.1)


# --------------------------------------------------------------------------- shapes


def test_circle_stays_a_circle():
    # Minimising integral kappa^2 ds = 2 pi / r pushes the line to the largest circle that fits:
    # concentric, on the outer bound, kappa = 1 / (R + w - c).
    R, w = 5.0, 1.0
    result = rl.optimize_raceline(circle(R, w))
    c = result.options.clearance
    r = np.hypot(*result.waypoints[:, :2].T)
    assert np.ptp(r) < 2e-3 and r.mean() == pytest.approx(R + w - c, abs=3e-3)
    np.testing.assert_allclose(result.waypoints[:, 4], 1.0 / (R + w - c), rtol=1e-2)
    # With no room to move the line is the circle itself: kappa = 1 / R.
    tight = rl.optimize_raceline(circle(R, c + 1e-3))
    np.testing.assert_allclose(np.hypot(*tight.waypoints[:, :2].T), R, atol=2e-3)
    np.testing.assert_allclose(tight.waypoints[:, 4], 1.0 / R, rtol=1e-2)
    assert np.ptp(tight.alpha) < 2e-3


def test_rounded_rectangle_cuts_corners_and_uses_the_straights():
    lx, ly, radius, w = 20.0, 10.0, 1.5, 1.0
    track = rounded_rectangle(lx, ly, radius, w)
    result = rl.optimize_raceline(track)
    c = result.options.clearance
    room = w - c
    xy = result.waypoints[:, :2]
    assert centerline_clearance(xy, track).min() >= c - 2e-3
    # At each corner's apex (on its bisector) the line hugs the inside (left: CCW) ...
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        centre, bisector = np.array([sx * lx / 2, sy * ly / 2]), np.array([sx, sy]) / np.sqrt(2)
        rel = xy - centre
        along = rel @ bisector
        across = np.abs(rel @ np.array([-bisector[1], bisector[0]]))
        apex = np.argmin(np.where(along > 0, across, np.inf))
        assert radius - np.linalg.norm(rel[apex]) > 0.9 * room
    # ... and in the middle of each straight it runs along the outer edge: the whole width is used.
    bottom = np.argmin(np.abs(xy[:, 0]) + 100 * (xy[:, 1] > 0))
    right = np.argmin(np.abs(xy[:, 1]) + 100 * (xy[:, 0] < 0))
    assert xy[bottom, 1] < -(ly / 2 + radius) - 0.9 * room
    assert xy[right, 0] > lx / 2 + radius + 0.9 * room
    assert result.max_abs_kappa < 0.5 / radius
    assert curvature_integral(xy) < 0.3 * curvature_integral(track[::2, :2])


def test_track_too_narrow_is_an_error():
    with pytest.raises(TrackError, match="too narrow"):
        rl.optimize_raceline(circle(5.0, 0.15))
    narrow = circle(5.0, 1.0)
    narrow[100:120, 2:] = 0.17  # a pinch point, 0.34 m wide for a 0.31 m car + 2 x 0.05 m
    with pytest.raises(TrackError, match="too narrow"):
        rl.optimize_raceline(narrow)


# --------------------------------------------------------------------------- skir


def test_skir_centerline_is_ccw_with_walls_beyond_the_widths(skir_centerline, skir_map):
    # Driving in row order the loop turns counter-clockwise, so the inner wall (the thin bar)
    # is on the left; both widths end short of the walls (by ~0.3 m: they are conservative).
    # skir's widths are nearly symmetric; the held-out test below tells right from left.
    c = skir_centerline
    xy = c[:, :2]
    area = 0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
    assert area > 0
    clear = map_clearance(xy, skir_map)
    assert np.all(clear >= np.minimum(c[:, 2], c[:, 3]) - 0.06)


def test_skir_beats_the_shipped_raceline(skir_centerline, skir_map, shipped, tmp_path):
    # The shipped line keeps no margin: it touches (and passes 2 cm beyond) the width bounds.
    # With the car's half-width as clearance (0.155 m more room kept than the shipped line),
    # ours is smoother.
    assert centerline_clearance(shipped[:, :2], skir_centerline).min() < 0.0
    result = rl.optimize_raceline(skir_centerline, width_car=0.31, margin=0.0)
    path = tmp_path / "skir.csv"
    rl.write_raceline(path, result)
    rows = assert_closed_and_c2(path)
    xy = rows[:-1, 1:3]
    ours, theirs = curvature_integral(xy), curvature_integral(shipped[:, :2])
    print(f"\nskir integral kappa^2 ds: centerline {curvature_integral(skir_centerline[:, :2]):.1f}, "
          f"shipped {theirs:.3f}, ours (margin 0) {ours:.3f}")
    assert ours <= theirs
    assert centerline_clearance(xy, skir_centerline).min() >= 0.155 - 0.01
    assert map_clearance(xy, skir_map).min() >= 0.155


def test_skir_default_options_keep_the_clearance(skir_default, skir_centerline, skir_map, shipped):
    result, path = skir_default
    rows = assert_closed_and_c2(path)
    xy = rows[:-1, 1:3]
    c = 0.31 / 2 + 0.05
    # Pixel-derived centerline: its polyline zig-zags by a pixel, hence the 1 cm tolerance.
    assert centerline_clearance(xy, skir_centerline).min() >= c - 0.01
    assert map_clearance(xy, skir_map).min() >= c
    assert result.min_edge_distance >= c - 1e-3
    print(f"\nskir default (clearance {c:.3f} m): integral kappa^2 ds {curvature_integral(xy):.3f} "
          f"(shipped {curvature_integral(shipped[:, :2]):.3f}), lap {result.lap_time:.2f} s, "
          f"runtime {result.runtime:.2f} s")
    wp, meta = load_waypoints(path)
    assert meta["psi_convention"] == "north"
    np.testing.assert_allclose(wp[:, :2], result.waypoints[:, :2], atol=1e-6)


def test_skir_centerline_from_map(skir_map, shipped):
    centerline = rl.centerline_from_map(skir_map)
    xy = centerline[:, :2]
    area = 0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
    assert area > 0  # counter-clockwise by default
    # Widths are the distances to the walls on each side: the nearer one is the clearance.
    np.testing.assert_allclose(np.minimum(centerline[:, 2], centerline[:, 3]),
                               map_clearance(xy, skir_map), atol=0.05)
    assert np.median(np.abs(centerline[:, 2] - centerline[:, 3])) < 0.02  # it is the middle
    result = rl.optimize_raceline(centerline)
    line = result.waypoints[:, :2]
    assert map_clearance(line, skir_map).min() >= result.options.clearance - 0.01
    assert curvature_integral(line) <= curvature_integral(shipped[:, :2])
    cw = rl.centerline_from_map(skir_map, direction="cw")
    assert 0.5 * np.sum(cw[:, 0] * np.roll(cw[:, 1], -1) - np.roll(cw[:, 0], -1) * cw[:, 1]) < 0


# --------------------------------------------------------------------------- bounds from a map


def test_map_bounds_on_a_ring_are_the_free_width_less_the_clearance():
    # Ring of free space 2 x 0.6 m wide around a circle of radius 2: along the radial normals
    # of points on the circle the bounds are +-(0.6 - c) (c = 0.205), and -0.1 / +0.1 shifted
    # for points 0.1 m off it; to within the pixels' staircase (0.7 pixel).
    R, w, c, res = 2.0, 0.6, 0.205, 0.01
    free = rl.FreeSpace(ring_map(R, w, res), c)
    phi = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    for off in (0.0, 0.1):
        pts = (R + off) * np.column_stack([np.cos(phi), np.sin(phi)])
        normals = -np.column_stack([np.cos(phi), np.sin(phi)])       # left of a ccw circle
        lo, hi = free.normal_bounds(pts, normals)
        np.testing.assert_allclose(hi, w - c + off, atol=0.75 * res + 1e-3)
        np.testing.assert_allclose(lo, -(w - c) + off, atol=0.75 * res + 1e-3)
    # Points deep in free space: distance to the nearer wall; inside a wall: negative.
    np.testing.assert_allclose(free.distance(np.array([[R, 0.0], [0.0, R + 0.3]])), [w, w - 0.3],
                               atol=0.75 * res)
    assert free.distance(np.array([[R + w + 0.1, 0.0]]))[0] < 0


def test_rasterised_track_has_the_free_width_asked_for():
    # A circle of radius 3 rasterised with 0.95 m of free space a side: at its points the
    # distance to the walls is 0.95 m, to within the pixels' staircase.
    phi = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    xy = 3.0 * np.column_stack([np.cos(phi), np.sin(phi)])
    occ = rl.rasterise_track(xy, 0.95)
    np.testing.assert_allclose(map_clearance(xy, occ), 0.95, atol=0.75 * occ.resolution)
    assert map_clearance(np.array([[0.0, 0.0]]), occ)[0] < 0  # the island is wall


def test_map_bounds_keep_the_body_off_a_circle_s_outer_wall():
    # On a circular track the minimum-curvature line is the largest circle that fits. With the
    # body (rear-axle reference, 0.455 m ahead of it to the front bumper, half-width 0.155 m)
    # and a 5 cm margin, its outer front corner sets the radius:
    # sqrt(ahead^2 + (rho + hw)^2) = R + w - margin. The CSV widths (1 m) are wider than the
    # free space (0.6 m) and are ignored. The outer wall is the nearest of its pixels' squares.
    R, w, margin = 2.0, 0.6, 0.05
    occ = ring_map(R, w, 0.02)
    result = rl.optimize_raceline(circle(R, 1.0, 300), occ)
    assert result.bounds == "map"
    behind, ahead, hw = result.options.footprint()
    rows, cols = np.nonzero(occ.occupied)
    centres = occ.origin[0] + (np.column_stack([cols, rows]) + 0.5) * occ.resolution
    outer = centres[np.hypot(*centres.T) > R]
    R_out = np.hypot(*np.clip(0.0, outer - occ.resolution / 2, outer + occ.resolution / 2).T).min()
    rho = np.sqrt((R_out - margin) ** 2 - ahead ** 2) - hw
    r = np.hypot(*result.waypoints[:, :2].T)
    assert r.mean() == pytest.approx(rho, abs=3e-3) and np.ptp(r) < 0.5 * occ.resolution
    assert R + w - result.options.clearance - r.mean() > 0.02       # the corners, not the sides
    body = body_clearance(result.waypoints, occ)
    assert body.min() >= margin - 1e-3
    assert result.footprint_clearance == pytest.approx(body.min(), abs=2e-3)


@pytest.fixture(scope="module")
def narrow_track(tmp_path_factory):
    """A rounded rectangle whose CSV widths (1.1 m a side) are wider than its map's free space
    (0.55-0.6 m a side), like real circuits' centerline files; as files."""
    folder = tmp_path_factory.mktemp("narrow")
    track = rounded_rectangle(12.0, 6.0, 1.5, 1.1, step=0.1)
    img, origin = draw_track_map(np.column_stack([track[:, :2], np.full((len(track), 2), 0.55)]))
    cv2.imwrite(str(folder / "narrow_map.png"), img)
    (folder / "narrow_map.yaml").write_text(
        f"image: narrow_map.png\nresolution: 0.05\norigin: [{origin[0]}, {origin[1]}, 0.0]\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.25\n")
    np.savetxt(folder / "narrow_centerline.csv", track, delimiter=",",
               header="x_m,y_m,w_tr_right_m,w_tr_left_m")
    return folder


def test_map_bounds_keep_the_footprint_off_the_walls_of_a_narrow_track(narrow_track, capsys):
    occ = load_map(narrow_track / "narrow_map.yaml")
    track = read_centerline_csv(narrow_track / "narrow_centerline.csv")
    trusting = rl.optimize_raceline(track, occ, bounds="csv")      # the CSV's widths: into walls
    assert body_clearance(trusting.waypoints, occ).min() == 0.0
    assert trusting.footprint_clearance == 0.0
    result = rl.optimize_raceline(track, occ)
    body = body_clearance(result.waypoints, occ)
    print(f"\nnarrow track: body clearance {body.min():.3f} m (reported "
          f"{result.footprint_clearance:.3f}), integral kappa^2 ds {result.cost_raceline:.3f}")
    assert body.min() >= result.options.margin - 1e-3
    assert result.footprint_clearance == pytest.approx(body.min(), abs=3e-3)
    assert map_clearance(result.waypoints[:, :2], occ).min() >= result.options.clearance - 1e-3
    assert curvature_integral(result.waypoints[:, :2]) < 0.6 * curvature_integral(track[::2, :2])
    both = rl.optimize_raceline(track, occ, bounds="both")          # the tighter of the two
    assert body_clearance(both.waypoints, occ).min() >= result.options.margin - 1e-3
    with pytest.raises(ValueError, match="need a map"):
        rl.optimize_raceline(track, bounds="map")
    # The CLI refuses the CSV-bounded line (body in a wall): exit 2, one line, nothing written.
    out = narrow_track / "out.csv"
    assert rl.main([str(narrow_track / "narrow_centerline.csv"), "--map",
                    str(narrow_track / "narrow_map.yaml"), "-o", str(out), "--bounds", "csv"]) == 2
    err = capsys.readouterr().err
    assert "body into a wall" in err and len(err.strip().splitlines()) == 1 and not out.exists()


def test_skir_map_bounds_beat_the_shipped_raceline(skir_centerline, skir_map, shipped):
    # The map's free space is wider than skir_centerline.csv's widths: with it the line is
    # smoother than the shipped one while the body keeps the margin from every wall.
    result = rl.optimize_raceline(skir_centerline, skir_map)
    xy = result.waypoints[:, :2]
    ours, theirs = curvature_integral(xy), curvature_integral(shipped[:, :2])
    body = body_clearance(result.waypoints, skir_map)
    print(f"\nskir from the map's free space: integral kappa^2 ds {ours:.3f} (shipped "
          f"{theirs:.3f}), body clearance {body.min():.3f} m, runtime {result.runtime:.2f} s")
    assert ours < theirs
    assert body.min() >= result.options.margin - 1e-3


def test_direction_is_inferred(tmp_path, capsys):
    ccw = circle(4.0, 0.8, 200)
    assert rl.loop_direction(ccw) == "ccw" and rl.loop_direction(ccw[::-1]) == "cw"
    # From the map's sibling raceline (F1TENTH folders: NAME_map.yaml next to NAME_raceline.csv).
    for name in ("heldout_map.yaml", "heldout_map.png"):
        (tmp_path / name).write_bytes((HELDOUT / name).read_bytes())
    assert rl.infer_direction(tmp_path / "heldout_map.yaml")[0] == "ccw"  # nothing to go by
    rows = read_raceline_csv(HELDOUT / "heldout_raceline.csv")[::-1]
    np.savetxt(tmp_path / "heldout_raceline.csv", rows, delimiter=";",
               header=";".join(("s_m", "x_m", "y_m", "psi_rad", "kappa_radpm", "vx_mps", "ax_mps2")))
    direction, why = rl.infer_direction(tmp_path / "heldout_map.yaml")
    assert direction == "cw" and "heldout_raceline.csv" in why
    assert rl.infer_direction(None, HELDOUT / "heldout_centerline.csv")[0] == "ccw"
    # The CLI drives a centerline in its row order, and says so; --direction reverses it.
    src = tmp_path / "loop.csv"
    np.savetxt(src, ccw[::-1], delimiter=",", header="x_m,y_m,w_tr_right_m,w_tr_left_m")
    assert rl.main([str(src), "-o", str(tmp_path / "a.csv")]) == 0
    assert "direction         cw (from the row order of loop.csv)" in capsys.readouterr().out
    assert rl.loop_direction(load_waypoints(tmp_path / "a.csv")[0]) == "cw"
    assert rl.main([str(src), "-o", str(tmp_path / "b.csv"), "--direction", "ccw"]) == 0
    assert "reversed" in capsys.readouterr().out
    assert rl.loop_direction(load_waypoints(tmp_path / "b.csv")[0]) == "ccw"


# --------------------------------------------------------------------------- held-out track


def test_heldout_assets_are_reproducible():
    np.testing.assert_allclose(read_centerline_csv(HELDOUT / "heldout_centerline.csv"),
                               make_heldout_track(), atol=1e-4)
    img, origin = draw_track_map(make_heldout_track())
    assert np.array_equal(cv2.imread(str(HELDOUT / "heldout_map.png"), cv2.IMREAD_UNCHANGED), img)
    occ = load_map(HELDOUT / "heldout_map.yaml")
    assert occ.origin[:2] == pytest.approx(origin) and occ.resolution == 0.05


def test_heldout_map_walls_match_the_widths():
    c = read_centerline_csv(HELDOUT / "heldout_centerline.csv")
    occ = load_map(HELDOUT / "heldout_map.yaml")
    th = np.arctan2(*np.gradient(np.vstack([c[-1:], c, c[:1]])[:, :2], axis=0)[1:-1].T[::-1])
    normal = np.column_stack([-np.sin(th), np.cos(th)])

    def occupied(xy):
        px = np.floor(occ.world_to_pixel(xy)).astype(int)
        return occ.occupied[px[:, 1], px[:, 0]]

    for side, w in ((1.0, c[:, 3]), (-1.0, c[:, 2])):
        assert not occupied(c[:, :2] + side * (w - 0.02)[:, None] * normal).any()
        assert occupied(c[:, :2] + side * (w + 0.08)[:, None] * normal).all()
    assert 60 < np.sum(np.hypot(*np.diff(c[:, :2], axis=0).T)) < 100
    assert 2.0 - 1e-3 <= (c[:, 2] + c[:, 3]).min() and (c[:, 2] + c[:, 3]).max() <= 2.5


def test_heldout_raceline():
    c = read_centerline_csv(HELDOUT / "heldout_centerline.csv")
    occ = load_map(HELDOUT / "heldout_map.yaml")
    path = HELDOUT / "heldout_raceline.csv"
    rows = assert_closed_and_c2(path)
    wp, meta = load_waypoints(path)
    assert meta["psi_convention"] == "north"
    xy = wp[:, :2]
    clearance = 0.31 / 2 + 0.05
    assert centerline_clearance(xy, c).min() >= clearance - 2e-3
    assert map_clearance(xy, occ).min() >= clearance
    ours, centre = curvature_integral(xy), curvature_integral(c[:, :2])
    print(f"\nheld-out integral kappa^2 ds: centerline {centre:.3f}, raceline {ours:.3f}")
    assert ours <= 0.6 * centre
    # The start is on the long straight, heading along it, the car's footprint clear of walls.
    assert map_clearance(c[:1, :2], occ)[0] > 0.95
    assert np.all(np.abs(wp[:10, 4]) < 0.05) and np.cos(wp[0, 3]) > 0.95
    heading = np.array([np.cos(wp[0, 3]), np.sin(wp[0, 3])])
    side = np.array([-heading[1], heading[0]])
    footprint = [wp[0, :2] + a * heading + b * side for a in np.linspace(-0.13, 0.45, 8)
                 for b in np.linspace(-0.155, 0.155, 5)]  # 0.58 m x 0.31 m, rear axle at the waypoint
    assert map_clearance(np.array(footprint), occ).min() > 0.04
    # The shipped file is what the optimiser makes of the centerline today.
    fresh = rl.optimize_raceline(c)
    np.testing.assert_allclose(fresh.waypoints[:, :2], rows[:-1, 1:3], atol=1e-3)


# --------------------------------------------------------------------------- runtime, cache, CLI


def test_bench_300m_track():
    # Timing is `python -m pwl.bench`'s job (no wall-clock asserts here): 1500 nodes at 0.2 m, a
    # few QPs, and the line much smoother than the centerline on a 3 m wide wavy track.
    bench = rl.bench_raceline(map_length=None)
    print(f"\n300 m synthetic track: {bench['raceline_300m_nodes']} nodes at 0.2 m, "
          f"{bench['raceline_300m_s']:.2f} s ({bench['raceline_300m_qps']} QPs), "
          f"integral kappa^2 ds x {bench['raceline_300m_cost_ratio']:.2f}")
    assert bench["raceline_300m_nodes"] == 1500 and bench["raceline_300m_qps"] <= 20
    assert 0.3 < bench["raceline_300m_cost_ratio"] < 0.7


def test_load_or_optimize_caches(tmp_path):
    src = tmp_path / "loop.csv"
    np.savetxt(src, circle(4.0, 0.8, 200), delimiter=",", header="x_m,y_m,w_tr_right_m,w_tr_left_m")
    cache = tmp_path / "cache"
    first = rl.load_or_optimize(src, cache)
    stamp = first.stat().st_mtime_ns
    assert rl.load_or_optimize(src, cache) == first and first.stat().st_mtime_ns == stamp
    assert rl.load_or_optimize(src, cache, margin=0.1) != first
    wp, meta = load_waypoints(first)
    assert meta["psi_convention"] == "north" and len(wp) > 50
    assert first.with_suffix(".json").is_file()
    # With a map: checked against its walls; from the map alone when there is no centerline.
    held = rl.load_or_optimize(HELDOUT / "heldout_centerline.csv", cache,
                               map_path=HELDOUT / "heldout_map.yaml")
    assert json.loads(held.with_suffix(".json").read_text())["min_wall_distance_m"] >= 0.2
    from_map = rl.load_or_optimize(None, cache, map_path=SKIR / "skir_map.yaml")
    assert from_map.name.startswith("skir_map_raceline_") and len(load_waypoints(from_map)[0]) > 100
    with pytest.raises(TrackError, match="runs through a wall"):  # not this map's centerline
        rl.load_or_optimize(src, cache, map_path=SKIR / "skir_map.yaml")


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "pwl.raceline", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_cli(tmp_path):
    out, png = tmp_path / "rl.csv", tmp_path / "rl.png"
    done = run_cli(SKIR / "skir_centerline.csv", "-o", out, "--map", SKIR / "skir_map.yaml",
                   "--plot", png)
    assert done.returncode == 0, done.stderr
    for word in ("length", "kappa^2", "max |kappa|", "min dist to edge", "lap time", "runtime"):
        assert word in done.stdout
    assert load_waypoints(out)[1]["psi_convention"] == "north" and png.stat().st_size > 10000
    # From the map alone.
    done = run_cli("-o", tmp_path / "from_map.csv", "--map", SKIR / "skir_map.yaml", "--v-max", "5")
    assert done.returncode == 0, done.stderr
    assert load_waypoints(tmp_path / "from_map.csv")[0][:, 2].max() <= 5.0 + 1e-6


@pytest.mark.parametrize("case", ["missing", "columns", "narrow", "bounds"])
def test_cli_errors_are_one_line(tmp_path, case):
    src = tmp_path / "bad.csv"
    if case == "columns":
        np.savetxt(src, np.ones((10, 3)), delimiter=",")
    elif case in ("narrow", "bounds"):
        np.savetxt(src, circle(4.0, 0.1 if case == "narrow" else 1.0, 100), delimiter=",")
    done = run_cli(src, "-o", tmp_path / "out.csv", *(["--bounds", "map"] if case == "bounds" else []))
    assert done.returncode == 2
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out.csv").exists()
