# race.yaml with the MPC: its steady-state prediction model (controllers/mpc.py `model: steady_state`: the
# single-track car's understeer and rear-axle slip, constants from env.vehicle) laps skir and a generated track
# at 0.9 of the raceline's speed profile on CommonRoad's ST model; the kinematic prediction model drifts
# 10-15 cm wide and touches a wall (--set controller.model=kinematic). Table: docs/design.md §4a.
# python -m pwl.run assets/experiments/race_mpc.yaml
name: race_mpc
seed: 0
stages: [eval]
track:
  map: ../tracks/skir/skir_map.yaml
  raceline: ../tracks/skir/skir_raceline.csv
obstacles:
  layout: none
env:
  speed: null          # the raceline's vx ...
  speed_scale: 0.9     # ... times 0.9
  predict_time: 1.0
  random_start: false  # every lap from s = 0: the lap time is the profile's
  vehicle:
    model: single_track
    tyre: linear
controller:
  name: mpc
  model: steady_state
agent:
  name: zero
eval:
  episodes: 1
  video: false
  tracks:
    generated: {generate: {count: 1, seed: 300, raceline_margin: 0.15}}  # a line with room for the tracking error
