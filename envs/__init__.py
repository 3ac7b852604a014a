"""Simulation: tracks, pymunk world, vehicle model, lidar and the gymnasium env.

Importing `envs` (or `pwl`) registers `pwl/PathPlanning-v0`.
"""
import gymnasium as _gym

ENV_ID = "pwl/PathPlanning-v0"

if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="envs.path_env:PathPlanningEnv")
