# The learned planner among moving boxes as a classifier of the lattice teacher's own choices, with what the
# teacher plans with in the observation (issue 23): moving_boxes.yaml's experiment with
# - `moving_objects` in env.observation (envs/observations.py): the scan's obstacle clusters tracked across
#   planning steps by the teacher's own perception (pwl/core/perception.py), per object its place and velocity
#   in the horizon path's frame, from the scan, the horizon path and the car's speed (no privileged state);
# - train.bc.head / train.dagger.head kind candidates (agents/candidates.py): classes are the teacher's
#   (candidate, speed level) pairs; the regression student takes the conditional median of choices that split
#   (swerve now or later, wait or go) and reacts late. No PPO stage (the imitation alone; PPO fine-tunes a classifier too: nudge_random_classify_ppo.yaml).
# Measured against moving_boxes.yaml on the same episodes: docs/overtaking.md.
# python -m pwl.run assets/experiments/moving_boxes_objects.yaml
name: moving_boxes_objects
seed: 0
stages: [collect, bc, dagger, eval]
track:
  map: ../tracks/skir/skir_map.yaml
  raceline: ../tracks/skir/skir_raceline.csv
obstacles:
  layout: random
  count: 2
  motion: {kind: across, speed: [0.3, 0.6]}
env:
  predict_time: 2.0
  observation: [lidar_history, horizon_path, ego_speed, moving_objects]
  lidar_history: 3
  action: offsets_speed
  reward: {survival: 100.0, offset_l2: 1.0, offset_l1: 1.0, collision: 1000.0, smoothness: 2.0, progress: 50.0}
controller:
  name: pure_pursuit
agent:
  name: bc
train:
  collect:
    steps: 40000
    steer_noise: 0.05
    expert: lattice
    expert_params: {motion: true, wall_margin_m: 0.12, lateral_spread_mps: 0.2}
    streams: 2
  bc:
    samples: 1000000
    target: expert
    loss: l1
    eval_every: 500000
    eval_episodes: 2
    head: {kind: candidates}
  dagger:
    rounds: 6
    steps: 15000
    samples: 1000000
    expert_params: {motion: true, wall_margin_m: 0.12, lateral_spread_mps: 0.2}
    streams: 2
    head: {kind: candidates}
eval:
  episodes: 100
  video: true
  video_episodes: 1
  frames: 4
