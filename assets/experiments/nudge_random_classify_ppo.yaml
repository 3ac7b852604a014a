# nudge_random_classify.yaml's classifier fine-tuned by PPO (issue 29): collect -> bc -> dagger as that file,
# then nudge_random.yaml's PPO stage on the classifier as a policy over the lattice's 165 candidates (a class
# drawn from the softmax of its logits, agents/ppo_model.py `CandidateRolloutPolicy`; the BC term the
# cross-entropy to the lattice's choices on the DAgger data set), the snapshot with the most clean laps on
# validation seeds kept. Measured against its DAgger start: docs/nudging.md.
# python -m pwl.run assets/experiments/nudge_random_classify_ppo.yaml
name: nudge_random_classify_ppo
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
    head: {kind: candidates}
    eval_every: 500000
    eval_episodes: 4
  dagger:
    rounds: 6
    steps: 15000
    samples: 1000000
    head: {kind: candidates}
  ppo:  # nudge_random.yaml's PPO stage; the policy is the classifier's softmax, the BC term its cross-entropy
    total_steps: 1800000
    snapshot_every: 300000  # policy.pt: the snapshot with the most clean laps on validation seeds 3,000,000 + k
    select: {episodes: 200, seed: 3000000}
    num_envs: 8
    num_steps: 256
    num_minibatches: 4
    update_epochs: 10
    learning_rate: 5.0e-5
    target_kl: 0.05
    critic_warmup: 8
    bc_coef: 5.0
eval:
  episodes: 50
  video: true
  video_episodes: 1
  frames: 4
