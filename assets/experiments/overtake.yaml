# Learned overtaking (issue 23): the recipe of nudge_random.yaml (lattice teacher -> BC -> DAgger -> PPO with
# the BC term) among opponent cars: 1-2 opponents per episode at 0.4-0.8x the ego's speed, 3-8 m ahead,
# on the raceline (envs/opponents.py), one static box per 31 m of track too, on a pool of skir and 6
# generated tracks. The teacher is the lattice planner with motion tracking and a speed decision
# (overtake_lattice.yaml); the student sees no opponent state, only what the car senses: the last 3 scans
# (motion is what changes between them), the horizon path and its own speed, and outputs the H offsets
# plus a speed ratio (env.action: offsets_speed). docs/overtaking.md.
# python -m pwl.run assets/experiments/overtake.yaml
name: overtake
seed: 0
stages: [collect, bc, dagger, ppo, eval]
track:
  pool: [../tracks/skir]
  generate: {count: 6, seed: 300}
  weights: {skir: 6}
obstacles:
  layout: random
  count: 1
  count_length_m: 31.0
opponents:
  count: [1, 2]
  speed: {ratio: [0.4, 0.8]}
  gap_m: [3.0, 8.0]
env:
  predict_time: 2.0
  observation: [lidar_history, horizon_path, ego_speed]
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
    expert_params: {motion: true, wall_margin_m: 0.12}
    max_episode_steps: 400
    streams: 2
  bc:
    samples: 1000000
    target: expert
    loss: l1
    eval_every: 500000
    eval_episodes: 2
  dagger:
    rounds: 4
    steps: 15000
    samples: 1000000
    expert_params: {motion: true, wall_margin_m: 0.12}
    streams: 2
  ppo:  # fine-tuning a good policy: small steps (nudge_random.yaml, docs/nudging.md)
    total_steps: 200000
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
  tracks:
    skir: {map: ../tracks/skir/skir_map.yaml, raceline: ../tracks/skir/skir_raceline.csv}
    unseen: {generate: {count: 10, seed: 400}, order: cycle}
