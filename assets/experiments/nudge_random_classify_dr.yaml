# The classifier student (nudge_random_classify.yaml: the logits of the lattice's candidates, collect -> bc ->
# dagger) trained with nudge_random_dr.yaml's domain randomisation and its dropout filter: every episode of
# every stage draws a lidar noise, a dropout share, a command delay and a steering gain; the policy and its
# teacher see the scan through env.lidar_filter fill_dropouts (pwl/core/scans.py). It exports as one ONNX
# graph (python -m pwl.export RUN/dagger_policy.pt -o policy.onnx, docs/deploy.md). The grid of docs/deploy.md:
#   python -m pwl.robustness results/nudge_random_classify_dr/dagger_policy.pt --grid lidar_noise.std_m=0,0.05 \
#       lidar_noise.dropout=0,0.05 control_delay_s=0,0.03 vehicle.steer_gain=0.9,1,1.1 -n 100 --seed 9100000 \
#       --set obstacles.count=3 -o results/nudge_random_classify_dr/robustness  (randomisation off in every cell)
# python -m pwl.run assets/experiments/nudge_random_classify_dr.yaml
name: nudge_random_classify_dr
seed: 0
stages: [collect, bc, dagger, eval]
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
  lidar_filter: fill_dropouts
  randomize:  # per episode, uniform in [lo, hi]
    lidar_noise.std_m: [0.0, 0.05]
    lidar_noise.dropout: [0.0, 0.05]
    control_delay_s: [0.0, 0.03]
    vehicle.steer_gain: [0.9, 1.1]
controller:
  name: pure_pursuit
agent:
  name: bc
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
eval:
  episodes: 50
  video: true
  video_episodes: 1
  frames: 4
