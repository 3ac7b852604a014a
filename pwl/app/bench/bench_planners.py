"""Per-planning-step cost of the planners (part of `python -m pwl.bench`): the lattice planner
(agents/lattice.py; `lattice_closed_loop_plan_us` with its closed-loop check) and the learned policy (the 4 x 256 tanh actor) on one observation each, the
way the agents run them (the policy through agents.networks.NumpyMLP, as PolicyAgent.act; the
torch forward pass of the same actor is reported as `policy_act_torch_us`), and the policy with the
candidates head (agents/candidates.py: its logits, the argmax, that candidate's offsets from the
observation) through the agent that evaluates it (`policy_candidates_act_us`, BCAgent on a saved
policy.pt); the lattice with motion tracking (`lattice_motion_plan_us`, the teacher among movers) and the
observation component moving_objects (`moving_objects_us`, what a student among movers adds per step).

Observations are recorded from one lattice-driven lap of skir with 3 random boxes and the
nudging observation `[lidar, horizon_path]` (predict_time 2 s), so both planners see the same
inputs as in nudge_random.yaml. Single-threaded (torch 1 thread), like an env worker.
"""
from __future__ import annotations

import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from agents.lattice import LatticeAgent
from agents.candidates import CandidateActor
from agents.networks import Actor, NumpyMLP
from agents.policy import BCAgent, save_policy
from envs.path_env import PathPlanningEnv
from pwl.app.bench.timing import per_call_us

CLOSED_LOOP = {"closed_loop_checks": 8, "closed_loop_margin_m": 0.15}  # the settings of docs/nudging.md
NUDGE_ENV = {"env": {"predict_time": 2.0, "observation": ["lidar", "horizon_path"]},
             "obstacles": {"layout": "random", "count": 3}}


@contextmanager
def one_torch_thread():
    """torch on one thread inside the block (an env worker's setting), the caller's count restored after."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def record_observations(steps: int = 150, seed: int = 3) -> tuple[list[np.ndarray], dict]:
    env = PathPlanningEnv(NUDGE_ENV)
    agent = LatticeAgent(env.obs_spec, env.action_space.shape[0])
    obs, _ = env.reset(seed=seed)
    seen = []
    for _ in range(steps):
        seen.append(obs)
        obs, _, term, trunc, _ = env.step(agent.act(obs))
        if term or trunc:
            obs, _ = env.reset()
            agent.reset()
    return seen, env.obs_spec


def bench_planners(rounds: int = 5) -> dict:
    """`lattice_plan_us` and `policy_act_us` per planning step, and how many times cheaper the policy is."""
    observations, spec = record_observations()
    lattice = LatticeAgent(spec, spec["horizon"])
    lattice_us = per_call_us(lattice.act, observations, rounds)
    checked = LatticeAgent(spec, spec["horizon"], **CLOSED_LOOP)  # the closed-loop check (agents/closed_loop.py)
    checked_us = per_call_us(checked.act, observations, rounds)
    motion = LatticeAgent(spec, spec["horizon"], motion=True)  # the teacher among movers (agents/tracking.py)
    motion_us = per_call_us(motion.act, observations, rounds)
    objects_us = per_call_us(objects_of(spec), observations, rounds)
    with one_torch_thread():
        actor = Actor(spec["obs_dim"], spec["horizon"]).eval()

        @torch.no_grad()
        def act(obs):
            return actor(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))[0].numpy()

        torch_us = per_call_us(act, observations, rounds)
        policy_us = per_call_us(NumpyMLP(actor), observations, rounds)
        with tempfile.TemporaryDirectory() as tmp:
            save_policy(Path(tmp) / "policy.pt", CandidateActor(spec["obs_dim"], spec).eval(), spec, "bc")
            classifier = BCAgent(spec, spec["horizon"], checkpoint=Path(tmp) / "policy.pt")
        candidates_us = per_call_us(classifier.act, observations, rounds)
    return {"lattice_plan_us": lattice_us, "lattice_candidates": lattice.candidates, "policy_act_us": policy_us,
            "lattice_closed_loop_plan_us": checked_us,
            "policy_act_torch_us": torch_us, "lattice_vs_policy_cost": lattice_us / policy_us,
            "policy_candidates_act_us": candidates_us, "lattice_vs_candidates_cost": lattice_us / candidates_us,
            "lattice_motion_plan_us": motion_us, "moving_objects_us": objects_us}


def objects_of(spec: dict):
    """observation -> the observation component moving_objects of its scan and horizon path (at 2 m/s), as the
    env computes it (pwl/core/perception.py ObjectFeatures, 3 slots)."""
    from agents.lattice import observation_slices
    from pwl.core.perception import ObjectFeatures

    sl = observation_slices(spec)
    feats = ObjectFeatures.of_spec(spec)  # the spec has no moving_objects: the default 3 slots
    return lambda obs: feats(obs[sl["lidar"]], obs[sl["horizon_path"]].reshape(-1, 2), 2.0)


def bench_student(checkpoint: str, rounds: int = 5) -> dict:
    """A trained student (`python -m pwl.bench --student POLICY.pt`): its cost per planning step
    (`student_act_us`), the guarded agent's with it (`guarded_act_us`, agents/guarded.py) and the share of
    steps the guarded agent handed to the lattice (`guarded_fallback_share`), on the observations above,
    beside both lattices'."""
    from agents.guarded import GuardedAgent

    observations, spec = record_observations()
    student = BCAgent(spec, spec["horizon"], checkpoint=Path(checkpoint))
    guarded = GuardedAgent(spec, spec["horizon"], checkpoint=Path(checkpoint))
    out = {"lattice_plan_us": per_call_us(LatticeAgent(spec, spec["horizon"]).act, observations, rounds),
           "lattice_closed_loop_plan_us": per_call_us(LatticeAgent(spec, spec["horizon"], **CLOSED_LOOP).act,
                                                      observations, rounds)}
    with one_torch_thread():
        out["student_act_us"] = per_call_us(student.act, observations, rounds)
        guarded.reset()
        out["guarded_act_us"] = per_call_us(guarded.act, observations, rounds)
    out["guarded_fallback_share"] = guarded.stats["fallbacks"] / max(guarded.stats["steps"], 1)
    return out
