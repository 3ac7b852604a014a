"""`python -m pwl.export`: the ONNX graph against the simulator's numpy actor (parity to 1e-5 on 10,000
recorded observations, and bit for bit through pwl.ros.policy's numpy runtime), against an independent
float64 evaluation of the checkpoint's weights, its metadata, the bench key and the bad inputs."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from agents.networks import Actor, Critic  # noqa: E402
from agents.policy import PolicyAgent, save_policy  # noqa: E402
from envs.path_env import PathPlanningEnv  # noqa: E402
from pwl.app.deploy.export import OPSET, build_model, main  # noqa: E402
from pwl.ros.policy import FORMAT, OnnxPolicy, PolicyFileError, observation_layout  # noqa: E402

pytestmark = pytest.mark.usefixtures("fresh_log_handler")

ENV = {"env": {"observation": ["lidar", "horizon_path", "pose", "prev_offsets"], "max_offset": 0.3},
       "obstacles": {"layout": "random", "count": 3}}


def make_policy(path: Path, env: PathPlanningEnv, seed: int = 0) -> Actor:
    """A random-init actor with a non-trivial ObsNorm (so a graph without it would fail), BC-style output
    scale (offsets of ~1 m: many clipped at max_offset 0.3, so the clip is exercised on both sides)."""
    torch.manual_seed(seed)
    spec = env.obs_spec
    actor = Actor(spec["obs_dim"], spec["horizon"], out_std=1.0)
    rng = np.random.default_rng(seed)
    actor.norm.set(rng.normal(0.0, 2.0, spec["obs_dim"]), rng.uniform(0.5, 4.0, spec["obs_dim"]))
    save_policy(path, actor, spec, "bc")
    return actor


def rollout(env: PathPlanningEnv, agent: PolicyAgent, steps: int, seed: int = 5):
    """`steps` observations of the policy driving the env, and the actions the env applied to them
    (PolicyAgent.act, then the env's own clip: `env.last_offsets`)."""
    observations, applied = [], []
    obs, _ = env.reset(seed=seed)
    while len(observations) < steps:
        action = agent.act(obs)
        observations.append(obs)
        obs, _, terminated, truncated, _ = env.step(action)
        applied.append(env.last_offsets.copy())
        if terminated or truncated:
            obs, _ = env.reset()
    return np.array(observations), np.array(applied)


def float64_forward(actor: Actor, obs: np.ndarray, max_offset: float) -> np.ndarray:
    """The checkpoint's actor in float64 with numpy (an independent evaluation: no NumpyMLP, no onnx)."""
    sd = {k: v.double().numpy() for k, v in actor.state_dict().items()}
    x = (obs.astype(np.float64) - sd["norm.mean"]) / sd["norm.std"]
    linears = sorted({int(k.split(".")[1]) for k in sd if k.startswith("net.") and k.endswith(".weight")})
    for j, i in enumerate(linears):
        x = x @ sd[f"net.{i}.weight"].T + sd[f"net.{i}.bias"]
        if j < len(linears) - 1:
            x = np.tanh(x)
    return np.clip(x, -max_offset, max_offset)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("export")
    env = PathPlanningEnv(ENV)
    actor = make_policy(tmp / "policy.pt", env)
    assert main([str(tmp / "policy.pt"), "-o", str(tmp / "policy.onnx")]) == 0
    agent = PolicyAgent(env.obs_spec, env.action_space.shape[0], checkpoint=tmp / "policy.pt")
    observations, applied = rollout(env, agent, 10_000)
    return {"tmp": tmp, "env": env, "actor": actor, "obs": observations, "applied": applied}


def test_onnxruntime_matches_the_env_numpy_actor_on_10000_observations(exported):
    obs, applied = exported["obs"], exported["applied"]
    policy = OnnxPolicy(exported["tmp"] / "policy.onnx")
    batch = policy.batch(obs)
    assert batch.shape == applied.shape == (10_000, 10) and batch.dtype == np.float32
    assert np.abs(batch - applied).max() <= 1e-5
    rows = np.array([policy(o) for o in obs[:2000]])  # one row at a time, as a node calls it
    assert np.abs(rows - applied[:2000]).max() <= 1e-5
    clipped = np.isclose(np.abs(applied), 0.3)
    assert 0.05 < clipped.mean() < 0.95, clipped.mean()  # both the clip and the free range exercised
    assert (applied > 0.29).any() and (applied < -0.29).any()
    # and the graph is the checkpoint's function: an independent float64 evaluation of its weights
    ref = float64_forward(exported["actor"], obs, 0.3)
    assert np.abs(batch - ref).max() <= 1e-5


def test_numpy_runtime_is_the_simulator_bit_for_bit(exported):
    policy = OnnxPolicy(exported["tmp"] / "policy.onnx", runtime="numpy")
    out = np.array([policy(o) for o in exported["obs"]])
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out, exported["applied"])


def test_metadata_and_opset(exported):
    model = onnx.load(str(exported["tmp"] / "policy.onnx"))
    assert [(o.domain, o.version) for o in model.opset_import] == [("", OPSET)]
    meta = {p.key: p.value for p in model.metadata_props}
    spec = exported["env"].obs_spec
    assert meta["pwl.format"] == FORMAT and meta["pwl.algo"] == "bc"
    assert json.loads(meta["pwl.obs_spec"]) == json.loads(json.dumps(spec))
    assert float(meta["pwl.max_offset"]) == spec["max_offset"]
    layout = json.loads(meta["pwl.observation_layout"])
    assert [c["name"] for c in layout] == spec["observation"]
    assert [c["size"] for c in layout] == [108, 20, 2, 10]
    assert [c["start"] for c in layout] == [0, 108, 128, 130]
    import hashlib

    assert meta["pwl.policy_sha256"] == hashlib.sha256((exported["tmp"] / "policy.pt").read_bytes()).hexdigest()
    ops = [n.op_type for n in model.graph.node]
    assert ops[:2] == ["Sub", "Div"] and ops[-1] == "Clip" and ops.count("Gemm") == 5 and ops.count("Tanh") == 4
    # the batch dimension is free
    policy = OnnxPolicy(exported["tmp"] / "policy.onnx")
    assert policy.batch(exported["obs"][:3]).shape == (3, 10)
    assert policy.obs_spec == json.loads(json.dumps(spec)) and policy.layout == layout


def test_layout_of_every_component_adds_up():
    env = PathPlanningEnv({"env": {"observation": ["prev_offsets", "lidar", "pose"], "lidar_beams": 20,
                                   "horizon": 7}})
    layout = observation_layout(env.obs_spec)
    assert [(c["start"], c["size"]) for c in layout] == [(0, 7), (7, 20), (27, 2)]
    assert layout[-1]["start"] + layout[-1]["size"] == env.observation_space.shape[0]


def test_ego_speed_is_in_the_layout_and_a_speed_action_is_refused():
    env = PathPlanningEnv({"env": {"observation": ["lidar", "horizon_path", "ego_speed"], "lidar_beams": 20,
                                   "action": "offsets_speed"}})
    layout = observation_layout(env.obs_spec)
    assert layout[-1] == {"name": "ego_speed", "start": 40, "size": 1}
    actor = Actor(env.obs_spec["obs_dim"], env.action_space.shape[0])
    with pytest.raises(PolicyFileError, match="offsets-only policies"):
        build_model(actor, {"obs_spec": env.obs_spec})


def test_bench_reports_the_onnxruntime_row_latency():
    from pwl.app.deploy.export import bench_onnx

    res = bench_onnx(rows=120, rounds=1)
    assert set(res) == {"onnx_policy_1row_us", "onnx_policy_1row_cpu_us", "onnx_policy_1row_best_us",
                        "onnx_numpy_policy_1row_us", "onnx_numpy_policy_1row_cpu_us"}
    assert 0 < res["onnx_policy_1row_best_us"] <= res["onnx_policy_1row_us"]
    assert all(v > 0 for v in res.values())


# ------------------------------------------------------------------------------------------ bad inputs

def _refused(capsys, args: list[str], tmp: Path, expect: str) -> None:
    before = sorted(p.name for p in tmp.iterdir())
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert expect in err, err
    assert sorted(p.name for p in tmp.iterdir()) == before


def test_bad_inputs_are_one_line_and_write_nothing(tmp_path, capsys):
    env = PathPlanningEnv()
    make_policy(tmp_path / "policy.pt", env)
    out = str(tmp_path / "out.onnx")
    (tmp_path / "notes.txt").write_text("not a policy\n")
    _refused(capsys, [str(tmp_path / "notes.txt"), "-o", out], tmp_path, "not a readable torch checkpoint")
    _refused(capsys, [str(tmp_path), "-o", out], tmp_path, "is a folder")
    _refused(capsys, [str(tmp_path / "missing.pt"), "-o", out], tmp_path, "no such file")
    _refused(capsys, [str(tmp_path / "policy.pt"), "-o", str(tmp_path / "policy.pt")], tmp_path, "is an input file")
    (tmp_path / "link.onnx").symlink_to(tmp_path / "policy.pt")
    _refused(capsys, [str(tmp_path / "policy.pt"), "-o", str(tmp_path / "link.onnx")], tmp_path, "is an input file")
    _refused(capsys, [str(tmp_path / "policy.pt"), "-o", str(tmp_path)], tmp_path, "is a folder")
    _refused(capsys, [str(tmp_path / "policy.pt"), "-o", str(tmp_path / "no" / "x.onnx")], tmp_path, "not an existing")
    # a PPO training checkpoint, as stage ppo writes it
    from agents.ppo import ActorCritic, save_checkpoint
    from agents.ppo_update import ActorCriticAdam

    spec = env.obs_spec
    ac = ActorCritic(Actor(spec["obs_dim"], spec["horizon"]), Critic(spec["obs_dim"]))
    save_checkpoint(tmp_path / "ppo_checkpoint.pt", ac, ActorCriticAdam(ac, 3e-4), {"update": 1})
    _refused(capsys, [str(tmp_path / "ppo_checkpoint.pt"), "-o", out], tmp_path, "a PPO training checkpoint")
    assert (tmp_path / "link.onnx").is_symlink()


def test_policy_file_errors(tmp_path):
    (tmp_path / "x.onnx").write_bytes(b"\x00garbage")
    for runtime in ("onnxruntime", "numpy"):
        with pytest.raises(PolicyFileError, match="not a readable ONNX model"):
            OnnxPolicy(tmp_path / "x.onnx", runtime=runtime)
        with pytest.raises(PolicyFileError, match="is a folder"):
            OnnxPolicy(tmp_path, runtime=runtime)
    # an ONNX model of someone else's
    from onnx import TensorProto, helper

    g = helper.make_graph([helper.make_node("Identity", ["obs"], ["offsets"])], "g",
                          [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, 3])],
                          [helper.make_tensor_value_info("offsets", TensorProto.FLOAT, [1, 3])])
    (tmp_path / "other.onnx").write_bytes(helper.make_model(g, ir_version=8, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString())
    with pytest.raises(PolicyFileError, match="not a pwl policy export"):
        OnnxPolicy(tmp_path / "other.onnx")


def test_build_model_needs_the_spec():
    actor = Actor(5, 3)
    with pytest.raises(PolicyFileError, match="no obs spec"):
        build_model(actor, {"obs_spec": {}})
    spec = {"observation": ["pose", "prev_offsets"], "obs_dim": 5, "horizon": 3, "lidar_beams": 1, "max_offset": 0.5}
    meta = {p.key: p.value for p in build_model(actor, {"obs_spec": spec}).metadata_props}
    assert meta["pwl.max_offset"] == "0.5"
    with pytest.raises(PolicyFileError, match="add up to 5 values, the spec says 6"):
        build_model(Actor(6, 3), {"obs_spec": {**spec, "obs_dim": 6}})
