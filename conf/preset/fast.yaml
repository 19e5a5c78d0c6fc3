# @package _global_
# CPU-sized (the default preset): the 40-frame 320x256 demo end to end (preprocessing,
# training, inference) within 10 minutes on 2 CPU cores is the aim: 1000 steps at the measured
# 0.47 s bf16 step (docs/results.md). Widths 128, 8 pairs x 128 points x 16 samples, bf16
# autocast (AVX-512 BF16 / AMX where the CPU has them).
#   python -m tapkit +method=surgmotion flow=dis matcher=sift mask=files
#   python -m tapkit +method=omnimotion
preprocess:
  matcher_pairs: budget
  match_budget: 400
train:
  seed: ${seed}              # the run seed (top-level `seed`)
  steps: 1000               # bf16 step measured 0.47 s on a quiet 2-core machine: ~8 min
  pairs_per_step: 8
  points_per_pair: 128
  start_interval: 8
  interval_growth: 0.031     # reaches the 40-frame demo's 39 frames at step 1000
  precision: bf16-mixed
  checkpoint_every: 250
  log_every: 25
render:
  samples_per_ray: 16
loss:
  scene_flow_points: 32      # N / 4
deformation:                 # realnvp sizes
  coupling_hidden: 128
  pe_proj_dim: 128
  code_dim: 64
  code_hidden: 128
  affine_hidden: 128
  field_hidden: 128
