# @package _global_
# Seconds, for CI and smoke tests: 8 frames at 96 px wide, tiny networks, 20 steps.
# Not a tracker you would use: it only proves the whole pipeline runs.
#   python -m tapkit +method=surgmotion preset=test flow=dis matcher=sift mask=files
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
deformation:              # realnvp sizes
  coupling_hidden: 32
  coupling_layers: 2
  pe_proj_dim: 32
  code_dim: 16
  code_hidden: 32
  affine_hidden: 32
  field_hidden: 32
  field_layers: 2
