# Racing speed on the single-track model: Pure Pursuit with a speed-dependent lookahead laps skir and a
# generated track at 0.9 of the raceline's speed profile (env.speed: null, env.speed_scale: 0.9) on CommonRoad's
# ST model with f1tenth_gym's F1TENTH parameters (linear tyres). Table and figures: docs/design.md §4a.
# python -m pwl.run assets/experiments/race.yaml        (the constant lookahead: --set controller.lookahead=0.8)
name: race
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
  name: pure_pursuit
  lookahead: {min: 0.6, max: 2.5, gain: 0.12}  # 0.12 s x speed: 0.6-0.95 m at 4-8 m/s
agent:
  name: zero
eval:
  episodes: 1
  video: false
  tracks:
    generated: {generate: {count: 1, seed: 300, raceline_margin: 0.15}}  # a line with room for the tracking error
