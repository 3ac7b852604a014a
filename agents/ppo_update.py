"""The PPO update: CleanRL's minibatch epochs on the clipped surrogate and clipped value loss.

The update's matrix products run at `train.ppo.matmul_precision`:
- `bfloat16` (`auto`'s choice where the CPU multiplies bfloat16 natively: AMX or AVX-512-BF16):
  the hidden layers under torch's CPU autocast (bfloat16 products and activations, float32 sums),
  the ObsNorm and the output layers (mean offsets, value) in float32. One minibatch step of the two
  4 x 256 networks runs ~1.6x faster than float32 on an EPYC (AVX-512-BF16) and a Xeon (AMX);
- `highest` / `high` / `medium`: every product in float32 at torch's `set_float32_matmul_precision`
  (`medium` lets oneDNN round the operands to bfloat16; it converts them on every call, so on a CPU
  without AMX it gains little). `auto` on a CPU without bfloat16 arithmetic is `highest`.
Elsewhere (rollout, eval) everything stays float32.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
from concurrent import futures
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from agents.networks import adam
from agents.rollout import Batch

if TYPE_CHECKING:
    from agents.ppo import ActorCritic, PPOParams


def bf16_supported() -> bool:
    """Whether oneDNN multiplies bfloat16 natively on this CPU (elsewhere it emulates it, slower than float32)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # pragma: no cover  (a torch build without oneDNN)
        return False


def resolve_precision(level: str) -> str:
    """`train.ppo.matmul_precision` as run: `auto` -> `bfloat16` where the CPU has it, else `highest`."""
    if level == "auto":
        return "bfloat16" if bf16_supported() else "highest"
    return level


def _dist(agent: ActorCritic, obs: torch.Tensor, bf16: bool) -> torch.distributions.Normal:
    mean = agent.actor(obs, bf16=bf16)  # (no argument checks: they cost more than the distribution's arithmetic)
    return torch.distributions.Normal(mean, agent.actor.log_std.expand_as(mean).exp(), validate_args=False)


def _logprob_entropy(agent: ActorCritic, obs: torch.Tensor, batch: Batch, mb: torch.Tensor | None,
                     bf16: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """The log-probs of the rollout's actions on rows `mb` (all with None) and the policy's entropies there:
    a Normal over the offsets (summed over them), or for a classifier (agents/candidates.py) the softmax over
    its classes at the classes drawn (`batch.choices`)."""
    rows = slice(None) if mb is None else mb
    if agent.categorical:
        logp = torch.log_softmax(agent.logits(obs, bf16=bf16), dim=-1)
        return logp.gather(-1, batch.choices[rows].unsqueeze(-1)).squeeze(-1), -(logp.exp() * logp).sum(-1)
    dist = _dist(agent, obs, bf16)
    return dist.log_prob(batch.actions[rows]).sum(-1), dist.entropy().sum(-1)


def _bc_loss(agent: ActorCritic, demo: tuple[torch.Tensor, torch.Tensor], bf16: bool) -> torch.Tensor:
    """The BC term on demonstrations: L1 of the mean offsets to the expert's, or for a classifier the
    cross-entropy to the expert's classes (agents/candidates.py, as its BC stage)."""
    out = agent.actor(demo[0], bf16=bf16)
    if agent.categorical:
        return nn.functional.cross_entropy(out, demo[1])
    return nn.functional.l1_loss(out, demo[1])


@contextlib.contextmanager
def matmul_precision(level: str):
    """torch's float32 matmul precision set to `level` inside the block, restored after."""
    before = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision(level)
    try:
        yield
    finally:
        torch.set_float32_matmul_precision(before)


def mean_of_numbers(xs) -> float:
    """The mean of the entries that are numbers (None and NaN skipped); NaN if there are none."""
    xs = [float(x) for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return float(np.mean(xs)) if xs else math.nan


def _actor_loss(agent: ActorCritic, p: PPOParams, batch: Batch, mb: torch.Tensor, obs: torch.Tensor, backward: bool,
                demo: tuple[torch.Tensor, torch.Tensor] | None = None, bf16: bool = False) -> tuple:
    """Clipped surrogate (paper eq. 6) on minibatch `mb` (`obs` = batch.obs[mb]) - entropy bonus
    (+ bc_coef x the BC term on `demo`, `_bc_loss`); backward if asked.

    eq. 6: alpha_{k+1} = argmax_alpha E[min(rho A, clip(rho, 1 - eps, 1 + eps) A)], rho =
    pi_alpha(a|s) / pi_alpha_k(a|s) (the paper's g is the clipped term); minimised here as its
    negative over the minibatch, with the advantages A from GAE."""
    newlogprob, entropy = _logprob_entropy(agent, obs, batch, mb, bf16)
    logratio = newlogprob - batch.logprobs[mb]
    ratio = logratio.exp()
    with torch.no_grad():
        kl = float(((ratio - 1) - logratio).mean())  # the k3 estimator (CleanRL)
        clipfrac = float(((ratio - 1.0).abs() > p.clip_coef).float().mean())
    mb_adv = batch.advantages[mb]
    if p.norm_adv and len(mb) > 1:
        mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
    pg_loss = torch.max(-mb_adv * ratio, -mb_adv * torch.clamp(ratio, 1 - p.clip_coef, 1 + p.clip_coef)).mean()
    entropy_loss = entropy.mean()
    bc_loss = _bc_loss(agent, demo, bf16) if demo is not None else None
    if backward:
        loss = p.pg_coef * pg_loss - p.ent_coef * entropy_loss
        (loss + p.bc_coef * bc_loss if bc_loss is not None else loss).backward()
    return pg_loss.item(), entropy_loss.item(), kl, clipfrac, math.nan if bc_loss is None else bc_loss.item()


def _critic_loss(agent: ActorCritic, p: PPOParams, batch: Batch, mb: torch.Tensor, obs: torch.Tensor,
                 bf16: bool = False) -> float:
    """Clipped value loss on minibatch `mb` (`obs` = batch.obs[mb]), backward (x vf_coef)."""
    newvalue = agent.critic(obs, bf16=bf16)
    returns, old_values = batch.returns[mb], batch.values[mb]
    if p.clip_vloss:
        v_unclipped = (newvalue - returns) ** 2
        v_clipped = old_values + torch.clamp(newvalue - old_values, -p.clip_coef, p.clip_coef)
        v_loss = 0.5 * torch.max(v_unclipped, (v_clipped - returns) ** 2).mean()
    else:
        v_loss = 0.5 * ((newvalue - returns) ** 2).mean()
    (v_loss * p.vf_coef).backward()
    return v_loss.item()


def ppo_update(agent: ActorCritic, optimizer: ActorCriticAdam, p: PPOParams, batch: Batch,
               shuffler: np.random.Generator, critic_only: bool = False,
               pool: ThreadPoolExecutor | None = None,
               demos: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict:
    """`update_epochs` passes of minibatch SGD on the clipped PPO objective (value loss only in warm-up).

    Actor and critic share no weights, so the gradient of pg - ent_coef H + vf_coef V is that of the
    actor's terms in the actor and of the value term in the critic: the two backward passes and Adam
    steps are done apart, the critic's in `pool`'s thread if given (torch releases the GIL: two
    cores), with the clip to one global norm as CleanRL's joint loss; + the BC term on `demos` if
    p.bc_coef > 0.
    """
    level = resolve_precision(p.matmul_precision)
    bf16 = level == "bfloat16"
    with matmul_precision("highest" if bf16 else level):
        if level != "highest" and not critic_only:
            batch = _relabel(agent, batch, bf16)
        return _epochs(agent, optimizer, p, batch, shuffler, critic_only, pool, demos, bf16)


def _relabel(agent: ActorCritic, batch: Batch, bf16: bool) -> Batch:
    """The rollout's log-probs again at the update's precision: in bfloat16 GEMMs the unchanged
    policy's log-ratio is not 0 but noise (std ~0.06 at log-std -2.3, measured on a nudging data
    set), which would read as policy change in the clip and the KL."""
    with torch.no_grad():
        logprobs, _ = _logprob_entropy(agent, batch.obs, batch, None, bf16)
    return dataclasses.replace(batch, logprobs=logprobs)


def _epochs(agent: ActorCritic, optimizer: ActorCriticAdam, p: PPOParams, batch: Batch,
            shuffler: np.random.Generator, critic_only: bool, pool: ThreadPoolExecutor | None,
            demos: tuple[torch.Tensor, torch.Tensor] | None, bf16: bool = False) -> dict:
    """The minibatch epochs of `ppo_update` (early stop above target_kl); the mean losses.

    A minibatch step is CleanRL's: the gradients of both networks clipped to one global norm, one
    Adam step. Each network's half (its gradients and their norm, then its share of the clip and its
    Adam step) runs in its own thread when `pool` is given, the critic's in the pool; the two meet
    once, for the global norm. Serial (no pool) does the same operations in the main thread."""
    n = len(batch)
    mb_size = max(1, n // p.num_minibatches)
    pg_losses, v_losses, entropies, kls, clipfracs, bc_losses = [], [], [], [], [], []
    use_demos = demos is not None and p.bc_coef > 0 and not critic_only

    def run(fn, *args):  # fn(*args) in the critic's thread if there is one; .result() gives its value
        return pool.submit(fn, *args) if pool is not None else _Done(fn(*args))

    for epoch in range(p.update_epochs):
        order = shuffler.permutation(n)
        for start in range(0, n - mb_size + 1, mb_size):
            mb = torch.as_tensor(order[start:start + mb_size])
            obs = batch.obs[mb]
            critic = run(_critic_gradients, agent, p, batch, mb, obs, bf16)
            try:
                pick = torch.as_tensor(shuffler.integers(len(demos[0]), size=p.bc_batch)) if use_demos else None
                demo = (demos[0][pick], demos[1][pick]) if use_demos else None
                agent.actor.zero_grad(set_to_none=True)
                pg_loss, entropy, kl, clipfrac, bc_loss = _actor_loss(agent, p, batch, mb, obs, not critic_only,
                                                                         demo, bf16)
                actor_norm = nn.utils.get_total_norm([q.grad for q in agent.actor.parameters() if q.grad is not None])
                v_loss, critic_norm = critic.result()
                total_norm = torch.linalg.vector_norm(torch.stack([actor_norm, critic_norm]))
                if not torch.isfinite(total_norm):  # a step would turn every weight and Adam moment into NaN
                    raise FloatingPointError(f"ppo: the gradients are not finite (epoch {epoch}, minibatch at "
                                             f"{start}): the losses diverged; try a lower train.ppo.learning_rate")
                critic = run(_clip_and_step, agent.critic, optimizer.critic, p.max_grad_norm, total_norm)
                if not critic_only:  # in warm-up the actor has no gradients: its weights and moments stay
                    _clip_and_step(agent.actor, optimizer.actor, p.max_grad_norm, total_norm)
            finally:  # the critic's thread is done with the networks before anything else touches them
                if pool is not None:
                    futures.wait([critic])
            critic.result()
            pg_losses.append(pg_loss)
            v_losses.append(v_loss)
            entropies.append(entropy)
            kls.append(kl)
            clipfracs.append(clipfrac)
            bc_losses.append(bc_loss)
        if p.target_kl is not None and not critic_only and np.mean(kls[-max(1, n // mb_size):]) > p.target_kl:
            break
    columns = {"policy_loss": pg_losses, "value_loss": v_losses, "entropy": entropies, "approx_kl": kls,
               "clipfrac": clipfracs, "bc_loss": bc_losses}
    return {name: mean_of_numbers(values) for name, values in columns.items()}


def _critic_gradients(agent: ActorCritic, p: PPOParams, batch: Batch, mb: torch.Tensor, obs: torch.Tensor,
                      bf16: bool) -> tuple[float, torch.Tensor]:
    """The critic's half of a minibatch step, before the clip: (value loss, its gradients' norm)."""
    agent.critic.zero_grad(set_to_none=True)
    v_loss = _critic_loss(agent, p, batch, mb, obs, bf16)
    return v_loss, nn.utils.get_total_norm([q.grad for q in agent.critic.parameters() if q.grad is not None])


def _clip_and_step(net: nn.Module, optimizer: torch.optim.Optimizer, max_norm: float, total_norm: torch.Tensor,
                   ) -> None:
    """A network's gradients scaled by min(1, max_norm / total_norm) (torch's clip_grad_norm_ with the
    global norm), then its Adam step."""
    nn.utils.clip_grads_with_norm_(net.parameters(), max_norm, total_norm)
    optimizer.step()


class _Done:
    """A computed value with a Future's `result()` (the serial update)."""

    def __init__(self, value):
        self.value = value

    def result(self):
        return self.value


class ActorCriticAdam:
    """Adam on an ActorCritic as two fused torch Adams, the actor's and the critic's, so that each
    network's step runs in the thread that computed its gradients (`_epochs`): the same arithmetic as
    one Adam over all parameters (Adam is elementwise, the clip uses the global norm). Its state dict
    is that one Adam's (actor then critic parameters, one group): checkpoints of either kind load."""

    def __init__(self, agent: ActorCritic, lr: float, eps: float = 1e-5):
        self.actor = adam(agent.actor.parameters(), lr, eps=eps)
        self.critic = adam(agent.critic.parameters(), lr, eps=eps)

    @property
    def param_groups(self) -> list[dict]:
        return self.actor.param_groups + self.critic.param_groups

    def state_dict(self) -> dict:
        a, c = self.actor.state_dict(), self.critic.state_dict()
        k = len(a["param_groups"][0]["params"])
        group = {**a["param_groups"][0], "params": list(range(k + len(c["param_groups"][0]["params"])))}
        return {"state": {**a["state"], **{k + i: v for i, v in c["state"].items()}}, "param_groups": [group]}

    def load_state_dict(self, state: dict) -> None:
        (group,) = state["param_groups"]
        k, ids = len(self.actor.param_groups[0]["params"]), group["params"]
        for opt, part in ((self.actor, ids[:k]), (self.critic, ids[k:])):
            opt.load_state_dict({"state": {i: state["state"][i] for i in part if i in state["state"]},
                                 "param_groups": [{**group, "params": part}]})
            for g in opt.param_groups:  # an older checkpoint's unfused Adam continues fused (the same update)
                g["fused"], g["foreach"] = True, None
