# The classic baseline of issue 9: the lattice planner (agents/lattice.py) alone on random layouts of
# 2-4 boxes on the raceline, re-drawn every episode (passable: a lane of car width + 2 x 0.1 m beside
# every box). It sees only the lidar and the horizon path, like the learned policies of nudge_random.
# python -m pwl.run assets/experiments/lattice_random.yaml [--set obstacles.count=4]
name: lattice_random
seed: 0
stages: [eval]
track:
  map: ../tracks/skir/skir_map.yaml
  raceline: ../tracks/skir/skir_raceline.csv
obstacles:
  layout: random
  count: [2, 4]
env:
  predict_time: 2.0
  observation: [lidar, horizon_path]
  reward: {survival: 100.0, offset_l2: 1.0, offset_l1: 1.0, collision: 1000.0}
controller:
  name: pure_pursuit
agent:
  name: lattice
eval:
  episodes: 50
  video: true
  video_episodes: 1
  frames: 4
