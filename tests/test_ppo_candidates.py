"""PPO on a classifier of the lattice's candidates (agents/candidates.py): the rollout draws classes from the
softmax of the logits and drives their candidates, the update's log-probs and entropies are the categorical
distribution's, it moves probability towards the classes with positive advantage, and the pipeline
fine-tunes a DAgger classifier end to end into a policy the eval drives."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from agents import rollout
from agents.candidates import CandidateActor
from agents.networks import Critic
from agents.ppo import PPOParams
from agents.ppo_model import ActorCritic, CandidateRolloutPolicy, rollout_policy
from agents.ppo_update import ActorCriticAdam, _logprob_entropy, ppo_update
from envs.path_env import PathPlanningEnv

NUDGE_RANDOM = Path(__file__).resolve().parent.parent / "assets" / "experiments" / "nudge_random.yaml"
NUDGE = {"env": {"predict_time": 2.0, "observation": ["lidar", "horizon_path"]},
         "obstacles": {"layout": "random", "count": 3}}


@pytest.fixture(scope="module")
def setting():
    """A nudging env's observations (a lattice-driven episode) and a classifier actor-critic for its spec."""
    from agents.lattice import LatticeAgent

    env = PathPlanningEnv(NUDGE)
    lattice = LatticeAgent(env.obs_spec, env.action_space.shape[0])
    obs, _ = env.reset(seed=4)
    rows = []
    for _ in range(40):
        rows.append(obs)
        obs, _, term, trunc, _ = env.step(lattice.act(obs))
        if term or trunc:
            break
    torch.manual_seed(0)
    actor = CandidateActor(env.obs_spec["obs_dim"], env.obs_spec, out_std=1.0)
    agent = ActorCritic(actor, Critic(actor.obs_dim, actor.hidden, actor.layers))
    return env.obs_spec, np.array(rows, dtype=np.float32), agent


def test_the_rollout_draws_classes_from_the_softmax_and_drives_their_candidates(setting):
    spec, obs, agent = setting
    policy = rollout_policy(agent)
    assert isinstance(policy, CandidateRolloutPolicy)
    with torch.no_grad():
        probs = torch.softmax(agent.actor(torch.as_tensor(obs[:1])), -1)[0].double().numpy()
    n = 20_000
    noise = np.random.default_rng(0).standard_normal((n, spec["horizon"]))
    actions, logp, k = policy.act(np.repeat(obs[:1], n, axis=0), noise)
    freq = np.bincount(k, minlength=len(probs)) / n
    assert np.abs(freq - probs).max() < 4 * np.sqrt(probs.max() / n)  # each class at its probability
    np.testing.assert_allclose(logp, np.log(probs[k]), rtol=0, atol=1e-5)
    for j in range(5):  # the env action is the drawn class's candidate (its offsets from the observation)
        np.testing.assert_array_equal(actions[j], agent.actor.table.action(obs[0], int(k[j])).astype(np.float32))
    # the same noise gives the same classes (the rollout's reproducibility)
    np.testing.assert_array_equal(policy.act(np.repeat(obs[:1], 50, axis=0), noise[:50])[2], k[:50])


def test_the_updates_log_probs_and_entropies_are_the_categorical_distributions(setting):
    _, obs, agent = setting
    o = torch.as_tensor(obs)
    choices = torch.randint(0, agent.actor.table.size, (len(o),), generator=torch.Generator().manual_seed(1))
    batch = rollout.Batch(o, torch.zeros(len(o), 10), torch.zeros(len(o)), torch.zeros(len(o)), torch.zeros(len(o)),
                          torch.zeros(len(o)), choices=choices)
    with torch.no_grad():
        logp, entropy = _logprob_entropy(agent, o, batch, None, bf16=False)
        dist = torch.distributions.Categorical(logits=agent.actor(o))
    torch.testing.assert_close(logp, dist.log_prob(choices), rtol=0, atol=1e-5)
    torch.testing.assert_close(entropy, dist.entropy(), rtol=0, atol=1e-5)
    with torch.no_grad():  # the actor-critic's own view: the same distribution
        action, logp2, entropy2, _ = agent.get_action_and_value(o, choices)
    assert isinstance(agent.dist(o), torch.distributions.Categorical) and torch.equal(action, choices)
    torch.testing.assert_close(logp2, dist.log_prob(choices), rtol=0, atol=1e-5)
    torch.testing.assert_close(entropy2, dist.entropy(), rtol=0, atol=1e-5)


def test_a_temperature_divides_the_logits_of_the_rollout_and_the_update(setting):
    """train.ppo.temperature T: the rollout draws from softmax(logits / T) with its log-probs, the update's
    log-probs and entropies are that distribution's, and a small T draws the argmax (what the eval drives)."""
    import copy

    spec, obs, agent0 = setting
    agent = copy.deepcopy(agent0)
    agent.temperature = 0.5
    o = torch.as_tensor(obs)
    with torch.no_grad():
        logits = agent.actor(o).double()
    probs = torch.softmax(logits[0] / 0.5, -1).numpy()
    n = 20_000
    noise = np.random.default_rng(1).standard_normal((n, spec["horizon"]))
    _, logp, k = rollout_policy(agent).act(np.repeat(obs[:1], n, axis=0), noise)
    freq = np.bincount(k, minlength=len(probs)) / n
    assert np.abs(freq - probs).max() < 4 * np.sqrt(probs.max() / n)
    np.testing.assert_allclose(logp, np.log(probs[k]), rtol=0, atol=1e-5)
    choices = torch.randint(0, agent.actor.table.size, (len(o),), generator=torch.Generator().manual_seed(2))
    batch = rollout.Batch(o, torch.zeros(len(o), 10), torch.zeros(len(o)), torch.zeros(len(o)), torch.zeros(len(o)),
                          torch.zeros(len(o)), choices=choices)
    with torch.no_grad():
        up_logp, up_entropy = _logprob_entropy(agent, o, batch, None, bf16=False)
    dist = torch.distributions.Categorical(logits=logits / 0.5)
    torch.testing.assert_close(up_logp.double(), dist.log_prob(choices), rtol=0, atol=1e-5)
    torch.testing.assert_close(up_entropy.double(), dist.entropy(), rtol=0, atol=1e-5)
    assert (up_entropy.double() < torch.distributions.Categorical(logits=logits).entropy()).all()
    agent.temperature = 1e-3
    _, _, k = rollout_policy(agent).act(obs, np.random.default_rng(3).standard_normal((len(obs), spec["horizon"])))
    np.testing.assert_array_equal(k, logits.argmax(-1).numpy())


def test_a_temperature_on_an_offsets_actor_is_refused_before_anything_is_written(tmp_path, capsys):
    """The temperature is a classifier's: on nudge_random.yaml's regression actor, exit 2, one line, no folder."""
    from pwl.app.pipeline.run import main

    out = tmp_path / "run"
    sets = ["stages=[ppo]", "train.ppo.temperature=0.5", "train.ppo.bc_coef=0", f"output={out}"]
    assert main([str(NUDGE_RANDOM), *[a for s in sets for a in ("--set", s)]]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "train.ppo.temperature" in err[0] and not out.exists()


def test_the_update_moves_probability_towards_classes_with_positive_advantage(setting):
    """Half the observations took class a with advantage +1, half class b with advantage -1: after the
    update a is more probable and b less on every observation (the clipped surrogate's direction)."""
    import copy

    _, obs, agent0 = setting
    agent = copy.deepcopy(agent0)
    o = torch.as_tensor(np.concatenate([obs, obs]))
    n = len(obs)
    a, b = 7, 11
    choices = torch.cat([torch.full((n,), a), torch.full((n,), b)])
    adv = torch.cat([torch.ones(n), -torch.ones(n)])
    with torch.no_grad():
        before = torch.softmax(agent.actor(torch.as_tensor(obs)), -1)
        old = torch.log_softmax(agent.actor(o), -1).gather(1, choices[:, None]).squeeze(1)
    batch = rollout.Batch(o, torch.zeros(2 * n, 10), old, adv, torch.zeros(2 * n), torch.zeros(2 * n),
                          choices=choices)
    p = PPOParams(update_epochs=4, num_minibatches=2, learning_rate=1e-3, matmul_precision="highest")
    ppo_update(agent, ActorCriticAdam(agent, p.learning_rate), p, batch, np.random.default_rng(0))
    with torch.no_grad():
        after = torch.softmax(agent.actor(torch.as_tensor(obs)), -1)
    assert (after[:, a] > before[:, a]).all() and (after[:, b] < before[:, b]).all()


def test_the_bc_term_of_a_classifier_is_its_cross_entropy_to_the_experts_classes(setting):
    """With bc_coef and demonstrations of one class, the update raises that class's probability even where the
    advantages say nothing (all zero)."""
    import copy

    _, obs, agent0 = setting
    agent = copy.deepcopy(agent0)
    o = torch.as_tensor(obs)
    n, target = len(o), 5
    with torch.no_grad():
        before = torch.softmax(agent.actor(o), -1)[:, target]
        old = torch.log_softmax(agent.actor(o), -1)[:, 0]
    batch = rollout.Batch(o, torch.zeros(n, 10), old, torch.zeros(n), torch.zeros(n), torch.zeros(n),
                          choices=torch.zeros(n, dtype=torch.int64))
    p = PPOParams(update_epochs=4, num_minibatches=1, learning_rate=1e-3, bc_coef=1.0, bc_batch=32,
                  matmul_precision="highest")
    demos = (o, torch.full((n,), target))
    stats = ppo_update(agent, ActorCriticAdam(agent, p.learning_rate), p, batch, np.random.default_rng(0),
                       demos=demos)
    with torch.no_grad():
        after = torch.softmax(agent.actor(o), -1)[:, target]
    assert (after > before).all() and np.isfinite(stats["bc_loss"])


def test_ppo_fine_tunes_a_dagger_classifier_end_to_end(tmp_path):
    """collect -> bc -> dagger -> ppo -> eval with the candidates heads and a tiny budget: the PPO policy is a
    classifier (its file records the head), trained with the BC term on the DAgger data set's classes, and the
    eval drives it."""
    import pandas as pd

    from agents.policy import load_policy
    from pwl.app.pipeline.run import main

    out = tmp_path / "run"
    sets = ["stages=[collect,bc,dagger,ppo,eval]", "train.collect.steps=300", "train.bc.samples=3000",
            "train.bc.eval_every=3000", "train.bc.eval_episodes=0", "train.dagger.rounds=1", "train.dagger.steps=200",
            "train.dagger.samples=2000", "train.bc.head.kind=candidates", "train.dagger.head.kind=candidates",
            "train.ppo.total_steps=600", "train.ppo.num_envs=2", "train.ppo.num_steps=150",
            "train.ppo.critic_warmup=1", "train.ppo.snapshot_every=0", "train.ppo.select=null",
            "train.ppo.progress_bar=false", "train.ppo.vector=sync",
            "eval.episodes=1", "eval.video=false", f"output={out}"]
    assert main([str(NUDGE_RANDOM), *[a for s in sets for a in ("--set", s)]]) == 0
    actor, blob = load_policy(out / "policy.pt")
    assert isinstance(actor, CandidateActor) and blob["algo"] == "ppo"
    train = pd.read_csv(out / "train.csv")
    assert len(train) >= 2 and train["bc_loss"].iloc[-1] > 0 and train["log_std"].isna().all()
    assert len((out / "episodes.csv").read_text().splitlines()) == 2


def test_nudge_random_classify_ppo_is_the_classifier_recipe_with_nudge_randoms_ppo_stage():
    """assets/experiments/nudge_random_classify_ppo.yaml: nudge_random_classify.yaml's collect, bc and dagger,
    nudge_random.yaml's ppo stage (but its log-std), the ppo agent; every other key the same."""
    from pwl.app.pipeline.config import load_experiment

    root = NUDGE_RANDOM.parent
    new, cls, reg = (load_experiment(root / f"{n}.yaml").model_dump()
                     for n in ("nudge_random_classify_ppo", "nudge_random_classify", "nudge_random"))
    assert new["stages"] == ["collect", "bc", "dagger", "ppo", "eval"] and new["agent"]["name"] == "ppo"
    reg["train"]["ppo"].pop("log_std_init")  # a Normal's: a classifier's spread is its softmax
    assert new["train"]["ppo"] == reg["train"]["ppo"]
    for d in (new, cls):
        for key in ("name", "output", "stages", "agent"):
            d.pop(key)
        d["train"].pop("ppo", None)
    assert new == cls


def test_a_classifier_run_stopped_and_resumed_ends_as_the_uninterrupted_one(tmp_path, setting):
    """A crash after an update, then train.ppo.resume: the episodes in progress replay from the journal (env
    actions; the classes are the rollout's own) and policy.pt is the uninterrupted run's byte for byte."""
    from functools import partial

    from agents import ppo
    from agents.policy import save_policy
    from pwl.app.pipeline.config import load_experiment
    from pwl.app.pipeline.stages import RunContext
    from pwl.app.pipeline.workers import build_worker_env

    spec, _, agent = setting
    save_policy(tmp_path / "cls.pt", agent.actor, spec, "bc")

    def run(out, on_update=None, resume=False):
        exp = load_experiment(NUDGE_RANDOM, [
            f"output={out}", "stages=[ppo]", f"agent.init={tmp_path / 'cls.pt'}", "train.ppo.bc_coef=0",
            "train.ppo.total_steps=400", "train.ppo.num_envs=2", "train.ppo.num_steps=50", "train.ppo.critic_warmup=0",
            "train.ppo.snapshot_every=0", "train.ppo.select=null", "train.ppo.checkpoint_every=1",
            "train.ppo.vector=sync", "train.ppo.progress_bar=false", f"train.ppo.resume={str(resume).lower()}"])
        fns = [partial(build_worker_env, exp.env_config()) for _ in range(2)]
        return ppo.train(exp, RunContext(out_dir=out), env_fns=fns, on_update=on_update)

    import shutil

    out = tmp_path / "run"
    want = run(out).read_bytes()
    shutil.rmtree(out)

    def crash(update, _agent):
        if update == 2:
            raise RuntimeError("crash")

    with pytest.raises(RuntimeError, match="crash"):
        run(out, crash)
    assert ppo.load_checkpoint(out / ppo.CHECKPOINT_NAME)["update"] == 1
    assert run(out, resume=True).read_bytes() == want
