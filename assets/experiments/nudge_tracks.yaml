# The nudging recipe of nudge_random.yaml (lattice teacher -> BC -> DAgger -> PPO, no pose, random passable
# boxes, 3 per episode) on a pool of 16 generated tracks (issue 10; docs/tracks.md). Evaluated on the
# training pool, on 20 generated tracks it never saw (2 boxes), on the held-out track and on skir.
# Without boxes / skir with 3 boxes (after the run):
#   python -m pwl.run assets/experiments/nudge_tracks.yaml --set "stages=[eval]" \
#     --set agent.checkpoint=results/nudge_tracks/policy.pt --set obstacles.layout=none --set output=results/nudge_tracks_noboxes
name: nudge_tracks
seed: 0
stages: [collect, bc, dagger, ppo, eval]
track:
  generate: {count: 16, seed: 100}
obstacles:
  layout: random
  count: 3  # [2, 4] trips the vector env: reset infos of different box counts do not stack (agents/vector.py)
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
    max_episode_steps: 300
  bc:
    samples: 2000000
    target: expert
    loss: l1
    eval_every: 500000
    eval_episodes: 4
  dagger:
    rounds: 3
    steps: 15000
    samples: 1000000
  ppo:  # fine-tuning: small steps (nudge_random.yaml, docs/nudging.md)
    total_steps: 300000
    num_envs: 8
    num_steps: 256
    num_minibatches: 4
    update_epochs: 10
    learning_rate: 5.0e-5
    target_kl: 0.05
    log_std_init: -2.3
    critic_warmup: 8
eval:
  episodes: 20
  video: false
  tracks:
    unseen: {generate: {count: 20, seed: 200}, order: cycle}
    heldout: {map: ../tracks/heldout/heldout_map.yaml, raceline: ../tracks/heldout/heldout_raceline.csv}
    skir: {map: ../tracks/skir/skir_map.yaml, raceline: ../tracks/skir/skir_raceline.csv}
