"""`pwl.raceline --mu` (and the --ax-max / --ay-max spellings): the speed profile's friction ellipse from a
friction coefficient, checked on the written line's own curvature and speeds."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from envs.single_track import SingleTrackParams
from pwl.raceline import cli
from pwl.core.track import read_raceline_csv

CENTERLINE = Path(__file__).resolve().parent.parent / "assets" / "tracks" / "skir" / "skir_centerline.csv"


def profile(tmp: Path, *flags: str) -> tuple[np.ndarray, np.ndarray]:
    out = tmp / f"line{len(list(tmp.iterdir()))}.csv"
    assert cli.main([str(CENTERLINE), "-o", str(out), *flags]) == 0
    w = read_raceline_csv(out)
    return w[:, 5], w[:, 4]  # vx_mps, kappa_radpm


def test_mu_sets_the_lateral_limit_and_explicit_limits_win(tmp_path):
    v, k = profile(tmp_path, "--mu", "0.4")
    lat = v ** 2 * np.abs(k)
    assert lat.max() <= 0.4 * 9.81 * (1 + 1e-6) and lat.max() >= 0.9 * 0.4 * 9.81  # the corners sit on it
    v_default, k_default = profile(tmp_path)
    assert (v_default ** 2 * np.abs(k_default)).max() <= 6.0 * (1 + 1e-6)  # the default a_lat_max
    v3, k3 = profile(tmp_path, "--mu", "0.4", "--ay-max", "2.0")
    assert (v3 ** 2 * np.abs(k3)).max() <= 2.0 * (1 + 1e-6)
    assert v3.mean() < v.mean() < v_default.mean()


@pytest.mark.parametrize("value", ["0", "-1", "12"])
def test_a_bad_mu_is_one_line(tmp_path, capsys, value):
    assert cli.main([str(CENTERLINE), "-o", str(tmp_path / "x.csv"), "--mu", value]) == 2
    err = capsys.readouterr().err
    assert "--mu" in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "x.csv").exists()


def test_the_help_names_the_single_track_models_mu():
    assert cli.SINGLE_TRACK_MU == SingleTrackParams().mu
