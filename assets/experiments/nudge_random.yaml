# Generalisation: PPO bootstrapped by BC on random layouts of 3 boxes on the raceline, re-drawn per episode;
# evaluated on layouts from seeds never used in training (eval seeds start at seed + 1,000,000).
# collect (expert demos) -> bc (2 s prediction, Pure Pursuit, 1M samples, eq. 5b) -> ppo (eq. 6, reward
# eq. 10 + L1 term) -> eval (50 random starts). python -m pwl.run assets/experiments/nudge_random.yaml
name: nudge_random
seed: 0
stages: [collect, bc, ppo, eval]
track:
  map: ../tracks/skir/skir_map.yaml
  raceline: ../tracks/skir/skir_raceline.csv
obstacles:
  layout: random
  count: 3
env:
  predict_time: 2.0
  reward: {survival: 100.0, offset_l2: 1.0, offset_l1: 1.0, collision: 1000.0}
controller:
  name: pure_pursuit
agent:
  name: ppo
train:
  collect:
    steps: 20000
    steer_noise: 0.05
  bc:
    samples: 1000000
    target: zero
    loss: l1
    eval_every: 250000
    eval_episodes: 2
  ppo:
    total_steps: 600000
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
