"""Simulation: tracks, pymunk world, vehicle model, lidar and the gymnasium env."""
