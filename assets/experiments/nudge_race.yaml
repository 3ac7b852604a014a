# Nudging at racing speed (issue 24): the nudge_random recipe (lattice teacher -> BC -> DAgger -> PPO with the
# BC term, no pose) on CommonRoad's single-track car at 0.8 of skir's raceline speed profile (4-6 m/s), 2-4
# random boxes re-drawn every episode. At that speed a swerve the lattice plans at 2 m/s asks the tyres for
# 20-30 m/s^2: the teacher drives each plan at the speed ratio that keeps its lateral acceleration within
# 3 m/s^2 (agents/lattice.py swerve_lat_accel_mps2), so the action has a speed entry (env.action:
# offsets_speed) and the student sees its own speed. The reward pays progress, not time survived (with a
# speed entry, survival pays for crawling). PPO keeps a snapshot every 100k steps and policy.pt is the one with
# the most clean laps on 200 validation episodes (seeds 3,000,000 + k; later snapshots lap faster, and on some
# training seeds crash more). docs/nudging.md, "At racing speed".
# python -m pwl.run assets/experiments/nudge_race.yaml
name: nudge_race
seed: 0
stages: [collect, bc, dagger, ppo, eval]
track:
  map: ../tracks/skir/skir_map.yaml
  raceline: ../tracks/skir/skir_raceline.csv
obstacles:
  layout: random
  count: [2, 4]
env:
  speed: null          # the raceline's vx ...
  speed_scale: 0.8     # ... times 0.8
  predict_time: 2.0
  observation: [lidar, horizon_path, ego_speed]
  action: offsets_speed
  reward: {survival: 0.0, progress: 50.0, offset_l2: 1.0, offset_l1: 1.0, collision: 1000.0, smoothness: 2.0}
  vehicle:
    model: single_track
    tyre: linear
controller:
  name: pure_pursuit
  lookahead: {min: 0.6, max: 2.5, gain: 0.12}  # 0.12 s x speed (race.yaml)
agent:
  name: ppo
train:
  collect:
    steps: 40000
    steer_noise: 0.05
    expert: lattice
    expert_params: {swerve_lat_accel_mps2: 3.0}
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
    expert_params: {swerve_lat_accel_mps2: 3.0}
  ppo:  # nudge_random.yaml's fine-tuning, 900k steps; policy.pt: the snapshot that laps validation seeds best
    total_steps: 900000
    snapshot_every: 100000
    select: {episodes: 200, seed: 3000000}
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
  episodes: 50
  video: true
  video_episodes: 1
  frames: 4
