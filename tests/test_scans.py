"""`env.lidar_filter: fill_dropouts` (pwl/core/scans.py): against hand-worked scans, in the env against
the true scan, and in the policy's obs spec."""
from __future__ import annotations

import numpy as np
import pytest

from agents.policy import CheckpointError, check_obs_spec
from envs.config import EnvConfigError
from envs.path_env import PathPlanningEnv
from pwl.core.scans import fill_dropouts

M = 30.0  # range maximum: a beam without a return


@pytest.mark.parametrize("scan, expect", [
    ([2.0, M, 3.0], [2.0, 2.0, 3.0]),                  # a hole in a surface: the nearer neighbour
    ([M, 4.0, M], [4.0, 4.0, 4.0]),                    # the first and last beams have one neighbour
    ([2.0, M, M, 5.0], [2.0, 2.0, 5.0, 5.0]),          # two adjacent holes: each from its side
    ([2.0, M, M, M, 5.0], [2.0, 2.0, M, 5.0, 5.0]),    # the middle of three has no return beside it
    ([M, M, M], [M, M, M]),                            # free space stays free
    ([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]),                # no hole: unchanged
    ([2.0, 31.0, 3.0], [2.0, 2.0, 3.0]),               # beyond the maximum counts as no return
])
def test_fill_dropouts_by_hand(scan, expect):
    out = fill_dropouts(np.array(scan), M)
    assert out.tolist() == expect


def test_fill_dropouts_keeps_the_dtype_and_the_returns_and_copies():
    rng = np.random.default_rng(5)
    r = rng.uniform(0.5, 10.0, 200).astype(np.float32)
    holes = rng.random(200) < 0.1
    r[holes] = M
    out = fill_dropouts(r, M)
    assert out.dtype == np.float32 and out is not r
    np.testing.assert_array_equal(out[~holes], r[~holes])  # a beam with a return is never changed
    # every hole beside a return now reads its nearer neighbour's range (the originals, not filled ones)
    for i in np.flatnonzero(holes):
        nb = [r[j] for j in (i - 1, i + 1) if 0 <= j < 200 and r[j] < M]
        assert out[i] == (min(nb) if nb else M)
    assert fill_dropouts([1, 2], M).dtype.kind == "f"


def env(**kw):
    return PathPlanningEnv({"env": {"observation": ["lidar"], **kw}, "obstacles": {"layout": "random", "count": 3}})


def test_the_env_fills_the_policy_scan_and_keeps_the_sensed_one():
    e = env(lidar_noise={"dropout": 0.05}, lidar_filter="fill_dropouts")
    filled = 0
    for seed in range(20):
        obs, _ = e.reset(seed=seed)
        for _ in range(3):
            raw = np.asarray(e.unwrapped.scan(), dtype=float)
            m = e.unwrapped.model
            truth = np.asarray(e.unwrapped.world.lidar.scan(m.x, m.y, m.theta), dtype=float)
            assert (truth < M).all()  # skir is closed: every true beam returns
            np.testing.assert_array_equal(obs, fill_dropouts(raw, M).astype(np.float32))
            holes = raw >= M
            filled += holes.sum()
            # a filled beam reads a true neighbour's range: off the truth by at most its jump to that neighbour
            for i in np.flatnonzero(holes):
                nb = [j for j in (i - 1, i + 1) if 0 <= j < len(raw) and not holes[j]]
                if nb:
                    assert min(raw[j] for j in nb) in [truth[j] for j in nb]
            obs, *_ = e.step(np.zeros(e.action_space.shape, np.float32))
    assert filled > 50  # the test saw holes


def test_the_filter_is_off_by_default_and_in_the_spec_when_on():
    plain, on = env(), env(lidar_filter="fill_dropouts")
    assert "lidar_filter" not in plain.obs_spec and on.obs_spec["lidar_filter"] == "fill_dropouts"
    obs, _ = plain.reset(seed=1)
    np.testing.assert_array_equal(obs, np.asarray(plain.unwrapped.scan(), dtype=np.float32))
    with pytest.raises(CheckpointError, match="lidar_filter"):  # the policy needs the scans it learned on
        check_obs_spec(plain.obs_spec, on.obs_spec)
    with pytest.raises(EnvConfigError, match="lidar_filter"):
        env(lidar_filter="median")
