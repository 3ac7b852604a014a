# overtake.yaml's student as a classifier of the lattice's (candidate, speed level) pairs (issue 23;
# train.bc.head / train.dagger.head kind candidates, agents/candidates.py): the same pool, opponents and data,
# 8 DAgger rounds instead of 4, no PPO stage (the imitation alone; PPO fine-tunes a classifier too: nudge_random_classify_ppo.yaml). The regression student averages where
# the teacher's choices split (pass left or right, wait or go); the classifier picks one of them.
# Measured against overtake.yaml's DAgger student on the same episodes: docs/overtaking.md.
# python -m pwl.run assets/experiments/overtake_classify.yaml
name: overtake_classify
seed: 0
stages: [collect, bc, dagger, eval]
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
  name: bc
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
    head: {kind: candidates}
  dagger:
    rounds: 8  # overtake.yaml's 4: 21 / 18 of 50 clean laps on skir over two seeds, 8: 24 / 25 (docs/overtaking.md)
    steps: 15000
    samples: 1000000
    expert_params: {motion: true, wall_margin_m: 0.12}
    streams: 2
    head: {kind: candidates}
eval:
  episodes: 50
  video: true
  video_episodes: 1
  frames: 4
  tracks:
    skir: {map: ../tracks/skir/skir_map.yaml, raceline: ../tracks/skir/skir_raceline.csv}
    unseen: {generate: {count: 10, seed: 400}, order: cycle}
