# The ablation of nudge_random.yaml: the same env and reward, PPO from scratch (no collect, no BC: a
# fresh actor, observation normalisation fitted on its first steps) with docs/ppo.md's scratch recipe.
# python -m pwl.run assets/experiments/nudge_random_scratch.yaml
name: nudge_random_scratch
seed: 0
stages: [ppo, eval]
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
controller:
  name: pure_pursuit
agent:
  name: ppo
train:
  ppo:  # ppo.md's recipe from scratch (CleanRL's learning rate, 0.2 m of exploration noise)
    total_steps: 300000  # the fine-tune's PPO budget (nudge_random.yaml)
    num_envs: 8
    num_steps: 256
    num_minibatches: 4
    update_epochs: 10
    log_std_init: -1.6
    critic_warmup: 2
eval:
  episodes: 50
  video: true
  video_episodes: 1
  frames: 4
