"""`python -m pwl.export` of a candidates head (agents/candidates.py): the graph's ArgMax and candidate tables
against the simulator's classifier agent on 10,000 recorded observations (parity to 1e-5 through onnxruntime,
bit for bit through pwl.ros.policy's numpy runtime), and what it refuses."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from agents.candidates import CandidateActor  # noqa: E402
from agents.policy import BCAgent, save_policy  # noqa: E402
from envs.path_env import PathPlanningEnv  # noqa: E402
from pwl.app.deploy.export import main  # noqa: E402
from pwl.ros.policy import OnnxPolicy  # noqa: E402
from test_export import rollout  # noqa: E402

pytestmark = pytest.mark.usefixtures("fresh_log_handler")

ENV = {"env": {"predict_time": 2.0, "observation": ["lidar", "horizon_path"], "max_offset": 0.6},
       "obstacles": {"layout": "random", "count": 3}}


def make_classifier(path, spec, seed=0) -> CandidateActor:
    """A random-init classifier with a non-trivial ObsNorm and spread logits (its argmax changes from one
    observation to the next, so many candidates are exercised)."""
    torch.manual_seed(seed)
    actor = CandidateActor(spec["obs_dim"], spec, out_std=1.0)
    rng = np.random.default_rng(seed)
    actor.norm.set(rng.normal(0.0, 1.0, spec["obs_dim"]), rng.uniform(0.5, 3.0, spec["obs_dim"]))
    save_policy(path, actor, spec, "bc")
    return actor


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("export_cls")
    env = PathPlanningEnv(ENV)
    make_classifier(tmp / "cls.pt", env.obs_spec)
    assert main([str(tmp / "cls.pt"), "-o", str(tmp / "cls.onnx")]) == 0
    agent = BCAgent(env.obs_spec, env.action_space.shape[0], checkpoint=tmp / "cls.pt")
    observations, applied = rollout(env, agent, 10_000)
    return {"tmp": tmp, "env": env, "agent": agent, "obs": observations, "applied": applied}


def test_onnxruntime_drives_the_simulators_candidate_on_10000_observations(exported):
    obs, applied = exported["obs"], exported["applied"]
    policy = OnnxPolicy(exported["tmp"] / "cls.onnx")
    batch = policy.batch(obs)
    assert batch.shape == applied.shape == (10_000, 10)
    assert np.abs(batch - applied).max() <= 1e-5
    rows = np.array([policy(o) for o in obs[:2000]])
    assert np.abs(rows - applied[:2000]).max() <= 1e-5
    # many candidates, bends to both sides, and clipped ones: the test exercises the tables and the clip
    agent = exported["agent"]
    chosen = {int(np.argmax(agent.forward(o))) for o in obs[:2000]}
    assert len(chosen) > 20, len(chosen)
    assert (applied > 0.3).any() and (applied < -0.3).any() and np.isclose(np.abs(applied), 0.6).any()


def test_numpy_runtime_is_the_simulator_bit_for_bit(exported):
    policy = OnnxPolicy(exported["tmp"] / "cls.onnx", runtime="numpy")
    out = np.array([policy(o) for o in exported["obs"]])
    np.testing.assert_array_equal(out, exported["applied"])


def test_the_metadata_names_the_head(exported):
    policy = OnnxPolicy(exported["tmp"] / "cls.onnx")
    assert policy.head == {"kind": "candidates", "lattice": {}}
    assert json.loads(policy.metadata["pwl.obs_spec"])["speed"] == 2.0


def test_stations_that_vary_are_refused_in_one_line(tmp_path, capsys):
    env = PathPlanningEnv({**ENV, "env": {**ENV["env"], "speed": None, "predict_time": 1.0}})
    make_classifier(tmp_path / "cls.pt", env.obs_spec)
    assert main([str(tmp_path / "cls.pt"), "-o", str(tmp_path / "cls.onnx")]) == 2
    err = capsys.readouterr().err
    assert "env.speed null" in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "cls.onnx").exists()
