"""The candidates head (agents/candidates.py): labels are the lattice's own choices, a small classifier
learns them, the policy file round-trips, and what it cannot do is refused in one line."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from agents.bc import BCParams, CollectParams, collect, train_bc
from agents.candidates import LABEL_TOL, CandidateActor, CandidateTable, HeadError
from agents.lattice import LatticeAgent
from agents.policy import BCAgent, load_policy, save_policy
from envs.path_env import PathPlanningEnv
from pwl.app.pipeline.config import validate

NUDGE_RANDOM = Path(__file__).resolve().parent.parent / "assets" / "experiments" / "nudge_random.yaml"
NUDGE = {"env": {"predict_time": 2.0, "observation": ["lidar", "horizon_path"]},
         "obstacles": {"layout": "random", "count": 3}}  # nudge_random's observation, 3 random boxes


@pytest.fixture(scope="module")
def lattice_steps():
    """Observations, actions and chosen indices of the lattice driving 3 episodes with random boxes."""
    env = PathPlanningEnv(NUDGE)
    obs, actions, index = drive(env, LatticeAgent(env.obs_spec, env.action_space.shape[0]), (1, 2, 3), 120)
    return env.obs_spec, obs, actions.astype(np.float32), index


def drive(env, agent, seeds, steps):
    """(observations, actions, chosen candidate indices) of `agent` driving an episode per seed."""
    obs_l, act_l, idx_l = [], [], []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        agent.reset()
        for _ in range(steps):
            action = agent.act(obs)
            obs_l.append(obs)
            act_l.append(action)
            idx_l.append(agent.last["index"])
            obs, _, term, trunc, _ = env.step(action)
            if term or trunc:
                break
    return np.array(obs_l), np.array(act_l), np.array(idx_l)


def test_labels_are_the_lattices_own_choices(lattice_steps):
    spec, obs, actions, index = lattice_steps
    table = CandidateTable(spec)
    labels = table.labels(obs, actions)
    assert np.array_equal(labels, index)  # the index the planner chose, on every step
    assert len(np.unique(index)) >= 5  # it did choose (not only the straight candidate)
    for o, a, k in zip(obs, actions, labels):
        np.testing.assert_array_equal(table.offsets(o, k), a)  # bit for bit
        cands = table.offsets(o)
        others = np.arange(len(cands)) != k
        assert np.linalg.norm(cands - cands[k], axis=1)[others].min() > 10 * LABEL_TOL  # unambiguous


def quintic(a: float, da: float, b: float, length: float, s: np.ndarray) -> np.ndarray:
    """The quintic from value a, slope da (per metre) to value b, slope 0, zero curvature at both ends, over
    `length` metres (its 6 coefficients solved from the 6 end conditions), at s in [0, length]."""
    rows = [[1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0], [0, 0, 2, 0, 0, 0],
            [1, 1, 1, 1, 1, 1], [0, 1, 2, 3, 4, 5], [0, 0, 2, 6, 12, 20]]
    c = np.linalg.solve(np.array(rows, float), [a, da * length, 0.0, b, 0.0, 0.0])
    u = s / length
    return sum(c[i] * u ** i for i in range(6))


def quintic_candidate(S: np.ndarray, e: float, slope: float, d: float, length: float, hold: float) -> np.ndarray:
    """From (e, slope) to d over `length`, d held for `hold` m, back to 0 (slope 0) over `length`, then 0."""
    out = np.zeros(len(S))
    for i, s in enumerate(S):
        if s <= length:
            out[i] = quintic(e, slope, d, length, s)
        elif s <= length + hold:
            out[i] = d
        elif s <= 2 * length + hold:
            out[i] = quintic(d, 0.0, 0.0, length, s - length - hold)
    return out


def test_candidates_are_the_quintic_transitions_by_hand(lattice_steps):
    """Every candidate's offsets: quintic from (e, slope) to the target over the transition, held, back to 0,
    as the lattice's docstring describes them (the quintics solved here from their end conditions)."""
    spec, obs, _, _ = lattice_steps
    table = CandidateTable(spec)
    lat = table.lattice
    S = np.round(np.linspace(0.0, 4.0, 10), 2)  # speed x predict_time, 10 stations (rounded to 1 cm, as it samples)
    for o in obs[::25]:
        path = table.path(o)
        t0 = (path[1] - path[0]) / np.linalg.norm(path[1] - path[0])
        e = float(-path[0] @ np.array([-t0[1], t0[0]]))  # (car - path start) . left normal; the car at 0
        slope = float(np.clip(-t0[1] / t0[0], -1.0, 1.0))
        got = table.offsets(o)
        for k in range(0, table.size, 7):
            want = quintic_candidate(S, e, slope, lat._d[k], lat._L[k], lat._hold[k])
            np.testing.assert_allclose(got[k], np.clip(want, -1.0, 1.0), atol=2e-6)


def test_a_small_classifier_learns_the_lattices_choices():
    exp = validate({"name": "t", **NUDGE, "stages": ["collect", "bc"], "agent": {"name": "bc"}})
    env = PathPlanningEnv(exp.env_config())
    data = collect(exp, env, CollectParams(steps=2000, expert="lattice", progress_bar=False), seed=0)
    torch.manual_seed(0)
    actor = CandidateActor(data["obs"].shape[1], env.obs_spec, out_std=1.0)
    labels = actor.table.labels(data["obs"], data["expert"])
    majority = np.bincount(labels).max() / len(labels)
    params = BCParams(samples=150_000, target="expert", head={"kind": "candidates"}, eval_every=150_000,
                      eval_episodes=0, val_fraction=0.0, progress_bar=False)
    train_bc(actor, data["obs"][:1600], labels[:1600], params, torch.Generator().manual_seed(0))
    with torch.no_grad():
        pred = actor(torch.as_tensor(data["obs"])).argmax(1).numpy()
    train_acc, test_acc = (pred[:1600] == labels[:1600]).mean(), (pred[1600:] == labels[1600:]).mean()
    assert majority < 0.5, majority  # not one class
    assert train_acc > 0.8, train_acc  # 165 classes, 1,600 samples
    assert test_acc > majority + 0.12, (test_acc, majority)  # on 400 samples it did not see (0.61 against 0.41)


def test_policy_round_trip_gives_the_same_offsets(tmp_path, lattice_steps):
    spec, obs, _, _ = lattice_steps
    torch.manual_seed(3)
    params = {"targets": 9, "transitions": [1.0, 2.0]}
    actor = CandidateActor(spec["obs_dim"], spec, params, out_std=1.0)
    actor.norm.set(obs.mean(0), obs.std(0))
    save_policy(tmp_path / "p.pt", actor, spec, "bc")
    loaded, blob = load_policy(tmp_path / "p.pt", spec)
    assert isinstance(loaded, CandidateActor) and loaded.table.params == params
    assert loaded.table.size == 9 * 2 * 3 - 2 * 2  # target 0 with a finite hold is no plan
    agent = BCAgent(spec, spec["horizon"], checkpoint=tmp_path / "p.pt")
    lattice = LatticeAgent(spec, spec["horizon"], **params)
    chosen = set()
    for o in obs[::5]:
        with torch.no_grad():
            k = int(actor(torch.as_tensor(o)).argmax())
        want = lattice.path_candidates(table_path(spec, o))[k]
        got = agent.act(o)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(agent.act(o), got)  # deterministic
        np.testing.assert_array_equal(loaded.action(o), want)
        chosen.add(k)
    assert len(chosen) >= 2


def table_path(spec: dict, obs: np.ndarray) -> np.ndarray:
    """The horizon path (H, 2) of an [lidar, horizon_path] observation."""
    return np.asarray(obs, float)[spec["lidar_beams"]:].reshape(spec["horizon"], 2)


def test_labels_that_are_no_candidate_are_refused(lattice_steps):
    spec, obs, actions, _ = lattice_steps
    table = CandidateTable(spec)
    with pytest.raises(HeadError, match="no candidate"):
        table.labels(obs, actions + np.float32(1e-5))
    with pytest.raises(HeadError, match="no candidate"):  # another lattice's candidates
        CandidateTable(spec, {"targets": 7}).labels(obs, actions)
    speed_spec = {**spec, "action": "offsets_speed"}
    speed_table = CandidateTable(speed_spec)
    with_level = np.column_stack([actions, np.full(len(actions), 0.45, np.float32)])
    assert np.array_equal(speed_table.labels(obs, with_level), table.labels(obs, actions) * speed_table.K + 3)
    with_level[7, -1] = 0.5  # a swerve's own speed: no level
    with pytest.raises(HeadError, match="1 of .* no speed level"):
        speed_table.labels(obs, with_level)
    with pytest.raises(HeadError, match=r"expected \(\d+, 11\)"):  # the speed entry missing
        speed_table.labels(obs, actions)


def test_with_a_speed_entry_the_classes_are_the_lattices_candidate_and_speed_level():
    """Among opponents (env.action offsets_speed) the motion-aware lattice slows down behind a car: each of its
    actions is the class (candidate x K + level) the table labels it with, bit for bit, slow levels too."""
    env = PathPlanningEnv({"opponents": {"count": 1, "speed": {"ratio": [0.4, 0.4]}, "gap_m": [3.0, 4.0]},
                           "obstacles": {"layout": "random", "count": 2},
                           "env": {"observation": ["lidar", "horizon_path", "ego_speed"], "predict_time": 2.0,
                                   "action": "offsets_speed"}})
    agent = LatticeAgent(env.obs_spec, env.action_space.shape[0], motion=True)
    table = CandidateTable(env.obs_spec, {"motion": True})
    assert table.K == 5 and table.size == agent.candidates * 5
    obs, actions, idx_l = drive(env, agent, (4, 5), 80)
    labels = table.labels(obs, actions)
    assert np.array_equal(labels // table.K, idx_l)
    assert (labels % table.K > 0).any()  # it did slow down (2 of the steps here)
    for o, a, k in zip(obs, actions, labels):
        np.testing.assert_array_equal(table.action(o, int(k)), a)


def test_what_the_head_cannot_do_is_refused_in_one_line(tmp_path, capsys, lattice_steps):
    from agents.bc import dataset_meta, save_dataset
    from pwl.app.pipeline.config import load_experiments
    from refusals import assert_refused

    spec = lattice_steps[0]
    save_policy(tmp_path / "cls.pt", CandidateActor(spec["obs_dim"], spec), spec, "bc")
    # a data set of the experiment's env whose expert labels are 10 um off the lattice's candidates
    exp = load_experiments(NUDGE_RANDOM, [])[0]
    env = PathPlanningEnv(exp.env_config())
    data = collect(exp, env, CollectParams(steps=40, expert="lattice", progress_bar=False), seed=0)
    data["expert"] = data["expert"] + np.float32(1e-5)
    save_dataset(tmp_path / "off.npz", data, dataset_meta(exp, env))
    head = "train.bc.head.kind=candidates"
    for sets, expect in ((["stages=[collect,bc,dagger]", head], "train.dagger.head kind offsets"),
                         (["stages=[collect,bc]", head, "env.action=offsets_speed",
                           "train.collect.expert_params={swerve_lat_accel_mps2: 3.0}"], "labels each swerve with its own"),
                         (["stages=[collect,bc]", head, "train.collect.expert=null"], "needs train.collect.expert"),
                         (["stages=[collect,bc]", head, "train.bc.target=zero"], "needs target expert"),
                         (["stages=[bc]", head, f"train.bc.dataset={tmp_path / 'off.npz'}"],
                          "40 of 40 expert labels are no candidate"),
                         (["stages=[ppo]", f"agent.init={tmp_path / 'cls.pt'}",  # PPO's BC term on the same data
                           f"train.ppo.bc_dataset={tmp_path / 'off.npz'}"],
                          f"train.ppo.bc_dataset: {tmp_path / 'off.npz'}: 40 of 40 expert labels are no candidate")):
        err = assert_refused(capsys, NUDGE_RANDOM, f"output={tmp_path / 'out'}", *sets, out=tmp_path / "out",
                             expect=expect)
        assert len(err.strip().splitlines()) == 1, err


def test_collect_bc_dagger_eval_runs_with_the_head(tmp_path):
    """The pipeline end to end with a tiny budget: dagger continues the classifier, its data set keeps the
    expert's offsets (each one a candidate of its observation), eval drives the classifier's offsets."""
    from pwl.app.pipeline.run import main

    out = tmp_path / "run"
    sets = ["stages=[collect,bc,dagger,eval]", "train.collect.steps=300", "train.bc.samples=3000",
            "train.bc.eval_every=3000", "train.bc.eval_episodes=0", "train.dagger.rounds=1", "train.dagger.steps=200",
            "train.dagger.samples=2000", "train.bc.head.kind=candidates", "train.dagger.head.kind=candidates",
            "train.dagger.head.label_smoothing=0.1", "eval.episodes=1", "eval.video=false", f"output={out}"]
    assert main([str(NUDGE_RANDOM), *[a for s in sets for a in ("--set", s)]]) == 0
    actor, blob = load_policy(out / "dagger_policy.pt")
    assert isinstance(actor, CandidateActor) and blob["arch"]["head"] == {"kind": "candidates", "lattice": {}}
    with np.load(out / "dagger_demos.npz") as z:
        obs, expert = z["obs"], z["expert"]
    assert len(obs) == 500 and expert.shape == (500, 10)
    actor.table.labels(obs, expert)  # every label a candidate (else HeadError)
    rows = (out / "episodes.csv").read_text().splitlines()
    assert len(rows) == 2  # one episode, driven by the dagger policy (agent ppo of the file: a PolicyAgent)


def test_overtake_classify_is_overtake_with_the_classifier_and_no_ppo():
    """assets/experiments/overtake_classify.yaml: overtake.yaml's experiment with the candidates heads, 8 DAgger
    rounds, no ppo stage and the bc agent; every other key the same."""
    from pwl.app.pipeline.config import load_experiment

    root = Path(__file__).resolve().parent.parent / "assets" / "experiments"
    cls, reg = (load_experiment(root / f"{n}.yaml").model_dump() for n in ("overtake_classify", "overtake"))
    assert cls["stages"] == ["collect", "bc", "dagger", "eval"] and reg["stages"] == ["collect", "bc", "dagger",
                                                                                     "ppo", "eval"]
    assert cls["train"]["bc"]["head"]["kind"] == cls["train"]["dagger"]["head"]["kind"] == "candidates"
    assert cls["agent"]["name"] == "bc" and reg["agent"]["name"] == "ppo"
    for d in (cls, reg):
        for key in ("name", "output", "stages", "agent"):
            d.pop(key)
        for stage in ("bc", "dagger"):
            d["train"][stage].pop("head", None)
        d["train"].pop("ppo", None)
    assert (cls["train"]["dagger"].pop("rounds"), reg["train"]["dagger"].pop("rounds")) == (8, 4)
    assert cls == reg
