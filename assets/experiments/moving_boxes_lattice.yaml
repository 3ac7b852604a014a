# Boxes that cross the track (issue 23): 2 random boxes on skir moving from wall to wall and back at
# 0.3-0.6 m/s, no opponent. The lattice planner (agents/lattice.py, motion: true) tracks them in the lidar,
# plans against where they will be, and decides its speed (env.action: offsets_speed). A crossing box may
# turn at a wall: lateral_spread_mps widens a mover's lateral extent by 0.2 m/s x the time until the car
# meets it (0.2 chosen on tuning seeds; without it the box closes the gap the car passes through).
# Measured: docs/overtaking.md.  python -m pwl.run assets/experiments/moving_boxes_lattice.yaml
name: moving_boxes_lattice
seed: 0
stages: [eval]
track:
  map: ../tracks/skir/skir_map.yaml
  raceline: ../tracks/skir/skir_raceline.csv
obstacles:
  layout: random
  count: 2
  motion: {kind: across, speed: [0.3, 0.6]}
env:
  predict_time: 2.0
  observation: [lidar, horizon_path, ego_speed]
  action: offsets_speed
  reward: {survival: 100.0, offset_l2: 1.0, offset_l1: 1.0, collision: 1000.0}
controller:
  name: pure_pursuit
agent:
  name: lattice
  motion: true
  wall_margin_m: 0.12
  lateral_spread_mps: 0.2
eval:
  episodes: 100
  video: true
  video_episodes: 1
  frames: 4
