# nudge_tracks.yaml's student as a classifier of the lattice's candidates (issue 29; train.bc.head /
# train.dagger.head kind candidates, agents/candidates.py; nudge_random_classify.yaml on skir): the same pool
# (skir + 16 generated tracks), data and DAgger rounds, no PPO stage (the imitation alone; PPO fine-tunes a classifier too: nudge_random_classify_ppo.yaml).
# On 20 generated tracks it never saw, 3 random boxes: 97/100 clean laps on two training seeds (docs/nudging.md,
# "The classifier on unseen generated tracks").  python -m pwl.run assets/experiments/nudge_tracks_classify.yaml
# That measurement, after the run: --set "stages=[eval]" --set agent.checkpoint=results/nudge_tracks_classify/dagger_policy.pt
#   --set eval.episodes=100 --set eval.seed=9700000 --set eval.obstacles.count=3
#   --set "eval.tracks={fresh: {generate: {count: 20, seed: 777, min_radius: 2.5}, order: cycle}}"
name: nudge_tracks_classify
seed: 0
stages: [collect, bc, dagger, eval]
track:
  pool: [../tracks/skir]
  generate: {count: 16, seed: 100, min_radius: 2.5}
  weights: {skir: 32}  # skir is 31 m of ~1,600: drawn 32x as often (~39 % of the steps instead of ~2 %)
obstacles:
  layout: random
  count: [2, 4]
  count_length_m: 31.0
env:
  predict_time: 2.0
  observation: [lidar, horizon_path]
  reward: {survival: 100.0, offset_l2: 1.0, offset_l1: 1.0, collision: 1000.0, smoothness: 2.0}
controller:
  name: pure_pursuit
agent:
  name: bc
train:
  collect:
    steps: 90000
    steer_noise: 0.05
    expert: lattice
    max_episode_steps: 300
    streams: 2  # two independent streams on the two cores (docs/nudging.md, Streams)
  bc:
    samples: 2000000
    target: expert
    loss: l1
    head: {kind: candidates}
    eval_every: 500000
    eval_episodes: 4
  dagger:
    rounds: 10
    steps: 30000
    samples: 2000000
    streams: 2
    head: {kind: candidates}
eval:
  episodes: 20
  video: false
  obstacles: {layout: random, count: 2}  # the acceptance's case (training uses 6-9, above)
  tracks:
    unseen: {generate: {count: 20, seed: 200}, order: cycle}
    heldout: {map: ../tracks/heldout/heldout_map.yaml, raceline: ../tracks/heldout/heldout_raceline.csv}
    skir: {map: ../tracks/skir/skir_map.yaml, raceline: ../tracks/skir/skir_raceline.csv}
