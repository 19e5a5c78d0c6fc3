# @package _global_
# Seconds, for CI and smoke tests: 8 frames at 96 px wide, tiny networks, 20 steps.
# Not a tracker you would use: it only proves the whole pipeline runs.
#   python -m tapkit +method=surgmotion preset=test flow=dis matcher=sift mask=files
size: test               # component sizes (e.g. realnvp widths: tapkit/models/config.py)
data:
  max_frames: 8
  resolution: [96, -1]
preprocess:
  matcher_pairs: budget   # a few matched pairs, not all
  match_budget: 16
train:
  seed: ${seed}              # the run seed (top-level `seed`)
  steps: 20
  pairs_per_step: 4
  points_per_pair: 32
  start_interval: 4
  interval_growth: 0.2
  checkpoint_every: 10
  log_every: 5
render:
  samples_per_ray: 8
loss:
  scene_flow:
    points: 8
