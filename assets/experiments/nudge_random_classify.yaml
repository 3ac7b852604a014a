# nudge_random.yaml's student as a classifier (issue 29, docs/nudging.md "Closing the imitation gap"): the
# actor outputs the logits of the lattice planner's 165 candidates (train.bc.head / train.dagger.head kind
# candidates, agents/candidates.py); the label of a sample is the candidate the lattice chose, the loss the
# cross-entropy, and the action the argmax's offsets built from the observation (the lattice's own code).
# collect (lattice + DART steering noise) -> bc -> dagger (6 rounds) -> eval on layouts from seeds never used
# in training (1,000,000 x (seed + 1) + k). No ppo stage (nudge_random_classify_ppo.yaml adds it).
# python -m pwl.run assets/experiments/nudge_random_classify.yaml
name: nudge_random_classify
seed: 0
stages: [collect, bc, dagger, eval]
track:
  map: ../tracks/skir/skir_map.yaml
  raceline: ../tracks/skir/skir_raceline.csv
obstacles:
  layout: random
  count: [2, 4]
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
    steps: 40000
    steer_noise: 0.05
    expert: lattice
  bc:
    samples: 2000000
    target: expert
    head: {kind: candidates}
    eval_every: 500000
    eval_episodes: 4
  dagger:
    rounds: 6
    steps: 15000
    samples: 1000000
    head: {kind: candidates}
eval:
  episodes: 50
  video: true
  video_episodes: 1
  frames: 4
