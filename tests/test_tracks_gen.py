"""Generated tracks (pwl.tracks) and track pools: every track passes the checks and is lapped,
pools switch tracks at reset (seeded), start poses never lie in a wall, bad input exits 2."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from envs.path_env import PathPlanningEnv
from envs.world import box_corners
from pwl.app.pipeline.tracks import GenerateParams, generate_one, main, pure_pursuit_lap
from pwl.core.track import load_map, load_track_folder, load_waypoints, read_centerline_csv, track_files
from pwl.core.trackcheck import check_track

SMALL = GenerateParams(count=3, seed=5, length=(70.0, 90.0))


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen")
    return [generate_one(out, SMALL.seed, i, SMALL) for i in range(3)]


def test_generated_tracks_are_distinct_valid_and_lapped(generated):
    tracks = [load_track_folder(f) for f in generated]
    assert len({round(t.length, 3) for t in tracks}) == 3
    metas = [json.loads((f / "meta.json").read_text()) for f in generated]
    # directions alternate, psi conventions alternate in pairs (what the files really hold)
    assert [m["direction"] for m in metas][:2] in (["ccw", "cw"], ["cw", "ccw"])
    convs = [load_waypoints(track_files(f)["raceline"])[1]["psi_convention"] for f in generated]
    assert convs == [m["psi_convention"] for m in metas] and set(convs) == {"north", "x"}
    for f, t, m in zip(generated, tracks, metas):
        assert 70.0 <= read_centerline_length(f) <= 90.5
        area = np.sum(t.waypoints[:, 0] * np.roll(t.waypoints[:, 1], -1) - np.roll(t.waypoints[:, 0], -1) * t.waypoints[:, 1])
        assert (area > 0) == (m["direction"] == "ccw")  # the raceline drives the stated direction
        assert check_track(t).clearance.min() >= 0.02
        lap = pure_pursuit_lap(f)  # an independent run of the env, zero offsets from s = 0
        assert lap["pp_lap"] and not lap["pp_collided"]


def read_centerline_length(folder):
    xy = read_centerline_csv(track_files(folder)["centerline"])[:, :2]
    return float(np.sum(np.hypot(*(np.roll(xy, -1, axis=0) - xy).T)))


def test_map_free_space_matches_the_centerline_widths(generated):
    # distance transform of the free space at the centerline points ~ the nearer width (within a pixel)
    files = track_files(generated[0])
    occ = load_map(files["map"])
    cl = read_centerline_csv(files["centerline"])
    dt = cv2.distanceTransform((~occ.occupied).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    cr = np.floor(occ.world_to_pixel(cl[:, :2])).astype(int)
    d = dt[cr[:, 1], cr[:, 0]] * occ.resolution
    np.testing.assert_allclose(d, np.minimum(cl[:, 2], cl[:, 3]), atol=2.5 * occ.resolution)


def test_generation_is_seeded_and_independent_of_count(generated, tmp_path):
    again = generate_one(tmp_path, SMALL.seed, 1, SMALL)
    for name in ("centerline", "raceline"):
        assert track_files(again)[name].read_bytes() == track_files(generated[1])[name].read_bytes()
    other = generate_one(tmp_path / "o", SMALL.seed + 1, 1, SMALL)
    assert track_files(other)["centerline"].read_bytes() != track_files(generated[1])[name].read_bytes()


def test_pool_switches_tracks_at_reset_seeded_with_fixed_spaces(generated):
    cfg = {"track": [str(f) for f in generated], "env": {"observation": ["lidar", "horizon_path"]}}
    env = PathPlanningEnv(cfg)
    seq = [env.reset(seed=s)[1]["track"] for s in range(12)]
    assert set(seq) == {f.name for f in generated}
    env2 = PathPlanningEnv(cfg)
    assert [env2.reset(seed=s)[1]["track"] for s in range(12)] == seq
    assert env.observation_space == env2.observation_space
    obs, info = env.reset(seed=0, options={"track": 2})
    assert info["track"] == generated[2].name and env.observation_space.contains(obs)
    assert env.ref.length == pytest.approx(env.track.length)
    for bad in (len(generated), -1, 1.5, True, generated[0].name):  # an index into the pool, nothing else
        with pytest.raises(ValueError, match="reset options track: an index"):
            env.reset(seed=0, options={"track": bad})


def test_no_start_pose_in_a_wall_over_200_resets(generated):
    env = PathPlanningEnv({"track": [str(f) for f in generated] + ["assets/tracks/heldout"],
                           "env": {"observation": ["horizon_path"]}})
    v = env.vehicle
    for seed in range(200):
        env.reset(seed=seed)
        m = env.model
        # independent: corners and edge midpoints of the footprint on free cells of the map image
        c = box_corners(m.x, m.y, m.theta, v.length - v.rear_overhang, v.rear_overhang, v.width / 2)
        pts = np.vstack([c, 0.5 * (c + np.roll(c, 1, axis=0)), [[m.x, m.y]]])
        occ = env.track.occupancy
        cr = np.floor(occ.world_to_pixel(pts)).astype(int)
        assert not occ.occupied[cr[:, 1], cr[:, 0]].any()
        assert not env.world.car_collides()


def test_cli_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    assert main(["generate", str(tmp_path / "out"), "--count", "2", "--width", "0.5"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "width" in err
    assert not (tmp_path / "out").exists()
    assert main(["generate", str(tmp_path / "out"), "--length", "90,40"]) == 2
    assert not (tmp_path / "out").exists()
    capsys.readouterr()
    assert main(["generate", str(tmp_path / "out"), "--corners", "2,8"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "corners" in err
    assert not (tmp_path / "out").exists()


def test_corner_count_range_reaches_the_polygon_loops():
    """`corners` sets the star polygon's corner count: a 3-corner loop has fewer curvature peaks than a
    30-corner one of the same length (runs of curvature above its mean, median over 6 seeds)."""
    from pwl.app.pipeline.tracks import _curvature, _polygon_loop, _resample

    def peaks(corners):
        counts = []
        for seed in range(6):
            xy = _polygon_loop(np.random.default_rng(seed), 4000, corners)
            xy = xy * 300.0 / np.sum(np.hypot(*(np.roll(xy, -1, axis=0) - xy).T))
            k = np.abs(_curvature(_resample(xy, 0.2)))
            big = k > k.mean()
            counts.append(int(np.sum(big & ~np.roll(big, 1))))
        return np.median(counts)

    assert peaks((3, 3)) <= 4 < 10 <= peaks((30, 30))


def test_run_on_a_pool_with_eval_track_sets(generated, tmp_path, monkeypatch):
    import pandas as pd
    import yaml

    from pwl.app.pipeline.run import main as run

    monkeypatch.chdir(tmp_path)  # the generated pool is cached under ./results/.cache/tracks
    exp = {"name": "pool", "stages": ["eval"], "track": [str(f) for f in generated[:2]],
           "env": {"observation": ["lidar", "horizon_path"]}, "output": str(tmp_path / "out"),
           "eval": {"episodes": 2, "video": False, "progress_bar": False,
                    "tracks": {"other": {"pool": [str(generated[2])]},
                               "gen": {"generate": {"count": 1, "seed": 7, "length": [70, 90]}},
                               "both": {"pool": [str(generated[2])], "order": "cycle",
                                        "generate": {"count": 1, "seed": 7, "length": [70, 90]}}}}}
    (tmp_path / "e.yaml").write_text(yaml.safe_dump(exp))
    assert run([str(tmp_path / "e.yaml")]) == 0
    assert set(pd.read_csv(tmp_path / "out" / "episodes.csv").track) <= {f.name for f in generated[:2]}
    assert set(pd.read_csv(tmp_path / "out" / "eval_other" / "episodes.csv").track) == {generated[2].name}
    gen = pd.read_csv(tmp_path / "out" / "eval_gen" / "episodes.csv")
    assert set(gen.track) == {"gen7_000"} and gen.lap_completed.all()
    resolved = yaml.safe_load((tmp_path / "out" / "config.yaml").read_text())
    assert len(resolved["eval"]["tracks"]["gen"]["pool"]) == 1  # the generated folders are recorded
    both = pd.read_csv(tmp_path / "out" / "eval_both" / "episodes.csv")  # pool + generate: the union
    assert set(both.track) == {generated[2].name, "gen7_000"}
    assert len(resolved["eval"]["tracks"]["both"]["pool"]) == 2


def test_generated_pool_paths_are_absolute(tmp_path, monkeypatch):
    """The cache's folders come back absolute from a relative cache dir, so config.yaml (which lists
    them) runs again from any working directory; the second call reuses the cache."""
    import pwl.app.pipeline.tracks as tracks

    calls = []

    def fake_generate(out, p):
        calls.append(out)
        for i in range(p.count):
            (Path(out) / f"gen{p.seed}_{i:03d}").mkdir(parents=True)

    monkeypatch.setattr(tracks, "generate", fake_generate)
    monkeypatch.chdir(tmp_path)
    first = tracks.generated_pool({"count": 2, "seed": 7}, "cache")
    assert len(first) == 2 and all(f.is_absolute() and f.is_dir() for f in first)
    assert all(tmp_path.resolve() / "cache" in f.parents for f in first)
    monkeypatch.chdir("/")
    assert tracks.generated_pool({"count": 2, "seed": 7}, tmp_path / "cache") == first and len(calls) == 1


def test_a_pool_generated_twice_at_once_keeps_the_first_in_place(tmp_path, monkeypatch):
    """Two runs generating the same pool at once (a sweep's workers): the one that finishes second keeps the
    first one's folders (which that run is reading) and discards its own copy."""
    import pwl.app.pipeline.tracks as tracks

    seen = {"calls": 0}

    def fake_generate(out, p):
        seen["calls"] += 1
        (Path(out) / f"gen{p.seed}_000").mkdir(parents=True)
        (Path(out) / f"gen{p.seed}_000" / "who").write_text(str(seen["calls"]))
        if seen["calls"] == 1:  # while the first run generates, a second one generates the same pool and finishes
            seen["second"] = tracks.generated_pool({"count": 1, "seed": 9}, tmp_path / "cache")

    monkeypatch.setattr(tracks, "generate", fake_generate)
    first = tracks.generated_pool({"count": 1, "seed": 9}, tmp_path / "cache")
    assert first == seen["second"] and first[0].is_dir()
    assert (first[0] / "who").read_text() == "2"  # the pool the second run moved in first, untouched
    leftovers = [p.name for p in (tmp_path / "cache").iterdir() if p.name.endswith(".tmp")]
    assert not leftovers


def edge_room(folder: Path) -> float:
    """Smallest distance (m) from a raceline point to the nearer edge of the centerline's widths, by projecting
    onto the centerline polyline (independent of the optimiser)."""
    files = track_files(folder)
    c = read_centerline_csv(files["centerline"])
    xy = load_waypoints(files["raceline"])[0][:, :2]
    a, b = c[:, :2], np.roll(c[:, :2], -1, axis=0)
    d = b - a
    t = np.clip(np.einsum("pkj,kj->pk", xy[:, None, :] - a[None], d) / np.einsum("kj,kj->k", d, d), 0.0, 1.0)
    foot = a[None] + t[..., None] * d[None]
    k = np.argmin(np.hypot(*(xy[:, None, :] - foot).transpose(2, 0, 1)), axis=1)
    rel = xy - foot[np.arange(len(xy)), k]
    left = np.sign(d[k, 0] * rel[:, 1] - d[k, 1] * rel[:, 0])  # + left of the centerline
    lateral = left * np.hypot(rel[:, 0], rel[:, 1])
    return float(np.min(np.where(lateral >= 0, c[k, 3] - lateral, c[k, 2] + lateral)))


def test_raceline_margin_keeps_the_line_off_the_edges(generated, tmp_path):
    """`raceline_margin` (pwl.raceline --margin) moves the line off the edges by that much more; the default is
    pwl.raceline's own (the same track as before, byte for byte)."""
    wide = GenerateParams(count=3, seed=5, length=(70.0, 90.0), raceline_margin=0.25)
    folder = generate_one(tmp_path, wide.seed, 0, wide)
    half_car = 0.155
    assert edge_room(folder) >= half_car + 0.25 - 0.02
    assert edge_room(generated[0]) < half_car + 0.25 - 0.05  # the default line uses more of the width
    same = generate_one(tmp_path / "default", SMALL.seed, 0, GenerateParams(**{**SMALL.model_dump(), "raceline_margin": None}))
    name = same.name
    assert (same / f"{name}_raceline.csv").read_bytes() == (generated[0] / f"{name}_raceline.csv").read_bytes()
