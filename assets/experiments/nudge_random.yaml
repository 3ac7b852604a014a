# Obstacle nudging that has to read the lidar (issue 9): 2-4 random boxes on skir, re-drawn every
# episode (passable layouts), observation WITHOUT pose ([lidar, horizon_path]: with the pose a policy
# can memorise where fixed boxes are; here it cannot, docs/nudging.md). The lattice planner
# (agents/lattice.py, the same inputs) is the BC teacher:
# collect (lattice + DART steering noise, labels = its offsets) -> bc (L1 onto them) -> dagger (the BC
# policy drives, the lattice labels what it sees, 3 rounds) -> ppo (fine-tune, reward eq. 10 + L1 +
# smoothness) -> eval on layouts from seeds never used in training (1,000,000 x (seed + 1) + k).
# python -m pwl.run assets/experiments/nudge_random.yaml
name: nudge_random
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
