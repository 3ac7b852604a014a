# Generalisation of the bc_pp_1m policy (trained on skir) to the held-out track it never saw.
# Run bc_pp_1m.yaml first: this file evaluates its policy.pt.
name: bc_pp_1m_heldout
seed: 0
stages: [eval]
track:
  map: ../tracks/heldout/heldout_map.yaml
  raceline: ../tracks/heldout/heldout_raceline.csv
env:
  predict_time: 1.0
controller:
  name: pure_pursuit
agent:
  name: bc
  checkpoint: ../../results/bc_pp_1m/policy.pt
eval:
  episodes: 20
  video: true
