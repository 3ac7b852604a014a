"""Learning: networks, Behavioral Cloning, PPO and checkpoints; importing registers the agents."""
from agents import guarded, lattice, policy, zero  # noqa: F401
