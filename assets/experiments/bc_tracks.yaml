# BC tracking on many tracks (issue 10): Pure Pursuit demonstrations on a pool of 16 generated tracks,
# a policy that sees no pose ([lidar, horizon_path]), evaluated on the training pool, on 20 generated
# tracks it never saw (another seed), on the held-out track and on skir (docs/tracks.md).
# The expert's own figures: --set agent.name=zero --set stages=[eval] --set output=results/bc_tracks_expert
name: bc_tracks
seed: 0
stages: [collect, bc, eval]
track:
  generate: {count: 16, seed: 100}
env:
  predict_time: 1.0
  observation: [lidar, horizon_path]
controller:
  name: pure_pursuit
agent:
  name: bc
train:
  collect:
    steps: 30000
    steer_noise: 0.05
    max_episode_steps: 300
  bc:
    samples: 1000000
    target: zero
    loss: l1
    init_out_std: 0.001  # start near zero offsets: L1 keeps them there (the expert tracks to sub-mm)
    eval_every: 250000
    eval_episodes: 3
eval:
  episodes: 20
  video: false
  tracks:
    unseen: {generate: {count: 20, seed: 200}, order: cycle}
    heldout: {map: ../tracks/heldout/heldout_map.yaml, raceline: ../tracks/heldout/heldout_raceline.csv}
    skir: {map: ../tracks/skir/skir_map.yaml, raceline: ../tracks/skir/skir_raceline.csv}
