# Zero-offset tracking of the skir raceline by every controller, 20 random starts, no obstacles.
# python -m pwl.run assets/experiments/controllers.yaml && python -m pwl.analysis results/controllers/*
name: controllers
seed: 0
sweep:
  controller.name: [pure_pursuit, mpc, lqr, stanley]
track:
  map: ../tracks/skir/skir_map.yaml
  raceline: ../tracks/skir/skir_raceline.csv
obstacles:
  layout: none
agent:
  name: zero
eval:
  episodes: 20
  video: true
  save_steps: false
