"""Bad checkpoints: unreadable, damaged, from another spec or vehicle, a PPO checkpoint that would train
wrong; each is exit 2, one line, nothing written (the corpus of tests/test_bad_inputs.py)."""
from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from agents.networks import Actor
from agents.policy import save_policy
from pwl.app.pipeline.run import main

from refusals import assert_refused, experiment

pytestmark = pytest.mark.usefixtures("fresh_log_handler")


def policy(path: Path, spec: dict, **changes) -> Path:
    spec = {**spec, **changes}
    for key in [k for k, v in changes.items() if v is None]:
        del spec[key]  # an old checkpoint that does not record this entry
    save_policy(path, Actor(spec.get("obs_dim", 1), 10, hidden=8, layers=1), spec, "bc")
    return path


@pytest.mark.parametrize("changes, expect", [
    ({"lidar_fov_deg": 180.0}, "lidar_fov_deg: trained 180.0, env 270.0"),
    ({"lidar_range": 10.0}, "lidar_range: trained 10.0, env 30.0"),
    ({"speed": 1.0}, "speed: trained 1.0, env 2.0"),
    ({"lidar_offset": 0.2}, "lidar_offset"),
    ({"planner_hz": 20.0}, "planner_hz"),
    ({"vehicle": None}, "vehicle: trained (not recorded)"),
    ({"lidar_fov_deg": None, "speed": None}, "speed: trained (not recorded)"),
])
def test_a_policy_from_another_spec_is_refused(tmp_path, capsys, env_spec, changes, expect):
    ckpt = policy(tmp_path / "policy.pt", env_spec, **changes)
    err = assert_refused(capsys, experiment(tmp_path, agent={"name": "bc", "checkpoint": str(ckpt)}), expect=expect)
    for key in changes:
        assert key in err  # every differing entry is named


def test_vehicle_difference_names_the_entry(tmp_path, capsys, env_spec):
    ckpt = policy(tmp_path / "policy.pt", env_spec, vehicle={**env_spec["vehicle"], "width": 0.5})
    assert_refused(capsys, experiment(tmp_path, agent={"name": "ppo", "checkpoint": str(ckpt)}),
                   expect="vehicle.width: trained 0.5")


def test_a_matching_policy_is_accepted(tmp_path, capsys, env_spec):
    ckpt = policy(tmp_path / "policy.pt", env_spec)
    assert main([str(experiment(tmp_path, agent={"name": "bc", "checkpoint": str(ckpt)}))]) == 0
    assert (tmp_path / "out" / "episodes.csv").is_file()


@pytest.mark.parametrize("content", [b"garbage", b"", None])
def test_unreadable_checkpoints(tmp_path, capsys, content):
    ckpt = tmp_path / "policy.pt"
    if content is None:
        torch.save({"format": "something else"}, ckpt)
    else:
        ckpt.write_bytes(content)
    assert_refused(capsys, experiment(tmp_path, agent={"name": "bc", "checkpoint": str(ckpt)}), expect="policy.pt")


def test_damaged_checkpoint(tmp_path, capsys, env_spec):
    ckpt = policy(tmp_path / "policy.pt", env_spec)
    blob = torch.load(ckpt, weights_only=True)
    blob["actor"] = {k: v[:1] for k, v in blob["actor"].items()}
    torch.save(blob, ckpt)
    assert_refused(capsys, experiment(tmp_path, agent={"name": "bc", "checkpoint": str(ckpt)}), expect="damaged")


def test_ppo_init_is_checked_before_training(tmp_path, capsys, env_spec):
    ckpt = policy(tmp_path / "bc.pt", env_spec, lidar_range=5.0)
    path = experiment(tmp_path, stages=["ppo"], agent={"name": "ppo", "init": str(ckpt)})
    assert_refused(capsys, path, expect="agent.init")


@pytest.mark.parametrize("ppo, expect", [
    ({"bc_coef": 1.0}, "needs expert demonstrations"),  # nothing before ppo hands it a data set
    ({"bc_coef": 1.0, "bc_dataset": "missing.npz"}, "train.ppo.bc_dataset"),
])
def test_a_bc_term_without_demonstrations_is_refused_before_training(tmp_path, capsys, ppo, expect):
    path = experiment(tmp_path, stages=["ppo"], agent={"name": "ppo"}, train={"ppo": ppo})
    assert_refused(capsys, path, expect=expect)


@pytest.mark.parametrize("stages, train, expect", [
    (["collect", "ppo"], {"ppo": {"bc_coef": 1.0}}, "stage collect records none"),  # collect without an expert
    (["collect", "bc"], {"bc": {"target": "expert"}}, "stage collect records none"),
    (["collect", "bc", "dagger"], {}, "stage collect records none"),
    (["bc"], {}, "stage bc needs demonstrations"),
])
def test_demonstrations_without_what_a_stage_reads_are_refused_before_anything_runs(tmp_path, capsys, stages,
                                                                                    train, expect):
    path = experiment(tmp_path, stages=stages, agent={"name": "ppo"}, train=train)
    assert_refused(capsys, path, expect=expect)


def test_a_damaged_ppo_checkpoint_is_refused_before_resuming(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "ppo_checkpoint.pt").write_bytes(b"killed mid-write")
    path = experiment(tmp_path, stages=["ppo"], agent={"name": "ppo"}, train={"ppo": {"resume": True}})
    code = main([str(path)])
    err = capsys.readouterr().err
    assert code == 2 and "train.ppo.resume" in err and "Traceback" not in err
    assert sorted(p.name for p in out.iterdir()) == ["ppo_checkpoint.pt"]


@pytest.mark.parametrize("damage, expect", [
    ("nan critic", "the critic's weights contain NaN or inf"),
    ("no critic", "damaged PPO checkpoint (KeyError"),
    ("other spec", "lidar_range: trained 10.0, env 30.0"),
])
def test_a_ppo_checkpoint_that_would_train_wrong_is_refused_before_resuming(tmp_path, capsys, env_spec, damage,
                                                                             expect):
    from agents import ppo
    from agents.networks import Critic
    from agents.ppo_update import ActorCriticAdam

    agent = ppo.ActorCritic(Actor(env_spec["obs_dim"], 10, hidden=8, layers=1), Critic(env_spec["obs_dim"], 8, 1))
    spec = {**env_spec, "lidar_range": 10.0} if damage == "other spec" else env_spec
    out = tmp_path / "out"
    out.mkdir()
    ppo.save_checkpoint(out / ppo.CHECKPOINT_NAME, agent, ActorCriticAdam(agent, 1e-3), {"obs_spec": spec})
    blob = ppo.load_checkpoint(out / ppo.CHECKPOINT_NAME)
    if damage == "nan critic":
        blob["critic"]["net.0.weight"][0, 0] = math.nan
    elif damage == "no critic":
        del blob["critic"]
    torch.save(blob, out / ppo.CHECKPOINT_NAME)
    path = experiment(tmp_path, stages=["ppo"], agent={"name": "ppo"}, train={"ppo": {"resume": True}})
    code = main([str(path)])
    err = capsys.readouterr().err
    assert code == 2 and "train.ppo.resume" in err and expect in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert sorted(p.name for p in out.iterdir()) == [ppo.CHECKPOINT_NAME]
