"""PPO's update (agents/ppo_update.py): the BC term, the numpy rollout policy, precision, threads, the
Adam state, non-finite gradients."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import agents.ppo as ppo
import agents.rollout as rollout
from agents.ppo_update import ActorCriticAdam

from ppo_toys import TOY_SPEC

torch.set_num_threads(1)


def _zero_advantage_batch(n: int, obs_dim: int, act_dim: int) -> rollout.Batch:
    """A rollout whose advantages are all zero: the clipped surrogate has no gradient."""
    g = torch.Generator().manual_seed(3)
    obs, actions = torch.randn(n, obs_dim, generator=g), torch.randn(n, act_dim, generator=g)
    zeros = torch.zeros(n)
    return rollout.Batch(obs, actions, torch.full((n,), -1.0), zeros, zeros, zeros)


@pytest.mark.parametrize("bc_coef", [0.0, 1.0])
def test_bc_term_pulls_the_actor_to_the_expert_and_only_when_asked(bc_coef):
    """With zero advantages only the BC term moves the actor: bc_coef 0 leaves it exactly where it was,
    bc_coef 1 lowers the L1 to the expert's labels (here the closed-form target 0.3 for every offset)."""
    torch.manual_seed(0)
    p = ppo.PPOParams(update_epochs=20, num_minibatches=2, learning_rate=1e-3, bc_coef=bc_coef, bc_batch=64,
                      norm_adv=False)
    agent, _ = ppo.build_agent(3, 2, p, None, TOY_SPEC)
    demo_obs = torch.randn(500, 3, generator=torch.Generator().manual_seed(1))
    demos = (demo_obs, torch.full((500, 2), 0.3))
    before = {k: v.clone() for k, v in agent.actor.state_dict().items()}
    with torch.no_grad():
        l1_before = float((agent.actor(demo_obs) - 0.3).abs().mean())
    opt = ActorCriticAdam(agent, p.learning_rate)
    stats = ppo.ppo_update(agent, opt, p, _zero_advantage_batch(64, 3, 2), np.random.default_rng(0), demos=demos)
    with torch.no_grad():
        l1_after = float((agent.actor(demo_obs) - 0.3).abs().mean())
    if bc_coef == 0:
        assert all(torch.equal(before[k], v) for k, v in agent.actor.state_dict().items())
        assert np.isnan(stats["bc_loss"])
    else:
        assert l1_after < 0.5 * l1_before
        assert stats["bc_loss"] > 0


@pytest.mark.parametrize("pg_coef", [0.0, 1.0])
def test_pg_coef_zero_leaves_the_actor_to_the_bc_term(pg_coef):
    """`pg_coef` scales the clipped surrogate: with 0 and no BC term a rollout with non-zero advantages leaves the
    actor exactly where it was (only the critic learns); with 1 (the default) the same update moves it."""
    torch.manual_seed(0)
    p = ppo.PPOParams(update_epochs=2, num_minibatches=2, learning_rate=1e-3, pg_coef=pg_coef,
                      matmul_precision="highest")
    agent, _ = ppo.build_agent(12, 4, p, None, TOY_SPEC)
    batch = _random_batch(256, 12, 4, agent)
    actor, critic = ({k: v.clone() for k, v in net.state_dict().items()} for net in (agent.actor, agent.critic))
    ppo.ppo_update(agent, ActorCriticAdam(agent, p.learning_rate), p, batch, np.random.default_rng(0))
    assert not all(torch.equal(critic[k], v) for k, v in agent.critic.state_dict().items())
    unchanged = all(torch.equal(actor[k], v) for k, v in agent.actor.state_dict().items())
    assert unchanged == (pg_coef == 0.0)


def test_numpy_rollout_policy_gives_torch_normals_numbers():
    """RolloutPolicy (numpy float32) = torch's Normal(actor(obs), exp(log_std)) on the same noise:
    actions, log-probs (and the critic's values in one batch) agree to float32 rounding."""
    torch.manual_seed(0)
    p = ppo.PPOParams(log_std_init=-2.3)
    agent, _ = ppo.build_agent(12, 4, p, None, TOY_SPEC)
    obs = np.random.default_rng(0).normal(size=(8, 12)).astype(np.float32)
    noise = np.random.default_rng(1).normal(size=(8, 4)).astype(np.float32)
    with torch.no_grad():
        dist = agent.dist(torch.as_tensor(obs))
        a_t = dist.loc + dist.scale * torch.as_tensor(noise)
        lp_t = dist.log_prob(a_t).sum(-1)
        v_t = agent.critic(torch.as_tensor(obs))
    a_n, lp_n = ppo.RolloutPolicy(agent).act(obs, noise)
    assert a_n.dtype == np.float32 and a_n.shape == (8, 4) and lp_n.shape == (8,)
    np.testing.assert_allclose(a_n, a_t.numpy(), atol=1e-6)
    np.testing.assert_allclose(lp_n, lp_t.numpy(), rtol=1e-5, atol=1e-4)
    values = ppo.rollout_values(agent, torch.as_tensor(obs).reshape(2, 4, 12))
    assert values.shape == (2, 4) and values.dtype == np.float64
    np.testing.assert_allclose(values.reshape(-1), v_t.numpy(), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("precision", ["highest", "medium", "bfloat16"])
def test_update_precision_is_scoped_and_an_unchanged_policy_reads_as_unchanged(precision):
    """ppo_update runs at train.ppo.matmul_precision and restores torch's setting after; below
    `highest` the rollout's log-probs are recomputed first, so the first minibatch of an unchanged
    policy has ratio 1 (KL estimate ~0) whatever the GEMMs' rounding."""
    torch.manual_seed(0)
    p = ppo.PPOParams(update_epochs=1, num_minibatches=1, learning_rate=1e-12, matmul_precision=precision,
                      log_std_init=-2.3)
    agent, _ = ppo.build_agent(12, 4, p, None, TOY_SPEC)
    obs = torch.randn(256, 12, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        dist = agent.dist(obs)
        actions = dist.sample()
        logprobs = dist.log_prob(actions).sum(-1)  # at the default (highest) precision
    zeros = torch.zeros(256)
    batch = rollout.Batch(obs, actions, logprobs, torch.randn(256), zeros, zeros)
    before = torch.get_float32_matmul_precision()
    stats = ppo.ppo_update(agent, ActorCriticAdam(agent, 1e-12), p, batch, np.random.default_rng(0))
    assert torch.get_float32_matmul_precision() == before
    assert abs(stats["approx_kl"]) < 1e-6 and stats["clipfrac"] == 0.0


def test_bfloat16_forward_rounds_only_the_hidden_features():
    """`module(obs, bf16=True)`: the actor's mean and the critic's value within bfloat16's rounding of
    the hidden features (~1e-2 relative) of the float32 pass, in float32 and the same shapes; `auto`
    is bfloat16 exactly where oneDNN has native bfloat16."""
    from agents.ppo_update import bf16_supported, resolve_precision

    torch.manual_seed(0)
    agent, _ = ppo.build_agent(12, 4, ppo.PPOParams(), None, TOY_SPEC)
    obs = torch.randn(64, 12)
    with torch.no_grad():
        for module in (agent.actor, agent.critic):
            want, got = module(obs), module(obs, bf16=True)
            assert got.dtype == torch.float32 and got.shape == want.shape
            scale = float(want.abs().max())
            assert float((got - want).abs().max()) < 0.05 * scale and not torch.equal(got, want)
            assert torch.equal(module(obs, bf16=False), want)
    assert resolve_precision("auto") == ("bfloat16" if bf16_supported() else "highest")
    assert resolve_precision("medium") == "medium"


def _cleanrl_step(agent, opt, p: ppo.PPOParams, batch: rollout.Batch) -> None:
    """One minibatch step as CleanRL writes it: the joint loss, clip_grad_norm_ over all parameters,
    one Adam over all parameters (the reference for the update's split halves)."""
    mean = agent.actor(batch.obs)
    dist = torch.distributions.Normal(mean, agent.actor.log_std.expand_as(mean).exp())
    ratio = (dist.log_prob(batch.actions).sum(-1) - batch.logprobs).exp()
    adv = (batch.advantages - batch.advantages.mean()) / (batch.advantages.std() + 1e-8)
    pg = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1 - p.clip_coef, 1 + p.clip_coef)).mean()
    value = agent.critic(batch.obs)
    v_clipped = batch.values + torch.clamp(value - batch.values, -p.clip_coef, p.clip_coef)
    v_loss = 0.5 * torch.max((value - batch.returns) ** 2, (v_clipped - batch.returns) ** 2).mean()
    opt.zero_grad()
    (pg - p.ent_coef * dist.entropy().sum(-1).mean() + p.vf_coef * v_loss).backward()
    torch.nn.utils.clip_grad_norm_(agent.parameters(), p.max_grad_norm)
    opt.step()


def _random_batch(n: int, obs_dim: int, act_dim: int, agent) -> rollout.Batch:
    g = torch.Generator().manual_seed(5)
    obs, actions = torch.randn(n, obs_dim, generator=g), 0.3 * torch.randn(n, act_dim, generator=g)
    with torch.no_grad():
        logprobs = agent.dist(obs).log_prob(actions).sum(-1) + 0.1 * torch.randn(n, generator=g)
    return rollout.Batch(obs, actions, logprobs, torch.randn(n, generator=g), torch.randn(n, generator=g),
                         torch.randn(n, generator=g))


@pytest.mark.parametrize("max_grad_norm", [0.05, 100.0])  # the clip active / inactive
def test_update_in_two_threads_is_cleanrls_joint_step(max_grad_norm):
    """A minibatch step with each network's gradients, clip share and Adam step in its own thread
    (ActorCriticAdam) moves every weight as CleanRL's joint loss + global clip + one Adam does (to
    float32 rounding); serial and two-thread updates agree bit for bit."""
    from concurrent.futures import ThreadPoolExecutor

    p = ppo.PPOParams(update_epochs=1, num_minibatches=1, max_grad_norm=max_grad_norm, ent_coef=0.01,
                      learning_rate=1e-3, matmul_precision="highest")  # float32 as CleanRL (auto: bf16 where the CPU has it)
    torch.manual_seed(0)
    agent, _ = ppo.build_agent(12, 4, p, None, TOY_SPEC)
    batch = _random_batch(256, 12, 4, agent)
    reference = {k: v.clone() for k, v in agent.state_dict().items()}
    runs = []
    for pool in (None, ThreadPoolExecutor(1)):
        agent.load_state_dict(reference)
        opt = ActorCriticAdam(agent, p.learning_rate)
        for _ in range(3):
            ppo.ppo_update(agent, opt, p, batch, np.random.default_rng(0), pool=pool)
        runs.append({k: v.clone() for k, v in agent.state_dict().items()})
    agent.load_state_dict(reference)
    opt = torch.optim.Adam(agent.parameters(), lr=p.learning_rate, eps=1e-5)
    for _ in range(3):
        _cleanrl_step(agent, opt, p, batch)
    moved = max(float((agent.state_dict()[k] - reference[k]).abs().max()) for k in reference)
    assert moved > 1e-4  # the steps did move the weights
    for k, v in agent.state_dict().items():
        assert torch.equal(runs[0][k], runs[1][k]), k
        torch.testing.assert_close(runs[0][k], v, rtol=1e-5, atol=1e-3 * moved)  # Adam: |step| <= lr


def test_actor_critic_adam_saves_and_loads_one_adams_state():
    """ActorCriticAdam's state dict is a single torch Adam's over actor then critic parameters: after
    the same steps the two hold the same moments, and either one's state continues in the other."""
    p = ppo.PPOParams()
    torch.manual_seed(0)
    agent, _ = ppo.build_agent(6, 2, p, None, TOY_SPEC)
    pair = ActorCriticAdam(agent, 1e-3)
    single = torch.optim.Adam(agent.parameters(), lr=1e-3, eps=1e-5, fused=True)
    start = {k: v.clone() for k, v in agent.state_dict().items()}
    for opt in (pair, single):  # the same step from the same weights
        agent.load_state_dict(start)
        agent.zero_grad()
        (agent.actor(torch.ones(3, 6)).sum() + agent.critic(torch.ones(3, 6)).sum()).backward()
        opt.step() if opt is single else (pair.actor.step(), pair.critic.step())
    a, b = pair.state_dict(), single.state_dict()
    assert a["param_groups"][0]["params"] == b["param_groups"][0]["params"] == list(range(len(list(agent.parameters()))))
    assert a["state"].keys() == b["state"].keys()
    for i, st in b["state"].items():
        for key in ("step", "exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(a["state"][i][key], st[key], rtol=0, atol=0)
    fresh = ActorCriticAdam(agent, 1e-3)
    unfused = {**b, "param_groups": [{**b["param_groups"][0], "fused": None}]}  # a checkpoint written before the fused Adam
    fresh.load_state_dict(unfused)  # an older checkpoint's single Adam
    assert all(g["fused"] for g in fresh.param_groups)  # continues with the fused kernel
    for i, st in fresh.state_dict()["state"].items():
        assert torch.equal(st["exp_avg_sq"], b["state"][i]["exp_avg_sq"])
    single.load_state_dict(pair.state_dict())
    assert all(torch.equal(single.state_dict()["state"][i]["exp_avg"], a["state"][i]["exp_avg"]) for i in a["state"])


def test_bench_reports_ppo_against_the_env_of_the_same_minute():
    """`pwl.bench`'s PPO keys (a public contract): the ratio is ppo_sps over the mean of the env
    windows measured just before and just after the PPO run, and the split adds up to the rollout."""
    from pwl.app.bench.bench import bench_ppo_vs_env

    res = bench_ppo_vs_env(seconds=0.3, updates=1)
    before, after = res["env_steps_per_s_nudging_before_after"]
    assert before > 0 and after > 0
    assert res["env_steps_per_s_nudging"] == pytest.approx(0.5 * (before + after))
    assert res["ppo_sps_ratio"] == pytest.approx(res["ppo_sps"] / res["env_steps_per_s_nudging"])
    assert set(res["ppo_update_split_s"]) == {"env_step", "inference_and_storage", "gae_and_update"}
    assert all(v >= 0 for v in res["ppo_update_split_s"].values())
    assert "BatchedVectorEnv" in res["ppo_vector_env"] or "SyncVectorEnv" in res["ppo_vector_env"]


@pytest.mark.parametrize("threads", [False, True])
def test_non_finite_gradients_stop_the_update_before_any_step(threads):
    """A diverged loss (here NaN advantages) raises FloatingPointError before the step: no weight and
    no Adam moment becomes NaN (the critic's thread is waited for)."""
    from concurrent.futures import ThreadPoolExecutor

    p = ppo.PPOParams(update_epochs=1, num_minibatches=1)
    torch.manual_seed(0)
    agent, _ = ppo.build_agent(12, 4, p, None, TOY_SPEC)
    batch = _random_batch(64, 12, 4, agent)
    batch.advantages[3] = float("nan")
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    opt = ActorCriticAdam(agent, 1e-3)
    with pytest.raises(FloatingPointError, match="not finite"):
        ppo.ppo_update(agent, opt, p, batch, np.random.default_rng(0), pool=ThreadPoolExecutor(1) if threads else None)
    assert all(torch.equal(before[k], v) for k, v in agent.state_dict().items())
    assert not opt.state_dict()["state"]
