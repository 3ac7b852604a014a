# BC for path tracking with kinematic MPC (paper §III-B/C, Fig. 5-7): 1 s prediction, 2M training samples.
# collect (noisy expert demonstrations) -> bc (L1 onto zero offsets, eq. 5b) -> eval.
name: bc_mpc_2m
seed: 0
stages: [collect, bc, eval]
track:
  map: ../tracks/skir/skir_map.yaml
  raceline: ../tracks/skir/skir_raceline.csv
env:
  predict_time: 1.0
controller:
  name: mpc
agent:
  name: bc
train:
  collect:
    steps: 20000
    steer_noise: 0.05
  bc:
    samples: 2000000
    target: zero
    loss: l1
    eval_every: 100000
    eval_episodes: 3
eval:
  episodes: 20
  video: true
