# moving_boxes_objects.yaml on a pool of tracks (issue 23): the same student (the lattice teacher's choices as
# classes, the scan's tracked objects in the observation) trained on skir (draw weight 6) + 6 generated
# tracks, 2 crossing boxes per 31 m of track. Trained on skir alone, the student does not transfer to
# tracks it never saw (2 of 50 clean laps on 5 unseen generated tracks where the lattice laps 47).
# Evaluated on skir and on 10 generated tracks it never saw, 2 crossing boxes each. docs/overtaking.md.
# python -m pwl.run assets/experiments/moving_boxes_tracks.yaml
name: moving_boxes_tracks
seed: 0
stages: [collect, bc, dagger, eval]
track:
  pool: [../tracks/skir]
  generate: {count: 6, seed: 300}
  weights: {skir: 6}
obstacles:
  layout: random
  count: 2
  count_length_m: 31.0
  motion: {kind: across, speed: [0.3, 0.6]}
env:
  predict_time: 2.0
  observation: [lidar_history, horizon_path, ego_speed, moving_objects]
  lidar_history: 3
  action: offsets_speed
  reward: {survival: 100.0, offset_l2: 1.0, offset_l1: 1.0, collision: 1000.0, smoothness: 2.0, progress: 50.0}
controller:
  name: pure_pursuit
agent:
  name: bc
train:
  collect:
    steps: 80000  # twice moving_boxes_objects.yaml's data: seven tracks share it (40k + 6 x 15k lapped 71 / 72 / 69)
    steer_noise: 0.05
    expert: lattice
    expert_params: {motion: true, wall_margin_m: 0.12, lateral_spread_mps: 0.2}
    streams: 2
  bc:
    samples: 1000000
    target: expert
    loss: l1
    eval_every: 500000
    eval_episodes: 2
    head: {kind: candidates}
  dagger:
    rounds: 8
    steps: 20000
    samples: 1000000
    expert_params: {motion: true, wall_margin_m: 0.12, lateral_spread_mps: 0.2}
    streams: 2
    head: {kind: candidates}
eval:
  episodes: 100
  video: true
  video_episodes: 1
  frames: 4
  obstacles: {layout: random, count: 2, count_length_m: null, motion: {kind: across, speed: [0.3, 0.6]}}
  tracks:
    skir: {map: ../tracks/skir/skir_map.yaml, raceline: ../tracks/skir/skir_raceline.csv}
    unseen: {generate: {count: 10, seed: 400}, order: cycle}
