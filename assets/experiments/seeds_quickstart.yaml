# Five seeds of a cheap evaluation (a few seconds): Pure Pursuit tracking the skir raceline from random
# starts (the seed draws them). Each seed runs into results/seeds_quickstart/<seed>/. Add a second key,
# e.g. `controller.name: [pure_pursuit, stanley]`, for one group of 5 seeds per controller.
#   python -m pwl.run assets/experiments/seeds_quickstart.yaml        # the 5 variants in parallel
#   python -m pwl.analysis results/seeds_quickstart                   # mean, IQM and 95 % bootstrap CIs
#   python -m pwl.report results/seeds_quickstart                     # -> results/seeds_quickstart/report.html
name: seeds_quickstart
sweep:
  seed: [0, 1, 2, 3, 4]
stages: [eval]
track:
  map: ../tracks/skir/skir_map.yaml
  raceline: ../tracks/skir/skir_raceline.csv
obstacles:
  layout: none
controller:
  name: pure_pursuit
agent:
  name: zero
eval:
  episodes: 4
  video: true
  video_episodes: 1
  frames: 3
