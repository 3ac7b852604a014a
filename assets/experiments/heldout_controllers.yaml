# Held-out check: every controller, zero offsets, on a track nothing was tuned on
# (assets/tracks/heldout, synthetic, with a raceline from pwl.raceline), 20 random starts.
name: heldout_controllers
seed: 0
sweep:
  controller.name: [pure_pursuit, mpc, lqr, stanley]
track:
  map: ../tracks/heldout/heldout_map.yaml
  raceline: ../tracks/heldout/heldout_raceline.csv
obstacles:
  layout: none
agent:
  name: zero
eval:
  episodes: 20
  video: true
