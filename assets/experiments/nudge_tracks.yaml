# The nudging recipe of nudge_random.yaml (lattice teacher -> BC -> DAgger -> PPO with a BC term, no pose,
# random passable boxes) on a pool of skir (draw weight 32) + 16 generated tracks with corners down to
# 2.5 m (issue 10; docs/tracks.md). The tracks are 31-118 m long: `count_length_m: 31` makes
# `count: [2, 4]` a density (2-4 boxes per 31 m, skir's length: 4-15 boxes on the long tracks; with 3
# boxes per episode on every track the boxes were too rare in the data and the L1 fit learned to
# ignore them). Evaluated with 2 boxes on the training pool, on 20 generated tracks it never saw, on
# the held-out track (never seen) and on skir.
# Without boxes / with 3 boxes (after the run):
#   python -m pwl.run assets/experiments/nudge_tracks.yaml --set "stages=[eval]" \
#     --set agent.checkpoint=results/nudge_tracks/policy.pt --set eval.obstacles.layout=none --set output=results/nudge_tracks_noboxes
#   (... --set eval.obstacles.count=3 --set output=results/nudge_tracks_3boxes)
name: nudge_tracks
seed: 0
stages: [collect, bc, dagger, ppo, eval]
track:
  pool: [../tracks/skir]
  generate: {count: 16, seed: 100, min_radius: 2.5}
  weights: {skir: 32}  # skir is 31 m of ~1,600: drawn 32x as often (~39 % of the steps instead of ~2 %)
obstacles:
  layout: random
  count: [2, 4]
  count_length_m: 31.0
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
    steps: 90000
    steer_noise: 0.05
    expert: lattice
    max_episode_steps: 300
    streams: 2  # two independent streams on the two cores (docs/nudging.md, Streams)
  bc:
    samples: 2000000
    target: expert
    loss: l1
    eval_every: 500000
    eval_episodes: 4
  dagger:
    rounds: 10
    steps: 30000
    samples: 2000000
    streams: 2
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
    bc_coef: 5.0  # + 5 x L1 to the lattice's labels of the DAgger data set (nudge_random.yaml)
eval:
  episodes: 20
  video: false
  obstacles: {layout: random, count: 2}  # the acceptance's case (training uses 6-9, above)
  tracks:
    unseen: {generate: {count: 20, seed: 200}, order: cycle}
    heldout: {map: ../tracks/heldout/heldout_map.yaml, raceline: ../tracks/heldout/heldout_raceline.csv}
    skir: {map: ../tracks/skir/skir_map.yaml, raceline: ../tracks/skir/skir_raceline.csv}
