# moving_boxes.yaml with one more observation component: `moving_objects` (envs/observations.py), the scan's
# obstacle clusters tracked across planning steps by the lattice teacher's own perception (pwl/core/perception.py):
# per object its place and velocity in the horizon path's frame, computed from the scan, the horizon path and
# the car's speed (nothing the car does not sense). From 3 raw scans the student has to infer where a crossing
# box will be when the car gets there; here it is given what the teacher plans with.
# Measured: docs/overtaking.md.  python -m pwl.run assets/experiments/moving_boxes_objects.yaml
name: moving_boxes_objects
seed: 0
stages: [collect, bc, dagger, ppo, eval]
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
  name: ppo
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
  dagger:
    rounds: 6
    steps: 15000
    samples: 1000000
    expert_params: {motion: true, wall_margin_m: 0.12, lateral_spread_mps: 0.2}
    streams: 2
  ppo:  # fine-tuning a good policy: small steps (nudge_random.yaml, docs/nudging.md)
    total_steps: 300000
    num_envs: 8
    num_steps: 256
    num_minibatches: 4
    update_epochs: 10
    learning_rate: 5.0e-5
    target_kl: 0.05
    log_std_init: -2.3
    critic_warmup: 8
    bc_coef: 5.0
eval:
  episodes: 100
  video: true
  video_episodes: 1
  frames: 4
