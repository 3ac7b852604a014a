# nudge_random (assets/experiments/nudge_random.yaml) trained with domain randomisation (envs/realism.py): every
# episode of every stage draws a lidar noise, a dropout share, a command delay and a steering gain from the
# ranges below (the env's seeded generator), so the policy learns on a family of sensors and cars; the policy's
# lidar passes through env.lidar_filter fill_dropouts (a no-return beam beside a return reads its nearer
# neighbour, pwl/core/scans.py), on the car too (pwl/ros/pipeline.py). The eval
# stage runs under the same randomisation; the fixed-perturbation grid of docs/deploy.md comes from
#   python -m pwl.robustness results/nudge_random_dr --grid lidar_noise.std_m=0,0.02,0.05 \
#       lidar_noise.dropout=0,0.05 control_delay_s=0,0.03 vehicle.steer_gain=0.9,1,1.1 -n 50 \
#       --set obstacles.count=3 -o results/nudge_random_dr/robustness  (randomisation off in every cell)
# python -m pwl.run assets/experiments/nudge_random_dr.yaml
name: nudge_random_dr
seed: 0
stages: [collect, bc, dagger, ppo, eval]
track:
  map: ../tracks/skir/skir_map.yaml
  raceline: ../tracks/skir/skir_raceline.csv
obstacles:
  layout: random
  count: [2, 4]
env:
  predict_time: 2.0
  observation: [lidar, horizon_path]
  reward: {survival: 100.0, offset_l2: 1.0, offset_l1: 1.0, collision: 1000.0, smoothness: 2.0}
  lidar_filter: fill_dropouts
  randomize:  # per episode, uniform in [lo, hi]
    lidar_noise.std_m: [0.0, 0.05]
    lidar_noise.dropout: [0.0, 0.05]
    control_delay_s: [0.0, 0.03]
    vehicle.steer_gain: [0.9, 1.1]
controller:
  name: pure_pursuit
agent:
  name: ppo
train:
  collect:
    steps: 40000
    steer_noise: 0.05
    expert: lattice
  bc:
    samples: 2000000
    target: expert
    loss: l1
    eval_every: 500000
    eval_episodes: 4
  dagger:
    rounds: 6
    steps: 15000
    samples: 1000000
  ppo:  # fine-tuning a good policy: small steps (with lr 3e-4 the first actor update collapsed it, docs/nudging.md)
    total_steps: 1800000  # 300k kept the DAgger policy; 900k and 1.8M improve on it (docs/nudging.md, "A longer PPO stage")
    snapshot_every: 300000  # policy.pt: the snapshot with the most clean laps on validation seeds 3,000,000 + k
    select: {episodes: 200, seed: 3000000}
    num_envs: 8
    num_steps: 256
    num_minibatches: 4
    update_epochs: 10
    learning_rate: 5.0e-5
    target_kl: 0.05
    log_std_init: -2.3
    critic_warmup: 8
    bc_coef: 5.0  # + 5 x L1 to the lattice's labels of the DAgger data set (plain PPO made the policy worse, docs/nudging.md)
eval:
  episodes: 50
  video: true
  video_episodes: 1
  frames: 4
