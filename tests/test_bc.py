"""Behavioral Cloning: labels, dataset and checkpoint round trips, and a small run that learns."""
import numpy as np
import pytest
import torch

from agents.bc import BCParams, CollectParams, closed_loop_eval, collect, expert_path_labels, load_dataset, \
    save_dataset, train_bc
from agents.networks import Actor, NumpyMLP
from agents.policy import CheckpointError, load_policy, save_policy
from envs.path_env import PathPlanningEnv
from pwl.app.pipeline.config import validate


def straight_horizon(x0, n=10, length=2.0):
    xs = x0 + np.linspace(0, length, n)
    return np.column_stack([xs, np.zeros(n), np.full(n, 2.0), np.zeros(n)])


def test_expert_path_labels_closed_form():
    # the car drives 0.2 m per step along y = 0.1 (left of the horizon line y = 0)
    steps, sub = 30, 10
    traj = [[(0.0, 0.1)]]
    for k in range(steps):
        traj.append([(0.2 * k + 0.02 * (j + 1), 0.1) for j in range(sub)])
    horizons = [straight_horizon(0.2 * k, length=1.8) for k in range(steps)]
    labels, valid = expert_path_labels(horizons, traj, future=10)
    assert valid[: steps - 10].all() and not valid[steps - 9:].any()
    np.testing.assert_allclose(labels[valid], 0.1, atol=1e-9)


def exp_cfg(**env):
    return validate({"name": "t", "env": env, "stages": ["collect", "bc", "eval"], "agent": {"name": "bc"}})


def test_dataset_round_trip_and_mismatch(tmp_path):
    exp = exp_cfg()
    env = PathPlanningEnv(exp.env_config())
    data = collect(exp, env, CollectParams(steps=300, progress_bar=False), seed=0)
    assert data["obs"].shape == (300, 130) and data["expert_path"].shape == (300, 10)
    # labels are small (the expert tracks well) but not all zero (it is not perfect)
    good = data["expert_path"][data["expert_path_valid"]]
    assert 0 < np.abs(good).mean() < 0.1
    from agents.bc import dataset_meta
    meta = dataset_meta(exp, env)
    save_dataset(tmp_path / "d.npz", data, meta)
    back, meta2 = load_dataset(tmp_path / "d.npz", expect=meta)
    for k in data:
        np.testing.assert_array_equal(back[k], data[k])
    with pytest.raises(CheckpointError, match="predict_time"):
        load_dataset(tmp_path / "d.npz", expect={**meta, "predict_time": 2.0})


def test_checkpoint_round_trip_and_obs_spec_mismatch(tmp_path):
    env = PathPlanningEnv()
    actor = Actor(130, 10, out_std=1.0)
    actor.norm.set(np.arange(130.0), np.full(130, 2.0))
    save_policy(tmp_path / "p.pt", actor, env.obs_spec, "bc")
    loaded, blob = load_policy(tmp_path / "p.pt", env.obs_spec)
    x = torch.randn(7, 130)
    assert torch.equal(actor(x), loaded(x))
    other = PathPlanningEnv({"env": {"predict_time": 2.0}})
    with pytest.raises(CheckpointError, match="predict_time"):
        load_policy(tmp_path / "p.pt", other.obs_spec)
    with pytest.raises(CheckpointError, match="not found"):
        load_policy(tmp_path / "missing.pt")


@pytest.mark.parametrize("layers, hidden", [(4, 256), (2, 32)])
def test_numpy_forward_equals_the_torch_actor(layers, hidden):
    """The per-step numpy forward pass (what PolicyAgent.act runs) is the torch actor's function:
    equal to float32 rounding on random observations, with a non-trivial ObsNorm and output layer."""
    torch.manual_seed(0)
    actor = Actor(130, 10, hidden=hidden, layers=layers, out_std=1.0)
    actor.norm.set(np.linspace(-1, 3, 130), np.linspace(0.2, 2.0, 130))
    fast = NumpyMLP(actor)
    obs = np.random.default_rng(0).normal(1.0, 2.0, (50, 130)).astype(np.float32)
    with torch.no_grad():
        want = actor(torch.as_tensor(obs)).numpy()
    got = np.stack([fast(o) for o in obs])
    assert got.dtype == np.float32 and np.abs(got - want).max() < 1e-5 * max(1.0, np.abs(want).max())


def test_small_bc_run_beats_untrained_policy():
    exp = exp_cfg()
    env = PathPlanningEnv(exp.env_config())
    data = collect(exp, env, CollectParams(steps=3000, progress_bar=False), seed=1)
    labels = np.zeros((len(data["obs"]), 10), np.float32)
    torch.manual_seed(0)
    actor = Actor(130, 10, out_std=1.0)
    untrained = Actor(130, 10, out_std=1.0)
    untrained.load_state_dict(actor.state_dict())
    obs = torch.as_tensor(data["obs"])
    untrained.norm.set(obs.mean(0).numpy(), obs.std(0).numpy())
    before = closed_loop_eval(env, untrained, 5, seed=123)
    params = BCParams(samples=40_000, eval_every=40_000, eval_episodes=0, progress_bar=False)
    rows = train_bc(actor, data["obs"], labels, params, torch.Generator().manual_seed(0))
    after = closed_loop_eval(env, actor, 5, seed=123)
    assert rows[-1]["val_loss"] < 0.05
    assert before["eval_lap_rate"] <= 0.2
    assert after["eval_lap_rate"] >= before["eval_lap_rate"] + 0.6


def test_mlp_tanh_is_torchs_tanh_with_its_gradient():
    """The networks' Tanh (2 sigmoid(2x) - 1) is within 3e-7 of torch.tanh from -30 to 30, saturates
    at exactly +-1, and its gradient is 1 - tanh^2."""
    from agents.networks import Tanh

    x = torch.linspace(-30.0, 30.0, 200_001, requires_grad=True)
    y = Tanh()(x)
    assert float((y - torch.tanh(x)).detach().abs().max()) < 3e-7
    assert y[0].item() == -1.0 and y[-1].item() == 1.0
    y.sum().backward()
    torch.testing.assert_close(x.grad, 1 - torch.tanh(x.detach()) ** 2, rtol=0, atol=1e-6)
    w = torch.randn(7, 5, requires_grad=True)  # in place after a Linear: the same values and gradients
    z = torch.randn(9, 7)
    grads = []
    for inplace in (False, True):
        w.grad = None
        out = Tanh(inplace=inplace)(z @ w)
        (out * torch.arange(5.0)).sum().backward()
        grads.append((out.detach(), w.grad.clone()))
    assert all(torch.equal(a, b) for a, b in zip(*grads))
    xb = torch.randn(512, 256, dtype=torch.bfloat16)  # bfloat16 (the autocast update): torch's own tanh
    assert torch.equal(Tanh(inplace=True)(xb.clone()), torch.tanh(xb))


# --------------------------------------------------------------------------- loss weights (train.bc.weight)


def test_replan_size_and_weights_by_hand():
    from agents.bc import WeightParams, plan_shift, replan_size, sample_weights

    labels = np.array([[0.0, 0.2, 0.4],   # episode A, step 0
                       [0.1, 0.3, 0.9],   # step 1: previous plan one step on (shift 0.5) = [0.1, 0.3, 0.4]
                       [0.0, 0.0, 0.0],   # episode B, step 0 (the row above is another episode)
                       [0.0, 0.0, 0.05]], np.float32)
    steps = np.array([0, 1, 0, 1])
    size = replan_size(labels, steps, 0.5)
    np.testing.assert_allclose(size, [0.0, 0.5, 0.0, 0.05], atol=1e-6)
    np.testing.assert_allclose(replan_size(labels, steps, 0.0), [0.0, 0.5, 0.0, 0.05], atol=1e-6)  # max |d| 0.5
    # one episode: row 2 against row 1 one step on, [0.2, 0.6, 0.9] (the last point held): 0.9
    np.testing.assert_allclose(replan_size(labels, np.array([0, 1, 2, 3]), 0.5)[2], 0.9, atol=1e-6)
    w = sample_weights(labels, WeightParams(kind="replan", threshold_m=0.3, gain=4.0), steps, 0.5)
    assert w.tolist() == [1.0, 5.0, 1.0, 1.0]
    w = sample_weights(labels, WeightParams(kind="bend", threshold_m=0.3, gain=2.0))
    assert w.tolist() == [3.0, 3.0, 1.0, 1.0]  # max |offset| 0.4, 0.9 > 0.3
    assert sample_weights(labels, WeightParams()) is None  # kind none: the plain mean
    # the horizon path moves (H - 1) / (planner_hz x predict_time) points per planning step
    assert plan_shift({"horizon": 10, "planner_hz": 10, "predict_time": 2.0}) == pytest.approx(0.45)
    with pytest.raises(CheckpointError, match="episode steps"):
        sample_weights(labels, WeightParams(kind="replan"), None)


def test_slow_weights_and_offsets_only_with_a_speed_entry():
    """Labels of env.action offsets_speed (H offsets + a speed ratio): kind slow weighs the samples whose speed
    entry is below 1; bend and replan read the offsets only (the speed entry 1.0 is not a bend of 1 m)."""
    from agents.bc import WeightParams, sample_weights

    labels = np.array([[0.0, 0.1, 1.0],    # H = 2 offsets, then the speed ratio
                       [0.0, 0.5, 1.0],    # bends 0.5 m, full speed
                       [0.0, 0.0, 0.45],   # slows down (follows)
                       [0.2, 0.2, 0.999]], np.float32)
    w = sample_weights(labels, WeightParams(kind="slow", gain=9.0), offsets=2)
    assert w.tolist() == [1.0, 1.0, 10.0, 10.0]
    w = sample_weights(labels, WeightParams(kind="bend", threshold_m=0.3, gain=2.0), offsets=2)
    assert w.tolist() == [1.0, 3.0, 1.0, 1.0]  # without offsets=2 every row would "bend" by its 1.0
    steps = np.array([0, 1, 2, 3])
    w = sample_weights(labels, WeightParams(kind="replan", threshold_m=0.3, gain=4.0), steps, 0.0, offsets=2)
    assert w.tolist() == [1.0, 5.0, 5.0, 1.0]  # |0.5 - 0.1|, then |0 - 0.5|, then |0.2 - 0|: the offsets' changes
    with pytest.raises(CheckpointError, match="offsets_speed"):  # labels without a speed entry
        sample_weights(labels[:, :2], WeightParams(kind="slow"), offsets=2)


def test_weighted_loss_by_hand():
    from agents.bc import weighted_loss

    pred = torch.tensor([[1.0, 2.0], [0.0, 0.0], [3.0, -1.0]])
    target = torch.tensor([[0.0, 0.0], [0.5, -0.5], [3.0, 1.0]])
    w = torch.tensor([1.0, 3.0, 0.5])
    l1 = (1 * 1.5 + 3 * 0.5 + 0.5 * 1.0) / 4.5  # mean |d| per sample: 1.5, 0.5, 1.0
    l2 = (1 * 2.5 + 3 * 0.25 + 0.5 * 2.0) / 4.5  # mean d^2 per sample: 2.5, 0.25, 2.0
    assert float(weighted_loss(pred, target, w, "l1")) == pytest.approx(l1)
    assert float(weighted_loss(pred, target, w, "l2")) == pytest.approx(l2)
    ones = torch.ones(3)
    assert float(weighted_loss(pred, target, ones, "l1")) == pytest.approx(float(torch.nn.functional.l1_loss(pred, target)))


def test_weighted_training_fits_the_weighted_mean():
    """Two observations, each with conflicting labels (0 on 90 samples, 1 on 10): with L2 the fit at each is
    the weighted mean of its labels, sum(w y) / sum(w): 0.1 unweighted, 100 / 190 with weight 10 on the ones."""
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=6).astype(np.float32), rng.normal(size=6).astype(np.float32)
    obs = np.stack([a] * 100 + [b] * 100)
    labels = np.zeros((200, 2), np.float32)
    labels[90:100] = 1.0
    labels[190:200] = -1.0
    weights = np.where(np.abs(labels[:, 0]) > 0, 10.0, 1.0).astype(np.float32)
    params = BCParams(samples=60_000, loss="l2", lr=1e-3, batch_size=200, val_fraction=0.0, eval_every=60_000,
                      eval_episodes=0, progress_bar=False)
    fits = []
    for w in (None, weights):
        torch.manual_seed(0)
        actor = Actor(6, 2, hidden=32, layers=2, out_std=0.1)
        train_bc(actor, obs, labels, params, torch.Generator().manual_seed(0), weights=w)
        with torch.no_grad():
            fits.append(actor(torch.as_tensor(np.stack([a, b]))).numpy())
    np.testing.assert_allclose(fits[0][:, 0], [0.1, -0.1], atol=0.02)
    np.testing.assert_allclose(fits[1][:, 0], [100 / 190, -100 / 190], atol=0.02)
    with pytest.raises(ValueError, match="per-sample weights"):
        train_bc(actor, obs, labels, params, torch.Generator().manual_seed(0), weights=weights[:5])


def test_collect_records_each_samples_step_in_its_episode():
    exp = exp_cfg()
    env = PathPlanningEnv(exp.env_config())
    data = collect(exp, env, CollectParams(steps=400, max_episode_steps=150, progress_bar=False), seed=2)
    steps = data["episode_step"]
    assert steps.tolist() == [k % 150 for k in range(400)]  # episodes cut at 150 steps


# --------------------------------------------------------------------------- a 1-D convolution over the beams


def conv_by_hand(x: np.ndarray, w: np.ndarray, b: np.ndarray, stride: int) -> np.ndarray:
    """Conv1d (channels in, length) with zero padding k // 2, written out: out[o, j] = b[o] + sum_c sum_t
    w[o, c, t] x[c, j * stride + t - k // 2]."""
    c_in, length = x.shape
    k = w.shape[2]
    pad = np.zeros((c_in, length + 2 * (k // 2)))
    pad[:, k // 2: k // 2 + length] = x
    n = (length + 2 * (k // 2) - k) // stride + 1
    return np.array([[b[o] + (w[o] * pad[:, j * stride: j * stride + k]).sum() for j in range(n)]
                     for o in range(w.shape[0])])


def test_conv_actor_is_the_convolution_then_the_mlp_by_hand(tmp_path):
    from agents.networks import ConvActor, conv_spec
    from agents.policy import PolicyAgent

    env = PathPlanningEnv({"env": {"observation": ["horizon_path", "lidar_history"], "lidar_history": 2,
                                   "lidar_beams": 20}})
    spec = env.obs_spec
    conv = conv_spec(spec, [3, 4], 5, 2)
    assert conv == {"start": 20, "beams": 20, "scans": 2, "channels": [3, 4], "kernel": 5, "stride": 2}
    torch.manual_seed(0)
    actor = ConvActor(spec["obs_dim"], 10, hidden=16, layers=2, out_std=1.0, conv=conv)
    rng = np.random.default_rng(1)
    actor.norm.set(rng.normal(0, 1, spec["obs_dim"]), rng.uniform(0.5, 2, spec["obs_dim"]))
    obs = rng.uniform(0, 5, (3, spec["obs_dim"])).astype(np.float32)
    sd = {k: v.double().numpy() for k, v in actor.state_dict().items()}
    expect = []
    for o in obs.astype(np.float64):
        x = (o - sd["norm.mean"]) / sd["norm.std"]
        h = x[20:].reshape(2, 20)  # channel 0: the newest scan
        h = np.tanh(conv_by_hand(h, sd["convs.0.weight"], sd["convs.0.bias"], 2))  # 20 -> 10 samples
        h = np.tanh(conv_by_hand(h, sd["convs.2.weight"], sd["convs.2.bias"], 2))  # 10 -> 5
        z = np.concatenate([x[:20], h.ravel()])
        z = np.tanh(z @ sd["net.0.weight"].T + sd["net.0.bias"])
        z = np.tanh(z @ sd["net.2.weight"].T + sd["net.2.bias"])
        expect.append(z @ sd["net.4.weight"].T + sd["net.4.bias"])
    with torch.no_grad():
        np.testing.assert_allclose(actor(torch.as_tensor(obs)).numpy(), np.array(expect), atol=1e-5)
    # checkpoint round trip; the agent runs it through torch (it has no numpy copy)
    save_policy(tmp_path / "conv.pt", actor, spec, "bc")
    agent = PolicyAgent(spec, 10, checkpoint=tmp_path / "conv.pt")
    np.testing.assert_allclose(agent.act(obs[1]), expect[1], atol=1e-5)
    with pytest.raises(TypeError, match="conv1d"):
        NumpyMLP(actor)
    with pytest.raises(ValueError, match="lidar or lidar_history"):
        conv_spec({**spec, "observation": ["horizon_path"]}, [4], 5, 2)


def test_conv_actor_is_refused_where_only_the_mlp_goes(tmp_path, capsys):
    from agents.networks import ConvActor, conv_spec
    from pwl.app.deploy.export import main as export_main
    from pwl.app.pipeline.run import main

    env = PathPlanningEnv({"env": {"observation": ["lidar", "horizon_path"], "predict_time": 2.0}})  # nudge_random's
    actor = ConvActor(env.obs_spec["obs_dim"], 10, conv=conv_spec(env.obs_spec, [4], 5, 2))
    save_policy(tmp_path / "conv.pt", actor, env.obs_spec, "bc")
    assert export_main([str(tmp_path / "conv.pt"), "-o", str(tmp_path / "conv.onnx")]) == 2
    err = capsys.readouterr().err
    assert "conv1d" in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "conv.onnx").exists()
    for sets, expect in ((["stages=[ppo]", f"agent.init={tmp_path / 'conv.pt'}", "env.observation=[lidar,horizon_path]",
                           "train.ppo.bc_coef=0"], "is a conv1d actor"),
                         (["train.bc.network.kind=conv1d"], "stage ppo fine-tunes the MLP actor only"),
                         (["stages=[collect,bc]", "train.bc.network.kind=conv1d", "env.observation=[horizon_path]"],
                          "needs lidar or lidar_history")):
        out = tmp_path / "out"
        code = main(["assets/experiments/nudge_random.yaml", "--set", f"output={out}",
                     *[a for s in sets for a in ("--set", s)]])
        err = capsys.readouterr().err
        assert code == 2 and expect in err and len(err.strip().splitlines()) == 1, err
        assert not out.exists()
