# Racing among others (issue 23), the classic baseline: one opponent car per episode on skir, 3-8 m ahead
# of the ego at 0.5-0.7x its speed, driving the raceline with its own Pure Pursuit (envs/opponents.py).
# The lattice planner (agents/lattice.py, motion: true) sees only the lidar, the horizon path and its own
# speed: it tracks the lidar clusters across scans (agents/tracking.py), plans against where a moving
# one will be, and decides its speed too (env.action: offsets_speed): overtake, or follow where no lane
# is free. episodes.csv counts overtakes, opponents caught, opponent collisions (docs/overtaking.md).
# python -m pwl.run assets/experiments/overtake_lattice.yaml [--set opponents.count=2]
#   [--set opponents.behaviour=block] [--set opponents.count=0]  (the same episodes without the opponent)
name: overtake_lattice
seed: 0
stages: [eval]
track:
  map: ../tracks/skir/skir_map.yaml
  raceline: ../tracks/skir/skir_raceline.csv
opponents:
  count: 1
  speed: {ratio: [0.5, 0.7]}
  gap_m: [3.0, 8.0]
  behaviour: line
env:
  predict_time: 2.0
  observation: [lidar, horizon_path, ego_speed]
  action: offsets_speed
  reward: {survival: 100.0, offset_l2: 1.0, offset_l1: 1.0, collision: 1000.0}
controller:
  name: pure_pursuit
  lookahead: 0.6  # 0.8 cuts skir's hairpins beside a car being passed (docs/overtaking.md)
agent:
  name: lattice
  motion: true
  wall_margin_m: 0.12
  pass_max_turn_rad: 1.2  # no pass started while the horizon path turns more than this (follow through hairpins)
eval:
  episodes: 100
  video: true
  video_episodes: 1
  frames: 4
