# BC for path tracking with Pure Pursuit (paper §III-B/C, Fig. 5-7): 2 s prediction, 1M training samples.
# collect (noisy expert demonstrations) -> bc (L1 onto zero offsets, eq. 5b) -> eval.
name: bc_2s_pp_1m
seed: 0
stages: [collect, bc, eval]
track:
  map: ../tracks/skir/skir_map.yaml
  raceline: ../tracks/skir/skir_raceline.csv
env:
  predict_time: 2.0
controller:
  name: pure_pursuit
agent:
  name: bc
train:
  collect:
    steps: 20000
    steer_noise: 0.05
  bc:
    samples: 1000000
    target: zero
    loss: l1
    eval_every: 100000
    eval_episodes: 3
eval:
  episodes: 20
  video: true
