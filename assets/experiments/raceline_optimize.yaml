# Bring your own track: the raceline is computed from the centerline by pwl's minimum-curvature
# optimiser (paper eq. 2-3; cached by input hash in results/.cache/raceline), then Pure Pursuit laps it.
name: raceline_optimize
seed: 0
stages: [eval]
track:
  map: ../tracks/skir/skir_map.yaml
  centerline: ../tracks/skir/skir_centerline.csv
  raceline: optimize
controller:
  name: pure_pursuit
agent:
  name: zero
eval:
  episodes: 20
  video: true
