# Ablation of nudge_4obs: the same PPO without the BC bootstrap (a fresh actor whose observation
# normalisation is fitted on the first 4096 steps). python -m pwl.run assets/experiments/nudge_4obs_scratch.yaml
name: nudge_4obs_scratch
seed: 0
stages: [ppo, eval]
track:
  map: ../tracks/skir/skir_map.yaml
  raceline: ../tracks/skir/skir_raceline.csv
obstacles:
  layout: 4obs
env:
  predict_time: 2.0
  reward: {survival: 100.0, offset_l2: 1.0, offset_l1: 1.0, collision: 1000.0}
controller:
  name: pure_pursuit
agent:
  name: ppo
train:
  ppo:
    total_steps: 500000
    num_envs: 8
    num_steps: 256
    num_minibatches: 4
    update_epochs: 10
    log_std_init: -1.6
    critic_warmup: 2  # as in nudge_4obs: only the bootstrap differs
eval:
  episodes: 50
  video: true
  video_episodes: 1
  frames: 4
