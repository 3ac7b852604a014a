"""Learning: networks, Behavioral Cloning, PPO and checkpoints; importing registers the agents."""
from agents import zero  # noqa: F401
