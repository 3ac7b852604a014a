"""Bad track inputs of `pwl.raceline`, `pwl.tracks` and `pwl.run`: each is exit 2, one line on stderr,
no traceback, nothing written (the folder's listing is the same before and after).

Plot paths, failures half-way through generating tracks (temporary folders), unclassifiable psi
columns (a log line, not Python's warning), damaged map images (OpenCV's own log), `tracks check`'s
errors on stderr, absurd sizes, and degenerate reference lines (fragments, tiny loops, lines that
double back or cross themselves)."""
from __future__ import annotations

import logging
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from pwl.app import tracks
from pwl.core.track import load_waypoints, read_raceline_csv
from pwl.raceline.cli import main as raceline
from tests.helpers import write_circle_track

ROOT = Path(__file__).resolve().parent.parent
SKIR = ROOT / "assets" / "tracks" / "skir"
HELDOUT = ROOT / "assets" / "tracks" / "heldout"


pytestmark = pytest.mark.usefixtures("fresh_log_handler")


def listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def refused(capfd, folder: Path, command, argv: list[str], expect: str = "") -> str:
    """`command(argv)` is exit 2 with one line on stderr (fd level: OpenCV writes there too), no
    traceback, and writes nothing under `folder`."""
    before = listing(folder)
    code = command([str(a) for a in argv])
    err = capfd.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err and "Warning" not in err and len(err.strip().splitlines()) == 1, err
    assert expect in err, err
    assert listing(folder) == before
    return err


def circle_centerline(path: Path, radius: float = 4.0, n: int = 120, half_width: float = 1.0) -> Path:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rows = np.column_stack([radius * np.cos(t), radius * np.sin(t), np.full(n, half_width), np.full(n, half_width)])
    np.savetxt(path, rows, delimiter=",", fmt="%.6f", header="x_m,y_m,w_tr_right_m,w_tr_left_m")
    return path


def raceline_rows(path: Path, xy: np.ndarray) -> Path:
    """A raceline CSV through the points xy (psi from +x along the segments)."""
    d = np.roll(xy, -1, axis=0) - xy
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*d.T))[:-1]])
    n = len(xy)
    rows = np.column_stack([s, xy, np.arctan2(d[:, 1], d[:, 0]), np.zeros(n), np.full(n, 2.0), np.zeros(n)])
    np.savetxt(path, rows, delimiter="; ", fmt="%.7f", header="s_m; x_m; y_m; psi_rad; kappa_radpm; vx_mps; ax_mps2")
    return path


def track_folder(folder: Path, xy: np.ndarray | None = None) -> Path:
    """A ring track folder (map + raceline); `xy` replaces the raceline's points."""
    folder.mkdir()
    yaml_path, csv = write_circle_track(folder)
    yaml_path.rename(folder / "ring_map.yaml")
    if xy is not None:
        raceline_rows(csv, xy)
    return folder


# ------------------------------------------------------------------------------------------ 1. plots

@pytest.mark.parametrize("plot, expect", [("nodir/a.png", "not an existing folder"), ("a.xyz", "give an image file name"),
                                          ("adir", "is a folder"), ("adir.png", "is a folder")])
def test_raceline_bad_plot_path_is_refused_before_the_raceline_is_written(tmp_path, capfd, plot, expect):
    (tmp_path / "adir").mkdir()
    (tmp_path / "adir.png").mkdir()
    cl = circle_centerline(tmp_path / "c.csv")
    refused(capfd, tmp_path, raceline, [cl, "-o", tmp_path / "r.csv", "--plot", tmp_path / plot], expect)


@pytest.mark.parametrize("plot, expect", [("nodir/a.png", "not an existing folder"),
                                          ("a.xyz", "give an image file name")])
def test_generate_bad_plot_path_is_refused_before_any_track(tmp_path, capfd, plot, expect):
    refused(capfd, tmp_path, tracks.main, ["generate", tmp_path / "tg", "--count", "1", "--plot", tmp_path / plot],
            expect)


# ------------------------------------------------------------------------------------------ 2. temp folders

def failing_generate_one(out, seed, index, p, tries=20):
    """Writes a track folder, then fails (as a draw that never passes the checks does)."""
    folder = Path(out) / f"gen{seed}_{index:03d}"
    folder.mkdir(parents=True)
    (folder / "gen_centerline.csv").write_text("1,2,3,4\n")
    raise tracks.TrackError(f"track {folder.name}: no valid draw in {tries} tries")


def test_generate_failure_leaves_no_track_folder_nor_the_folders_it_made(tmp_path, capfd, monkeypatch):
    monkeypatch.setattr(tracks, "generate_one", failing_generate_one)
    refused(capfd, tmp_path, tracks.main, ["generate", tmp_path / "a" / "b" / "tg", "--count", "1"], "no valid draw")
    (tmp_path / "tg").mkdir()  # an existing output folder stays, empty
    refused(capfd, tmp_path, tracks.main, ["generate", tmp_path / "tg", "--count", "1"], "no valid draw")


def test_generated_pool_failure_leaves_no_cache_temp_folder(tmp_path, monkeypatch):
    monkeypatch.setattr(tracks, "generate_one", failing_generate_one)
    with pytest.raises(tracks.TrackError):
        tracks.generated_pool({"count": 1, "seed": 0}, tmp_path / "results" / ".cache" / "tracks")
    assert listing(tmp_path) == []


def test_generate_moves_tracks_and_plot_into_place(tmp_path, monkeypatch):
    """On success the folders and the plot (here inside OUT, which the command makes) are where asked,
    with no temporary folder left."""
    def fake_generate_one(out, seed, index, p, tries=20):
        folder = Path(out) / f"gen{seed}_{index:03d}"
        folder.mkdir(parents=True)
        return folder

    monkeypatch.setattr(tracks, "generate_one", fake_generate_one)
    monkeypatch.setattr(tracks, "plot_tracks", lambda folders, path: Path(path).write_bytes(b"png"))
    assert tracks.main(["generate", str(tmp_path / "tg"), "--count", "2", "--plot", str(tmp_path / "tg" / "p.png")]) == 0
    assert listing(tmp_path) == ["tg", "tg/gen0_000", "tg/gen0_001", "tg/p.png"]


# ------------------------------------------------------------------------------------------ 3. psi warning

def test_unclassifiable_psi_is_a_log_line_not_a_python_warning(tmp_path, capfd):
    raw = read_raceline_csv(SKIR / "skir_raceline.csv")
    raw[:, 3] = np.random.default_rng(0).uniform(-np.pi, np.pi, len(raw))
    np.savetxt(tmp_path / "junk.csv", raw, delimiter="; ", fmt="%.7f")
    seen = []
    handler = logging.Handler()
    handler.emit = seen.append
    logging.getLogger("pwl").addHandler(handler)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any Python warning fails the test
        _, meta = load_waypoints(tmp_path / "junk.csv")
    assert meta["psi_convention"] == "unknown"
    assert len(seen) == 1 and "neither" in seen[0].getMessage() and seen[0].levelno == logging.WARNING
    # with an error after it (a ring line in the outer wall) the error is the only line on stderr
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    folder = track_folder(tmp_path / "t", np.column_stack([6 + 4.9 * np.cos(t), 6 + 4.9 * np.sin(t)]))
    rows = read_raceline_csv(folder / "ring_raceline.csv")
    rows[:, 3] = np.random.default_rng(0).uniform(-np.pi, np.pi, len(rows))
    np.savetxt(folder / "ring_raceline.csv", rows, delimiter="; ", fmt="%.7f")
    capfd.readouterr()
    refused(capfd, tmp_path, tracks.main, ["check", folder], "wall")


# ------------------------------------------------------------------------------------------ 4. damaged map

def test_truncated_map_image_is_one_line_without_opencv_log(tmp_path, capfd):
    folder = track_folder(tmp_path / "t")
    pgm = folder / "ring.pgm"
    pgm.write_bytes(pgm.read_bytes()[:200])
    refused(capfd, tmp_path, tracks.main, ["check", folder], "not an image")
    refused(capfd, tmp_path, raceline, ["--map", folder / "ring_map.yaml", "-o", tmp_path / "r.csv"], "not an image")


# ------------------------------------------------------------------------------------------ 5. check

def test_check_errors_go_to_stderr_results_to_stdout(tmp_path, capfd):
    good = track_folder(tmp_path / "good")
    capfd.readouterr()
    before = listing(tmp_path)
    assert tracks.main(["check", str(good), str(tmp_path / "nonexist")]) == 2
    out, err = capfd.readouterr()
    assert out.startswith(f"{good}: ok") and "nonexist" not in out
    assert len(err.strip().splitlines()) == 1 and "nonexist" in err and "Traceback" not in err
    assert listing(tmp_path) == before
    refused(capfd, tmp_path, tracks.main, ["check", tmp_path / "nonexist"], "not found")


@pytest.mark.parametrize("layouts, expect", [("a: [[1.0, .nan]]", "finite numbers"),
                                             ("a: [[316, 340]]", "is off skir's map")])
def test_tracks_check_reads_the_folders_obstacle_layouts(tmp_path, capfd, layouts, expect):
    folder = tmp_path / "skir"
    shutil.copytree(SKIR, folder)
    capfd.readouterr()
    assert tracks.main(["check", str(folder)]) == 0
    assert "3 obstacle layouts" in capfd.readouterr().out  # 2obs, 3obs, 4obs
    (folder / "obstacles.yaml").write_text(f"layouts:\n  {layouts}\n")
    refused(capfd, tmp_path, tracks.main, ["check", folder], expect)


# ------------------------------------------------------------------------------------------ 6. sizes

@pytest.mark.parametrize("args, expect", [(["--spacing", "1e-6"], ">= 0.01"), (["--spacing", "10"], "quarter"),
                                          (["--spacing", "nan"], "spacing"), (["--v-max", "inf"], "v_max")])
def test_raceline_absurd_spacing_is_refused_up_front(tmp_path, capfd, args, expect):
    cl = circle_centerline(tmp_path / "c.csv")
    refused(capfd, tmp_path, raceline, [cl, "-o", tmp_path / "r.csv", *args], expect)


def test_raceline_too_many_nodes_is_refused(tmp_path, capfd):
    cl = circle_centerline(tmp_path / "c.csv", radius=2000.0, n=20000)  # a 12.6 km lap: 63,000 nodes
    refused(capfd, tmp_path, raceline, [cl, "-o", tmp_path / "r.csv"], "at most 50,000")


@pytest.mark.parametrize("args, expect", [(["--length", "1e6,1e6"], "length"), (["--length", "5,10"], "length"),
                                          (["--width", "2,1e6"], "width"), (["--corners", "5,1000"], "corners")])
def test_generate_absurd_ranges_are_refused_up_front(tmp_path, capfd, args, expect):
    refused(capfd, tmp_path, tracks.main, ["generate", tmp_path / "tg", "--count", "1", *args], expect)


# ------------------------------------------------------------------------------------------ 7. degenerate lines

def degenerate_lines() -> dict[str, tuple[np.ndarray, str]]:
    skir = read_raceline_csv(SKIR / "skir_raceline.csv")[:, 1:3]
    t = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    x = np.arange(50) * 0.1
    return {"fragment": (skir[:5], "long"),  # the first 5 rows of skir: 1.6 m, open
            "half": (skir[:80], "not a closed loop"),
            "tiny": (np.column_stack([0.01 * np.cos(t), 0.01 * np.sin(t)]), "long"),
            "open line": (np.column_stack([x, 0 * x]), "not a closed loop"),
            "back and forth": (np.column_stack([np.concatenate([x, x[::-1][1:-1]]), np.zeros(98)]), "doubles back")}


@pytest.mark.parametrize("name", list(degenerate_lines()))
def test_degenerate_racelines_are_refused_by_check(tmp_path, capfd, name):
    xy, expect = degenerate_lines()[name]
    folder = track_folder(tmp_path / "t", xy + 6.0)
    capfd.readouterr()
    refused(capfd, tmp_path, tracks.main, ["check", folder], expect)


def test_degenerate_raceline_is_refused_by_run(tmp_path, capfd):
    from pwl.app.run import main as run

    xy, _ = degenerate_lines()["fragment"]
    folder = track_folder(tmp_path / "t", xy + 6.0)
    exp = tmp_path / "e.yaml"
    exp.write_text(yaml.safe_dump({"name": "bad", "output": str(tmp_path / "out"), "stages": ["eval"],
                                   "track": {"map": str(folder / "ring_map.yaml"),
                                             "raceline": str(folder / "ring_raceline.csv")},
                                   "eval": {"episodes": 1, "video": False, "progress_bar": False}}))
    capfd.readouterr()
    refused(capfd, tmp_path, run, [exp], "at least 5 m")


def test_real_racelines_and_a_repeated_row_still_load(tmp_path):
    for path in [*SKIR.glob("*_*line.csv"), *HELDOUT.glob("*_*line.csv")]:
        load_waypoints(path)
    raw = read_raceline_csv(SKIR / "skir_raceline.csv")
    np.savetxt(tmp_path / "dup.csv", np.insert(raw, 10, raw[10], axis=0), delimiter="; ", fmt="%.7f")
    wp, _ = load_waypoints(tmp_path / "dup.csv")  # an exact repeat is dropped, as pwl.raceline does
    assert len(wp) == len(load_waypoints(SKIR / "skir_raceline.csv")[0])


@pytest.mark.parametrize("name, expect", [("eight", "crosses itself"), ("back and forth", "doubles back"),
                                          ("fragment", "long")])
def test_raceline_refuses_centerlines_that_are_no_simple_loop(tmp_path, capfd, name, expect):
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    x = np.arange(60) * 0.2
    xy = {"eight": np.column_stack([8 * np.sin(t), 4 * np.sin(2 * t)]),
          "back and forth": np.column_stack([np.concatenate([x, x[::-1][1:-1]]), np.zeros(118)]),
          "fragment": np.column_stack([x[:6], 0 * x[:6]])}[name]
    np.savetxt(tmp_path / "c.csv", np.column_stack([xy, np.ones((len(xy), 2))]), delimiter=",", fmt="%.6f")
    refused(capfd, tmp_path, raceline, [tmp_path / "c.csv", "-o", tmp_path / "r.csv"], expect)


def test_raceline_drops_a_repeated_centerline_row(tmp_path, capfd):
    cl = np.loadtxt(circle_centerline(tmp_path / "c.csv"), delimiter=",")
    np.savetxt(tmp_path / "d.csv", np.insert(cl, 7, cl[7], axis=0), delimiter=",", fmt="%.6f")
    assert raceline([str(tmp_path / "d.csv"), "-o", str(tmp_path / "r.csv")]) == 0
    assert capfd.readouterr().err == "" and (tmp_path / "r.csv").is_file()
